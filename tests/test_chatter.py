"""Command smoothness: the chatter measures (mpca.sim_client.chatter) and MPCA's commands against them.

The measures on hand-made series; then MPCA: the target QP inverts the actuator model, whose ZOH sampling zero
near −1 makes any step in what the target must meet ring at 25 Hz. Before the G-drift correction the step came
from each refresh of the QP matrices (service/allocation/target.py); these tests fly that mechanism open loop
and the T1-2 case closed loop, with the correction and without it (the behaviour before).
"""
import json
import math

import numpy as np
import pytest

from mpca.service.allocation.mpca import MPCA
from mpca.service.allocation.settings import MPCASettings
from mpca.schemas.contract import Demand, Failure, FailureKind
from mpca.schemas.vehicle import load_vehicle
from mpca.sim_client.chatter import REVERSAL_DEG, chatter_metrics, surface_chatter
from mpca.sim_client.report import run_case
from mpca.sim_client.scenarios import SCENARIOS

DT = 0.02
VEHICLE = load_vehicle().with_actuators(0.7, {"wing": 12.0, "tail": 8.0, "body": 5.0})  # T1-2's actuators
G = VEHICLE.effectiveness()
M = VEHICLE.m
NAMES = [s.name for s in VEHICLE.surfaces]
BEFORE = MPCASettings(effectiveness_drift_correction=False, effectiveness_refresh_change=1e-3)   # as it was
FINE_REFRESH = MPCASettings(effectiveness_refresh_change=1e-3)   # the correction on, refreshes as frequent


# ---- the measures ---------------------------------------------------------------------------------------------------
def test_smooth_command_that_the_surface_follows_has_no_chatter():
    t = DT * np.arange(500)
    deflection = np.radians(2.0 * np.sin(2 * math.pi * 0.5 * t))
    command = np.roll(deflection, -3)          # a lead of three steps: same travel, same shape
    command[-3:] = deflection[-1]
    s = surface_chatter(command, deflection)
    assert s.travel_ratio == pytest.approx(1.0, abs=0.02)
    assert s.reversal_share == 0.0
    assert s.high_frequency_share < 0.01            # the hold at the end leaks a little above 5 Hz
    assert s.max_jump_deg == pytest.approx(2.0 * 2 * math.pi * 0.5 * DT, rel=0.01)   # the sine's largest slope


def test_period_two_oscillation_about_a_smooth_path_is_all_chatter():
    n = 400
    deflection = np.radians(np.linspace(1.0, 2.0, n))
    command = deflection + np.radians(0.3) * (-1.0) ** np.arange(n)      # ±0.3 deg at 25 Hz
    s = surface_chatter(command, deflection)
    assert s.reversal_share == 1.0                 # every step reverses by 0.6 deg (one step's ramp aside)
    assert s.high_frequency_share > 0.99
    assert s.max_jump_deg == pytest.approx(0.6, abs=0.01)
    assert s.travel_ratio == pytest.approx(0.6 * (n - 1) / 1.0, rel=0.01)


def test_reversals_count_only_above_the_threshold():
    small, large = math.radians(0.8 * REVERSAL_DEG), math.radians(1.5 * REVERSAL_DEG)
    command = np.array([0.0, small, 0.0, large, 0.0, 0.0])   # Δc = +s, −s, +L, −L, 0
    s = surface_chatter(command, np.zeros(6))
    assert s.reversal_share == pytest.approx(2 / 4)          # −s is too small; +L, −L reverse by more
    assert s.travel_ratio is None                            # no deflection travel: no ratio


def test_overall_pools_the_travels_and_takes_the_worst_surface():
    n = 300
    smooth = np.radians(np.linspace(0.0, 3.0, n))
    chatter = smooth + np.radians(0.2) * (-1.0) ** np.arange(n)
    out = chatter_metrics(np.column_stack([smooth, chatter]), np.column_stack([smooth, smooth]), ["a", "b"])
    per = out["surfaces"]
    assert per["a"]["reversal_share"] == 0.0 and per["b"]["reversal_share"] == 1.0
    assert out["overall"]["reversal_share"] == 1.0 and out["overall"]["reversal_worst_surface"] == "b"
    total_cmd = per["a"]["command_travel_deg"] + per["b"]["command_travel_deg"]
    assert out["overall"]["travel_ratio"] == pytest.approx(total_cmd / 6.0, rel=1e-6)
    assert out["overall"]["max_jump_deg"] == pytest.approx(per["b"]["max_jump_deg"])


# ---- MPCA ---------------------------------------------------------------------------------------------------------
def fly_drifting_effectiveness(settings: MPCASettings, steps: int = 300) -> dict:
    """A constant reachable demand while G grows 2e-5 per step (as θ drifts in the closed loop), surfaces on
    the allocator's own model: G crosses the 0.1 % refresh threshold every 50 steps."""
    mpca = MPCA(VEHICLE, settings)
    hold = VEHICLE.preferred_rad + np.radians([2.0, 2.0, 1.0, 1.0, 1.0, 0.0])
    x = np.concatenate([hold, np.zeros(M)])
    mpca.reset(x.copy())
    y = G @ hold
    commands, positions = [], []
    for k in range(steps):
        result = mpca.step(Demand(y_des=y, effectiveness=G * (1.0 + 2e-5 * k), actuator_state=x.copy()))
        commands.append(result.command_rad)
        positions.append(x[:M].copy())
        x = mpca.model.predict(x, result.command_rad)
    return chatter_metrics(np.array(commands), np.array(positions), NAMES)["overall"]


def test_refreshing_the_matrices_does_not_ring_the_target():
    before, after = fly_drifting_effectiveness(BEFORE), fly_drifting_effectiveness(FINE_REFRESH)
    assert before["travel_ratio"] > 5 and before["reversal_share"] > 0.1    # each refresh rings at 25 Hz
    assert after["travel_ratio"] < 1.5 and after["reversal_share"] == 0.0


@pytest.fixture(scope="module")
def t1_2_runs():
    """T1-2 (ζ 0.7; ωn 12, 8, 5), 15 s: the refreshes at steps 250, 352, 471, 601 rang before."""
    return {name: run_case(SCENARIOS["T1-2"], "mpca", 15.0, settings=settings)
            for name, settings in (("before", BEFORE), ("after", MPCASettings()))}


def _chatter(report):
    return chatter_metrics(report.result.command, report.result.deflection, report.surface_names)


def test_t1_2_commands_are_smooth(t1_2_runs):
    after = _chatter(t1_2_runs["after"])
    assert after["overall"]["travel_ratio"] <= 1.5
    assert all(s["reversal_share"] < 0.01 for s in after["surfaces"].values())
    assert after["overall"]["max_jump_deg"] < 1.2          # what the 60 deg/s rate limit allows in a step


def test_t1_2_chattered_without_the_drift_correction(t1_2_runs):
    """The same run with the correction off: the chatter the issue measured (travel several times the
    surfaces', a period-two oscillation), so the test above can tell."""
    before = _chatter(t1_2_runs["before"])
    assert before["overall"]["travel_ratio"] > 3
    assert before["overall"]["reversal_share"] > 0.02
    assert before["overall"]["high_frequency_share"] > 0.9


def test_smooth_commands_track_no_worse(t1_2_runs):
    mse = {k: r.result.metrics.pitch_mse for k, r in t1_2_runs.items()}
    assert mse["after"] < 1.5 * mse["before"]


def test_locked_surface_leaves_no_ridge_residual_in_the_target():
    """Right flap locked at 0, a reachable pitch demand: the weighted minimum-energy u^p leaves the flap at its
    lock and the others meet the demand exactly (with W = I they missed it by 0.01 rad/s², the ridge compromise
    of R_r against a u^p the box refused)."""
    mpca = MPCA(VEHICLE)
    mpca.set_failure(Failure(surface=0, kind=FailureKind.LOCKED, position_rad=0.0))
    x = np.concatenate([VEHICLE.preferred_rad, np.zeros(M)])
    y = G @ VEHICLE.preferred_rad + np.array([0.0, -0.3, 0.0])
    for _ in range(150):
        x[0] = x[M] = 0.0                                   # the flap does not move, whatever it is told
        result = mpca.step(Demand(y_des=y, effectiveness=G, actuator_state=x.copy()))
        x = mpca.model.predict(x, result.command_rad)
    x[0] = x[M] = 0.0
    assert np.max(np.abs(G @ x[:M] - y)) < 1e-6
    assert abs(math.degrees(result.command_rad[0])) < 1e-3   # commanded where it is stuck


def test_locked_flap_costs_no_more_than_nominal(t1_2_runs):
    """T2-2 is T1-2 with the right flap locked at 0: it cost 3.4× the nominal pitch-rate MSE before."""
    locked = run_case(SCENARIOS["T2-2"], "mpca", 15.0)
    assert locked.result.metrics.pitch_mse < 1.3 * t1_2_runs["after"].result.metrics.pitch_mse
    flap = _chatter(locked)
    assert flap["overall"]["travel_ratio"] <= 1.5
    assert all(s["reversal_share"] < 0.01 for s in flap["surfaces"].values())


# ---- in every run's metrics ---------------------------------------------------------------------------------------
def test_cli_summary_json_and_rerun_end_event_carry_the_measures(tmp_path, capsys):
    from mpca.sim_client.cli import main

    from .test_telemetry import flat, read_recording
    out_json, rrd = tmp_path / "run.json", tmp_path / "run.rrd"
    assert main(["--scenario", "T2-6", "--allocator", "moic", "--duration", "2", "--json", str(out_json),
                 "--rerun", f"save={rrd}"]) == 0
    summary = capsys.readouterr().out
    doc = json.loads(out_json.read_text())
    overall, surfaces = doc["chatter"]["overall"], doc["chatter"]["surfaces"]
    assert set(surfaces) == set(NAMES)
    assert surfaces["right_tail"]["travel_ratio"] is None          # locked at -1.5 deg: it does not move
    assert 0.5 < overall["travel_ratio"] < 1.5 and overall["reversal_share"] == 0.0   # MOIC follows its box
    line = [t for t in summary.splitlines() if t.startswith("commands")]
    assert len(line) == 1 and f"{overall['travel_ratio']:.2f}x surface travel" in line[0]
    end = flat(read_recording(rrd)["events"]["TextLog:text"])[-1]
    assert end.startswith("end after 100 steps") and line[0].split(maxsplit=1)[1] in end


# ---- in the tables --------------------------------------------------------------------------------------------------
def _tables_module():
    import importlib.util
    from pathlib import Path
    path = Path(__file__).resolve().parent.parent / "tools" / "reproduce_tables.py"
    spec = importlib.util.spec_from_file_location("reproduce_tables", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _metrics(mse: float, travel: float, reversal_shares: dict) -> dict:
    surfaces = {n: {"reversal_share": s} for n, s in reversal_shares.items()}
    return {"mse": mse, "max_err": 1e-3, "unstable": False, "unstable_time_s": None,
            "chatter": {"overall": {"travel_ratio": travel}, "surfaces": surfaces}}


def test_tables_judge_smoothness_on_every_surface_and_the_spread_of_mpca():
    rt = _tables_module()
    moic = _metrics(1e-6, 1.0, {"a": 0.0, "b": 0.0})
    smooth, zigzag = _metrics(2e-8, 1.02, {"a": 0.0, "b": 0.009}), _metrics(3e-8, 1.2, {"a": 0.0, "b": 0.011})
    assert rt.judge(smooth, moic, tail=False)["mpca_smooth"] is True
    assert rt.judge(zigzag, moic, tail=False)["mpca_smooth"] is False           # one surface over 1 %
    assert rt.judge(_metrics(2e-8, 1.6, {"a": 0.0}), moic, tail=False)["mpca_smooth"] is False
    rows = [{"id": cid, "mpca": met, "targets": {}} for cid, met in
            (("T1-1", smooth), ("T1-2", _metrics(3.9e-8, 1.0, {})), ("T1-3", _metrics(4.1e-8, 1.0, {})))]
    spread = rt.mse_spread(rows)
    assert spread["best"] == "T1-1" and spread["worst"] == "T1-3" and spread["holds"] is False
    assert spread["ratio"] == pytest.approx(4.1 / 2.0)
    assert rt.mse_spread(rows[:2])["holds"] is True
