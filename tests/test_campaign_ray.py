"""Campaigns on a real local Ray with a real DuckDB file (sim_client/campaign: execute, store, driver, cli, report).

A tiny campaign (a few 3 s cases) runs once for the module, in this process; the stop-and-resume test runs
``mpca-campaign`` as a subprocess, interrupts it (SIGINT), kills it (SIGKILL) and resumes it. Every process a test
starts is stopped by its own pid, Ray's included, and Ray is shut down.
"""
import io
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
from dataclasses import replace
from pathlib import Path

import duckdb
import pytest
import ray

from mpca.sim_client.campaign.cases import Case, truth_scenario
from mpca.sim_client.campaign.driver import DATABASE_NAME, CampaignError, Plan, plan_campaign, run_campaign
from mpca.sim_client.campaign.execute import Job
from mpca.sim_client.campaign.flight import METRIC_COLUMNS, fly
from mpca.sim_client.campaign.report import write_report
from mpca.sim_client.campaign.spec import load_campaign_file, parse_campaign
from mpca.sim_client.report import run_case

from mpca.sim_client.campaign.cli import main

from .conftest import ROOT, free_port, wait_until

# the deterministic metrics: every METRIC_COLUMNS but the clocks
TRACKING = [c for c in METRIC_COLUMNS.values() if not c.startswith(("compute_", "call_", "run_wall"))]
TINY = {"campaign": {"name": "tiny", "allocators": ["mpca", "moic"], "duration_s": 3.0, "seed": 5},
        "grid": {"failure_surface": ["none", "right_tail"], "failure_time_s": [1.0], "lock_position_deg": [-2.0],
                 "delay_steps": [0, 2], "effectiveness_error": [0.0, 0.25]}}


def stored(database: Path) -> dict[tuple[str, str], dict]:
    with duckdb.connect(str(database), read_only=True) as con:
        result = con.execute("SELECT * FROM runs")
        names = [d[0] for d in result.description]
        rows = [dict(zip(names, r)) for r in result.fetchall()]
    keys = [(r["case_id"], r["allocator"]) for r in rows]
    assert len(keys) == len(set(keys)), "a run is stored twice"
    return dict(zip(keys, rows))


def assert_same_as_direct(row: dict, case: Case, vehicle) -> None:
    direct = fly(case, row["allocator"], vehicle).to_json()
    for key, column in METRIC_COLUMNS.items():
        if column in TRACKING:
            assert row[column] == direct[key], (column, row[column], direct[key])   # bit for bit


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    spec = parse_campaign(TINY, "tiny.toml")
    plan = plan_campaign(spec)
    failing = replace(next(c for c in plan.cases if c.failure_surface == "right_tail"), failure_time_s=99.0)
    plan = Plan(spec, plan.vehicle, plan.cases + (failing,), plan.jobs + (Job(failing, "mpca"),))
    out = tmp_path_factory.mktemp("tiny")
    progress = io.StringIO()
    try:
        outcome = run_campaign(plan, out, workers=2, stream=progress)
    finally:
        if ray.is_initialized():
            ray.shutdown()
    return plan, out, outcome, progress.getvalue(), failing


def test_the_database_holds_one_row_per_case_and_allocator_with_the_direct_runs_metrics(tiny):
    plan, out, outcome, progress, failing = tiny
    assert not ray.is_initialized()
    rows = stored(out / DATABASE_NAME)
    assert set(rows) == {j.key for j in plan.jobs} and len(rows) == len(plan.jobs) == 17
    assert outcome.complete and outcome.ran == outcome.stored_after == 17 and outcome.stored_before == 0
    assert "17/17 runs" in progress and "1 failed" in progress
    cases = {c.case_id: c for c in plan.cases}
    for (case_id, allocator), row in rows.items():
        if case_id == failing.case_id:
            continue
        assert row["status"] == "ok" and row["error"] is None and row["steps"] == 150
        assert Case(**{k: row[k] for k in Case.__dataclass_fields__}) == cases[case_id]
        assert row["compute_p99_ms"] > 0 and row["wall_s"] > 0 and row["package_version"]
        assert_same_as_direct(row, cases[case_id], plan.vehicle)
    plain = [c for c in plan.cases if not c.delay_steps and not c.effectiveness_error and c is not failing]
    assert len(plain) == 2
    for case in plain:      # an unperturbed case is the plain run_case of its scenario
        direct = run_case(truth_scenario(case, plan.vehicle), "mpca", case.duration_s).to_json()
        assert rows[(case.case_id, "mpca")]["pitch_mse"] == direct["mse"]


def test_a_case_that_raises_is_stored_as_failed_with_its_error(tiny):
    plan, out, outcome, _, failing = tiny
    row = stored(out / DATABASE_NAME)[(failing.case_id, "mpca")]
    assert row["status"] == "failed" and row["pitch_mse"] is None and row["failure_time_s"] == 99.0
    assert "ScenarioFileError" in row["error"] and "time_s = 99.0" in row["error"]


def test_the_parquet_export_and_the_report(tiny, tmp_path):
    plan, out, outcome, _, _ = tiny
    with duckdb.connect() as con:
        exported = con.execute(f"SELECT count(*), count(DISTINCT case_id) FROM read_parquet('{outcome.parquet}')"
                               ).fetchall()[0]
    assert exported == (17, 9)
    page = write_report(plan, outcome.database, tmp_path / "report")
    text = page.read_text()
    for word in ("# Campaign `tiny`", "| mpca |", "| moic |", "distributions.png", "right_tail", "Worst runs"):
        assert word in text
    for name in re.findall(r"\]\(([^)]+\.png)\)", text):
        assert (tmp_path / "report" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_summary_names_each_allocators_worst_runs_with_their_parameters(tiny):
    from mpca.sim_client.campaign.cli import _summary
    plan, out, outcome, _, failing = tiny
    text = _summary(outcome.database, [j.key for j in plan.jobs], ["mpca", "moic"])
    assert "mpca vs moic: 8 cases flown by both" in text
    assert "worst runs of mpca:" in text and "worst runs of moic:" in text
    raised = text.split("runs that raised:\n")[1].splitlines()[0]
    assert raised.startswith(f"  {failing.case_id} mpca  FAILED: ") and "ScenarioFileError" in raised
    assert "time_s = 99.0" in raised
    assert "right_tail locked at -2° at 1 s" in text and "delay 2 steps" in text and "G ±25%" in text


def test_an_output_with_runs_is_refused_without_resume_and_skipped_with_it(tiny):
    plan, out, _, _, _ = tiny
    with pytest.raises(CampaignError, match="--resume"):
        run_campaign(Plan(plan.spec, plan.vehicle, plan.cases[:2], plan.jobs[:1] + (Job(plan.cases[1], "wls"),)),
                     out, stream=io.StringIO())
    again = run_campaign(plan, out, resume=True, stream=io.StringIO())
    assert again.ran == 0 and again.stored_after == 17 and not ray.is_initialized()
    failing = plan.cases[-1]
    before = stored(out / DATABASE_NAME)[(failing.case_id, "mpca")]
    with pytest.raises(CampaignError):      # nothing is dropped before the refusal
        run_campaign(plan, out, retry_failed=True, stream=io.StringIO())
    retried = run_campaign(plan, out, resume=True, retry_failed=True, workers=1, stream=io.StringIO())
    after = stored(out / DATABASE_NAME)[(failing.case_id, "mpca")]
    assert retried.ran == 1 and retried.stored_after == 17 and not ray.is_initialized()   # flown again, failed again
    assert after["status"] == "failed" and after["finished_at"] > before["finished_at"]


# ---- a real subprocess, stopped twice and resumed -------------------------------------------------------------------
def descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (from /proc), children before grandchildren."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            ppid = int(stat.read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        children.setdefault(ppid, []).append(int(stat.parent.name))
    found, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.append(child)
            todo.append(child)
    return found


def alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


class Process:
    """A command in a subprocess; its output lines (stdout and stderr) collected; stopped by its own pid, and its
    family by theirs."""

    def __init__(self, command: list[str], env: dict | None = None):
        self.proc = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     env=env)
        self.lines: list[str] = []
        self.family: set[int] = set()
        self.killed: list[int] = []
        self._reader = threading.Thread(target=lambda: self.lines.extend(self.proc.stdout), daemon=True)
        self._reader.start()

    def done(self) -> int:
        """The runs done so far, from the campaign's progress lines."""
        counts = [int(m.group(1)) for line in list(self.lines) if (m := re.search(r"\] (\d+)/\d+ runs", line))]
        return max(counts, default=0)

    def signal(self, signum: int) -> None:
        self.family |= set(descendants(self.proc.pid))
        os.kill(self.proc.pid, signum)

    def stop(self) -> int:
        """Wait for the process (SIGKILL after 60 s), then SIGKILL anything of its family still alive (listed in
        ``self.killed``)."""
        try:
            code = self.proc.wait(60)
        except subprocess.TimeoutExpired:
            self.signal(signal.SIGKILL)
            code = self.proc.wait(10)
        self.killed = [pid for pid in self.family | set(descendants(self.proc.pid)) if alive(pid)]
        for pid in self.killed:
            os.kill(pid, signal.SIGKILL)
        assert wait_until(lambda: not any(alive(p) for p in self.family), timeout_s=30)
        self._reader.join(10)
        self.proc.stdout.close()
        return code


@pytest.fixture
def processes():
    started: list[Process] = []

    def start(command: list[str], env: dict | None = None) -> Process:
        started.append(Process(command, env))
        return started[-1]

    yield start
    for p in started:
        if p.proc.poll() is None:
            p.signal(signal.SIGKILL)
        p.stop()


def campaign_command(*args: str) -> list[str]:
    return [sys.executable, "-m", "mpca.sim_client.campaign.cli", *args]


def test_a_campaign_interrupted_then_killed_resumes_to_the_same_rows(processes, tmp_path):
    path = tmp_path / "stops.toml"
    path.write_text('[campaign]\nname = "stops"\nallocators = ["mpca", "moic"]\nduration_s = 10.0\n'
                    '[grid]\nfailure_surface = ["right_tail", "left_flap"]\nfailure_time_s = [1.0]\n'
                    'lock_position_deg = [-6.0, -2.0, 2.0, 6.0]\ndelay_steps = [0, 1]\n')
    plan = plan_campaign(load_campaign_file(path))
    out, total = tmp_path / "out", len(plan.jobs)
    assert total == 32

    first = processes(campaign_command(str(path), "--out", str(out), "--workers", "1"))
    assert wait_until(lambda: first.done() >= 2 or first.proc.poll() is not None, timeout_s=300)
    first.signal(signal.SIGINT)                          # Ctrl-C: clean stop, Ray shut down by the campaign
    assert first.stop() == 130 and any("--resume continues" in line for line in first.lines)
    assert first.family and not first.killed            # its Ray had stopped by itself
    after_interrupt = stored(out / DATABASE_NAME)
    assert 2 <= len(after_interrupt) < total

    second = processes(campaign_command(str(path), "--out", str(out), "--workers", "1", "--resume"))
    assert wait_until(lambda: second.done() >= 2 or second.proc.poll() is not None, timeout_s=300)
    second.signal(signal.SIGKILL)                        # no chance to clean up: its Ray is killed by pid here
    assert second.stop() == -signal.SIGKILL
    after_kill = stored(out / DATABASE_NAME)
    assert len(after_interrupt) + 2 <= len(after_kill) < total
    assert all(after_kill[k] == row for k, row in after_interrupt.items())

    last = processes(campaign_command(str(path), "--out", str(out), "--workers", "2", "--resume"))
    assert last.stop() == 0
    final = stored(out / DATABASE_NAME)
    assert set(final) == {j.key for j in plan.jobs}
    assert all(final[k] == row for k, row in after_kill.items())
    cases = {c.case_id: c for c in plan.cases}
    for (case_id, _), row in final.items():
        assert row["status"] == "ok"
        assert_same_as_direct(row, cases[case_id], plan.vehicle)


def test_a_campaign_joins_a_ray_cluster_by_address(processes, tmp_path, capsys):
    port = free_port()
    env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0", RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0")  # all on 127.0.0.1
    temp = Path(tempfile.mkdtemp(prefix="ray", dir="/tmp"))      # short: Ray's socket paths must fit 107 bytes
    try:
        head = processes([str(Path(sys.executable).parent / "ray"), "start", "--head", "--block", "--port", str(port),
                          "--node-ip-address", "127.0.0.1", "--num-cpus", "2", "--include-dashboard", "false",
                          "--disable-usage-stats", "--temp-dir", str(temp)], env)
        assert wait_until(lambda: any("Ray runtime started" in line for line in head.lines), timeout_s=120)
        path = tmp_path / "cluster.toml"
        path.write_text('[campaign]\nname = "cluster"\nallocators = ["mpca", "pinv"]\nduration_s = 2.0\n'
                        '[grid]\nfailure_surface = ["none", "body_flap"]\n')
        out = tmp_path / "out"
        assert main([str(path), "--out", str(out), "--address", f"127.0.0.1:{port}"]) == 0
        assert not ray.is_initialized()
        rows = stored(out / DATABASE_NAME)
        assert len(rows) == 4 and all(r["status"] == "ok" for r in rows.values())
        assert "4/4 runs stored" in capsys.readouterr().out
        # the runs were flown by the cluster's workers (their logs are in its session), not by a Ray of our own
        logs = " ".join(p.name for p in temp.glob("session_*/logs/worker-*.out"))
        assert all(f"-{r['pid']}.out" in logs for r in rows.values())
        assert list(temp.glob(f"session_*/logs/python-core-driver-*_{os.getpid()}.log"))
        head.signal(signal.SIGTERM)
        head.stop()
    finally:
        shutil.rmtree(temp, ignore_errors=True)


def test_a_local_ray_lives_on_loopback_only():
    from mpca.sim_client.campaign.execute import start_ray, stop_ray
    try:
        assert start_ray(None, 1) == 1
        nodes = ray.nodes()
        assert [n["NodeManagerAddress"] for n in nodes] == ["127.0.0.1"]
        assert ray.get(ray.remote(lambda: ray.util.get_node_ip_address()).remote()) == "127.0.0.1"
        assert ray.cluster_resources()["CPU"] == 1
    finally:
        stop_ray()
    assert not ray.is_initialized()
