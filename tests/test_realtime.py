"""The real-time deployment options (service/realtime.py), applied in a child process and read back from /proc."""
from __future__ import annotations

import importlib.util
import json
import os
import struct
import subprocess
import sys
from pathlib import Path

import pytest

from mpca.service import cli as daemon_cli
from mpca.service import realtime
from mpca.sim_client import cli as sim_cli

ROOT = Path(__file__).resolve().parent.parent

# In a child: apply the options, start a thread after, and report every thread's scheduling as the kernel has it.
CHILD = """
import argparse, json, os, sys, threading
from mpca.service import realtime
before, asked = int(sys.argv[1]), int(sys.argv[2])
if before:
    realtime.request_slice(before)
args = argparse.Namespace(sched_slice_us=asked, rt_priority=None, cpu=None, lock_memory=False, cpu_latency_us=None)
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
                         text=True, timeout=60, check=True, cwd=ROOT)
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


@pytest.mark.parametrize("option, value, check, message", [
    ("--sched-slice-us", 1, realtime.request_slice, "100..100000"),
    ("--sched-slice-us", 99, realtime.request_slice, "100..100000"),
    ("--sched-slice-us", 100_001, realtime.request_slice, "100..100000"),
    ("--cpu-latency-us", -1, realtime.hold_cpu_latency, "--cpu-latency-us"),
    ("--cpu-latency-us", realtime.CPU_LATENCY_MAX_US + 1, realtime.hold_cpu_latency, "--cpu-latency-us"),
])
def test_a_value_outside_its_range_is_refused_by_both_commands(option, value, check, message, capsys):
    with pytest.raises(ValueError, match=message):
        check(value)
    assert daemon_cli.main([option, str(value), "--listen", "tcp/127.0.0.1:1"]) == 2
    assert option in capsys.readouterr().err
    assert sim_cli.main(["--scenario", "T1-1", option, str(value)]) == 2
    assert option in capsys.readouterr().err


# In a child: ask for each latency in turn through the options, and read the kernel's CPU latency after each.
CPU_LATENCY_CHILD = """
import argparse, json, struct, sys
from mpca.service import realtime
out = {"warnings": [], "held": []}
for asked in map(int, sys.argv[1:]):
    args = argparse.Namespace(sched_slice_us=0, rt_priority=None, cpu=None, lock_memory=False, cpu_latency_us=asked)
    out["warnings"] += realtime.apply(args)
    with open(realtime.CPU_LATENCY_DEVICE, "rb") as device:
        out["held"].append(struct.unpack("i", device.read(4))[0])
print(json.dumps(out))
"""


def kernel_cpu_latency_us() -> int:
    """The CPU latency the kernel keeps now: the least of every open request (root may read it)."""
    try:
        return struct.unpack("i", Path(realtime.CPU_LATENCY_DEVICE).read_bytes()[:4])[0]
    except OSError as err:
        pytest.skip(f"{realtime.CPU_LATENCY_DEVICE} cannot be read here ({err.strerror})")


def test_the_cpu_latency_is_held_while_the_process_runs_a_second_request_replaces_the_first_and_exit_drops_it():
    before = kernel_cpu_latency_us()
    if before <= 7:
        pytest.skip(f"another process holds the CPUs within {before} us already")
    out = subprocess.run([sys.executable, "-c", CPU_LATENCY_CHILD, "7", "50"], capture_output=True, text=True,
                         timeout=60, check=True, cwd=ROOT)
    got = json.loads(out.stdout)
    assert got == {"warnings": [], "held": [min(before, 7), min(before, 50)]}
    assert kernel_cpu_latency_us() == before


def test_a_cpu_latency_device_that_cannot_be_written_gives_a_warning(tmp_path, monkeypatch):
    monkeypatch.setattr(realtime, "CPU_LATENCY_DEVICE", str(tmp_path))   # a directory: open fails
    held = realtime._cpu_latency_request
    warning = realtime.hold_cpu_latency(0)
    assert warning is not None and warning.startswith("--cpu-latency-us 0: not applied")
    assert realtime._cpu_latency_request is held   # nothing replaced, nothing left open


def _bench_loop():
    spec = importlib.util.spec_from_file_location("bench_loop", ROOT / "tools" / "bench_loop.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("own_sessions", [True, False])
def test_bench_burners_run_in_sessions_of_their_own_unless_asked(own_sessions):
    """tools/bench_loop.py's load: each burner leads a session of its own (so where the kernel schedules sessions
    as groups, autogroup, each is a group of its own), or shares this one with --one-session. Stopped by pid."""
    burners = _bench_loop().start_burners(2, 30.0, own_sessions)
    try:
        sessions = [os.getsid(p.pid) for p in burners]
        if own_sessions:
            assert sessions == [p.pid for p in burners]
        else:
            assert sessions == [os.getsid(0)] * 2
        for p in burners:
            assert p.poll() is None   # burning until stopped
    finally:
        for p in burners:
            p.terminate()
        for p in burners:
            p.wait(10)
