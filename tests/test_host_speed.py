"""tools/host_speed.py: the speed of a thread that sleeps as the loop does, against a busy one."""
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TOOL = ROOT / "tools" / "host_speed.py"


def test_the_probe_reports_both_speeds_and_their_ratio(tmp_path):
    out = tmp_path / "speed.json"
    run = subprocess.run([sys.executable, str(TOOL), "--periods", "5", "--work-ms", "0.5", "--busy-s", "0.2",
                          "--cpu", "0", "--json", str(out)], capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    result = json.loads(out.read_text())
    assert result["periods"] == 5 and result["cpu"] == 0 and result["sleep_ms"] == 20.0
    after, busy = result["after_sleep_us_per_chunk"], result["busy_us_per_chunk"]
    assert after > 0 and busy > 0
    assert result["busy_p10_us_per_chunk"] <= busy   # a quarter of all slices are at or under the second half's p50
    assert abs(result["slowdown_after_sleep"] - after / busy) < 1e-9
    assert "slowdown after a sleep" in run.stdout


def test_a_cpu_the_machine_lacks_is_a_clear_error():
    run = subprocess.run([sys.executable, str(TOOL), "--cpu", "4096"], capture_output=True, text=True, timeout=60)
    assert run.returncode == 2 and "--cpu 4096" in run.stderr


def test_the_bench_compares_the_real_time_step_with_the_lockstep_one():
    spec = importlib.util.spec_from_file_location("bench_loop", ROOT / "tools" / "bench_loop.py")
    bench_loop = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench_loop)
    lockstep = {"allocator_stages_us": {"decode": {"p50_us": 60.0}, "allocate": {"p50_us": 190.0}}}
    realtime = {"allocator_stages_us": {"decode": {"p50_us": 130.0}, "allocate": {"p50_us": 370.0}}}
    assert bench_loop.stage_cost_ratio(lockstep, realtime) == 2.0
    assert bench_loop.stage_cost_ratio({"allocator_stages_us": {}}, realtime) is None   # no timing answer
