"""The real-time deployment options (service/realtime.py), applied in a child process and read back from /proc."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from mpca.service import cli as daemon_cli
from mpca.service import realtime
from mpca.sim_client import cli as sim_cli

# In a child: apply the options, start a thread after, and report every thread's scheduling as the kernel has it.
CHILD = """
import argparse, json, os, sys, threading
from mpca.service import realtime
before, asked = int(sys.argv[1]), int(sys.argv[2])
if before:
    realtime.request_slice(before)
args = argparse.Namespace(sched_slice_us=asked, rt_priority=None, cpu=None, lock_memory=False)
warnings = realtime.apply(args)
late = threading.Thread(target=threading.Event().wait, args=(2.0,), daemon=True)
late.start()
threads = {}
for tid in os.listdir("/proc/self/task"):
    fields = {k.strip(): v.strip() for k, v in (line.split(":", 1) for line in open(f"/proc/self/task/{tid}/sched")
                                                 if ":" in line)}
    threads[tid] = {"slice_ns": int(fields["se.slice"]),
                    "policy": os.sched_getscheduler(int(tid)), "nice": os.getpriority(os.PRIO_PROCESS, int(tid))}
print(json.dumps({"warnings": warnings, "threads": threads, "late": late.native_id}))
"""


def threads_after(slice_us: int, before_us: int = 0) -> dict:
    out = subprocess.run([sys.executable, "-c", CHILD, str(before_us), str(slice_us)], capture_output=True,
                         text=True, timeout=60, check=True, cwd=Path(__file__).resolve().parent.parent)
    return json.loads(out.stdout)


def kernel_slice_ns() -> int:
    for line in Path("/proc/self/sched").read_text().splitlines():
        if line.startswith("se.slice"):
            return int(line.split(":")[1])
    pytest.skip("this kernel does not report se.slice (not EEVDF)")


def test_every_thread_asks_for_the_slice_and_a_later_thread_inherits_it():
    kernel_slice_ns()
    got = threads_after(realtime.SCHED_SLICE_US)
    assert got["warnings"] == []
    assert len(got["threads"]) >= 2 and str(got["late"]) in got["threads"]
    assert {t["slice_ns"] for t in got["threads"].values()} == {realtime.SCHED_SLICE_US * 1000}
    assert {(t["policy"], t["nice"]) for t in got["threads"].values()} == {(0, 0)}   # SCHED_OTHER, nice kept


def test_slice_zero_asks_for_nothing():
    kernel_slice_ns()
    got = threads_after(0, before_us=5000)
    assert {t["slice_ns"] for t in got["threads"].values()} == {5_000_000}
    assert {t["slice_ns"] for t in threads_after(realtime.SCHED_SLICE_US, before_us=5000)["threads"].values()} \
        == {realtime.SCHED_SLICE_US * 1000}


@pytest.mark.parametrize("slice_us", [1, 99, 100_001])
def test_a_slice_outside_the_kernels_range_is_refused_by_both_commands(slice_us, capsys):
    with pytest.raises(ValueError, match="100..100000"):
        realtime.request_slice(slice_us)
    assert daemon_cli.main(["--sched-slice-us", str(slice_us), "--listen", "tcp/127.0.0.1:1"]) == 2
    assert "--sched-slice-us" in capsys.readouterr().err
    assert sim_cli.main(["--scenario", "T1-1", "--sched-slice-us", str(slice_us)]) == 2
    assert "--sched-slice-us" in capsys.readouterr().err
