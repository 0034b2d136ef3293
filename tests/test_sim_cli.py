"""mpca-sim (sim_client/cli.py) and the paper-table reproduction (tools/reproduce_tables.py), on short runs."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

from mpca.sim_client.cli import main

ROOT = Path(__file__).resolve().parent.parent
METRIC_KEYS = {"mse", "max_err", "roll_max", "yaw_max", "unstable"}


@pytest.mark.parametrize("allocator", ["mpca", "moic"])
def test_cli_runs_a_short_case_and_writes_the_metrics(tmp_path, capsys, allocator):
    out = tmp_path / "out.json"
    assert main(["--scenario", "T2-6", "--allocator", allocator, "--duration", "2", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    for word in ("pitch rate", "MSE", "max error", "roll rate", "yaw rate", "deg/s", "bounded", "p50", "p99",
                 "wall", "100 steps", "flow angles predicted"):   # the analytic FDM's default predictor
        assert word in text
    data = json.loads(out.read_text())
    assert METRIC_KEYS | {"wall_s", "steps"} <= set(data)
    assert data["steps"] == 100 and data["allocator"] == allocator and data["scenario"] == "T2-6"
    assert data["unstable"] is False and data["wall_s"] > 0 and data["predict_flow_angles"] is True
    for key in ("mse", "max_err", "roll_max", "yaw_max"):
        assert isinstance(data[key], float) and 0 <= data[key] < 0.1
    assert sum(data["solver"]["status_counts"].values()) == 100
    assert set(data["saturation"]["position_steps"]) == {"right_flap", "left_flap", "right_tail", "left_tail",
                                                         "body_flap", "speed_brake"}


def test_cli_unknown_scenario_is_one_line_and_exit_2(capsys):
    assert main(["--scenario", "T9-9"]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and "T9-9" in lines[0] and "T1-1" in lines[0] and "Traceback" not in captured.err


@pytest.mark.parametrize("flag, content, words", [
    ("--scenario-file", "[scenario]\nbase = 'T1-1'\n[[failure]]\nsurface = 'nose'\nkind = 'locked'\ntime_s = 1\n",
     ("scenario file", "nose")),
    ("--scenario-file", "not toml = = 1\n", ("scenario file", "TOML")),
    ("--vehicle", "[vehicle]\nname = 'x'\n", ("vehicle file",)),
])
def test_cli_bad_files_are_one_line_and_exit_2(tmp_path, capsys, flag, content, words):
    path = tmp_path / "bad.toml"
    path.write_text(content)
    argv = [flag, str(path)] + (["--scenario", "T1-1"] if flag == "--vehicle" else [])
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and all(w in err[0] for w in words)


def test_cli_missing_file_and_bad_allocator(tmp_path, capsys):
    assert main(["--scenario-file", str(tmp_path / "none.toml")]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert main(["--scenario", "T1-1", "--allocator", "bogus"]) == 2  # not a choice
    assert "invalid choice" in capsys.readouterr().err


def test_cli_scenario_file_runs(tmp_path, capsys):
    path = tmp_path / "tail.toml"
    path.write_text("[scenario]\nid = 'tail-mid'\nbase = 'T1-2'\nduration_s = 1.0\n"
                    "[[failure]]\nsurface = 'right_tail'\nkind = 'locked'\ntime_s = 0.5\n")
    assert main(["--scenario-file", str(path), "--allocator", "moic", "--flow-angles", "hold"]) == 0
    out = capsys.readouterr().out
    assert "tail-mid" in out and "right_tail locked" in out and "50 steps" in out and "flow angles held" in out


def test_cli_help_lists_flags_and_scenarios(capsys):
    assert main(["--help"]) == 0
    text = capsys.readouterr().out
    for word in ("--scenario", "--allocator", "--duration", "--json", "--vehicle", "--scenario-file",
                 "--flow-angles", "default", "T1-1", "T2-8", "rad/s"):
        assert word in text


def test_reproduce_tables_writes_json_markdown_and_plots(tmp_path):
    js, md, plots = tmp_path / "t.json", tmp_path / "t.md", tmp_path / "plots"
    proc = subprocess.run([sys.executable, str(ROOT / "tools" / "reproduce_tables.py"), "--cases", "T1-3,T2-6",
                           "--duration", "1", "--jobs", "2", "--json", str(js), "--md", str(md), "--plots",
                           str(plots)], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    data = json.loads(js.read_text())
    assert [c["id"] for c in data["cases"]] == ["T1-3", "T2-6"]
    for case in data["cases"]:
        for method in ("moic", "mpca"):
            assert METRIC_KEYS | {"wall_s", "steps"} <= set(case[method])
            assert case[method]["steps"] == 50
        assert set(case["targets"]) == {"mse_lower", "max_err_lower", "mpca_bounded", "tail_ratio", "mpca_smooth"}
        assert case["paper"]["mpca_mse"] > 0
    assert data["cases"][1]["tail_failure"] and not data["cases"][0]["tail_failure"]
    assert {"mpca_below_moic_and_bounded", "tail_moic_10x_or_unstable"} <= set(data["targets"])
    text = md.read_text()
    assert "## Table 1" in text and "## Table 2" in text and "paper ratio" in text
    assert "| T1-3 |" in text and "| T2-6 |" in text and "- T2-6: MPCA < MOIC" in text and "tail failure" in text
    assert text.strip() in proc.stdout  # the Markdown is also printed
    assert "TARGET" in proc.stdout and "Running HiGHS" not in proc.stdout
    for cid in ("T1-3", "T2-6"):
        for kind in ("rates", "surfaces"):
            png = plots / f"{cid}_{kind}.png"
            assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_reproduce_tables_unknown_case_exit_2():
    proc = subprocess.run([sys.executable, str(ROOT / "tools" / "reproduce_tables.py"), "--cases", "T1-1,X"],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1 and "X" in proc.stderr
