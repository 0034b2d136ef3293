"""mpca-campaign without flying (sim_client/campaign: cli, driver, progress): errors, --limit, the progress line."""
import io

import pytest
import ray

from mpca.sim_client.campaign.cli import main
from mpca.sim_client.campaign.driver import DATABASE_NAME, plan_campaign, select_jobs
from mpca.sim_client.campaign.execute import is_loopback
from mpca.sim_client.campaign.progress import ProgressBar, clock_text, progress_line
from mpca.sim_client.campaign.spec import parse_campaign
from mpca.sim_client.campaign.store import ResultStore

SMALL = ('[campaign]\nname = "small"\nallocators = ["mpca", "moic"]\nduration_s = 2.0\n'
         '[grid]\nfailure_surface = ["none", "left_tail"]\n')


@pytest.mark.parametrize("content, words", [
    ('[campaign]\nallocators = ["mpca"]\n[grid]\nfailure_surface = ["nose"]\n', ["failure_surface", "nose"]),
    ('[campaign]\nallocators = ["mpca"]\nvehicle = "missing.toml"\n', ["vehicle file", "missing.toml"]),
    ("not toml = = 1\n", ["TOML"]),
])
def test_a_bad_campaign_is_one_line_and_exit_2(tmp_path, capsys, content, words):
    path = tmp_path / "bad.toml"
    path.write_text(content)
    assert main([str(path), "--out", str(tmp_path / "out")]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert captured.out == "" and len(lines) == 1 and "Traceback" not in captured.err
    for word in words:
        assert word in lines[0]


def test_limit_zero_flies_nothing_and_starts_no_ray_but_reports(tmp_path, capsys):
    path = tmp_path / "small.toml"
    path.write_text(SMALL)
    out = tmp_path / "out"
    assert main([str(path), "--out", str(out), "--limit", "0", "--report"]) == 0
    assert not ray.is_initialized()
    text = capsys.readouterr().out
    assert "0/4 runs stored" in text and (out / "report" / "report.md").exists()
    with ResultStore(out / DATABASE_NAME) as store:
        assert store.count() == 0
        assert store.query("SELECT planned, to_run FROM campaign_starts") == [{"planned": 4, "to_run": 0}]


def test_limit_takes_whole_cases_in_plan_order_after_the_stored_ones():
    plan = plan_campaign(parse_campaign({"campaign": {"allocators": ["mpca", "moic"], "duration_s": 2.0},
                                         "grid": {"delay_steps": [0, 1, 2]}}))
    first = plan.jobs[0].key
    chosen = select_jobs(plan.jobs, {first}, limit=2)
    assert [j.key for j in chosen] == [j.key for j in plan.jobs[1:4]]   # case 0's other allocator, then case 1
    assert select_jobs(plan.jobs, set(), limit=None) == list(plan.jobs)
    assert select_jobs(plan.jobs, set(), limit=0) == []


def test_the_progress_line_counts_rate_and_eta():
    assert progress_line(30, 120, 2, 5, 15.0) == ("[######------------------] 30/120 runs, 2 failed, 5 unstable, "
                                                  "2.00 runs/s, elapsed 0:15, ETA 0:45")
    assert clock_text(3725) == "1:02:05" and progress_line(0, 10, 0, 0, 0.0).endswith("ETA ?")


def test_in_a_log_the_progress_is_a_line_a_second_and_one_at_the_end():
    now = [0.0]
    stream = io.StringIO()
    bar = ProgressBar(4, stream, clock=lambda: now[0])
    for t, row in ((0.1, {"status": "ok"}), (0.5, {"status": "failed"}), (1.6, {"unstable": True}),
                   (1.7, {"status": "ok"})):
        now[0] = t
        bar.update(row)
    bar.finish()
    lines = stream.getvalue().splitlines()
    assert [line.split("] ")[1].split(" runs")[0] for line in lines] == ["1/4", "3/4", "4/4"]
    assert "1 failed, 1 unstable" in lines[-1]


@pytest.mark.parametrize("address, loopback", [("127.0.0.1:6379", True), ("localhost:6379", True),
                                               ("ray://127.0.0.1:10001", True), ("[::1]:6379", True),
                                               ("10.0.0.5:6379", False), ("ray://head:10001", False),
                                               ("auto", False)])
def test_which_addresses_are_loopback(address, loopback):
    assert is_loopback(address) is loopback
