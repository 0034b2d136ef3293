"""tools/host_probe.py: the machine's own wake-up latency, and which of a flight's slow steps a stall overlapped."""
import importlib.util
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from mpca.sim_client.transport_link import LinkStats

ROOT = Path(__file__).resolve().parent.parent


def _tool(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "tools" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


host_probe = _tool("host_probe")


def test_the_overdue_periods_after_a_stall_are_one_stall_at_its_worst():
    due = 10.0 + np.arange(10) * 1e-3
    late = np.full(10, 50e-6)
    late[3:7] = [4.2e-3, 3.2e-3, 2.2e-3, 1.2e-3]   # due at 10.003, woke at 10.0072; the three after at once
    late[9] = 1.5e-3                              # a second stall, later
    result = host_probe.summary(1, due, late, [])
    assert [round(ms, 3) for _, ms in result["stalls"]] == [4.2, 1.5]
    assert result["stalls"][0][0] == due[3] and result["stalls"][1][0] == due[9]
    assert (result["periods"], result["over_2ms"], result["over_5ms"]) == (10, 3, 0)
    assert round(result["max_ms"], 9) == 4.2


def test_a_step_is_the_hosts_when_a_stall_covered_at_least_half_of_it():
    stalls = [[10.0, 4.0]]   # a wake-up due at 10.000 came 4 ms late: the probe could not run from 10.000 to 10.004
    steps = [(9.990, 0.0005),   # before it
             (9.999, 0.0030),   # 2 of its 3 ms in the stall
             (9.997, 0.0050),   # 2 of 5 ms
             (10.001, 0.001),   # inside it
             (10.003, 0.006),   # 1 of 6 ms
             (10.004, 0.001)]   # after it
    assert host_probe.overlapping(steps, stalls) == [False, True, False, True, False, False]
    assert host_probe.overlapping(steps, []) == [False] * 6


def test_a_probe_stopped_early_reports_the_periods_it_slept():
    probes = host_probe.start(30.0, [0], priority=1)   # returns once the probe is set up and measuring
    time.sleep(1.0)
    [result] = host_probe.collect(probes, stop=True)
    assert probes[0].returncode == 0
    assert 200 <= result["periods"] <= 10_000       # ~1 ms periods for about a second: stopped, not the 30 000
    assert result["cpu"] == 0 and 0 <= result["p50_ms"] <= result["max_ms"]
    assert all(w.startswith(("--rt-priority", "--lock-memory")) for w in result["warnings"])


def test_the_cli_probes_each_cpu_for_its_duration_and_refuses_a_bad_cpu_list():
    done = subprocess.run([sys.executable, str(ROOT / "tools" / "host_probe.py"), "--duration", "0.3", "--cpus", "0"],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    header, columns, row = done.stdout.splitlines()[:3]
    assert header.startswith("wake-up latency of a 1 ms sleeper per CPU, 0.3 s")
    assert row.split()[:2] == ["0", "300"]
    bad = subprocess.run([sys.executable, str(ROOT / "tools" / "host_probe.py"), "--cpus", "zero"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--cpu 'zero': expected CPU numbers" in bad.stderr


def test_the_bench_counts_the_slow_steps_half_in_a_stall_of_either_cpu():
    bench_loop = _tool("bench_loop")
    stats = LinkStats(latencies_s=[0.001, 0.003, 0.006, 0.0025], sent_s=[1.00, 1.02, 1.04, 1.06])
    probes = [{"cpu": 0, "max_ms": 8.0, "stalls": [[1.041, 8.0]]}, {"cpu": 1, "max_ms": 2.0, "stalls": [[1.0205, 2.0]]}]
    counts = bench_loop.host_stalls(probes, stats)
    assert counts["steps_over_2ms"] == 3 and counts["of_which_half_stalled_2ms"] == 2
    assert counts["slowest_half_stalled"] == [True, True, False, False]   # 6, 3, 2.5 and 1 ms
    assert counts["steps_over_5ms"] == 1 and counts["of_which_half_stalled_5ms"] == 1
    assert counts["cpus"] == [{"cpu": 0, "max_ms": 8.0, "stalls": 1}, {"cpu": 1, "max_ms": 2.0, "stalls": 1}]
