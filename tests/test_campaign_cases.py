"""Campaign files, case expansion and ids, and the perturbation links (sim_client/campaign: spec, cases, perturb).

No Ray and no database here: these are the pure parts. The closed-loop checks fly a few seconds in-process.
"""
import math
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from mpca.schemas.contract import Demand, Failure, FailureKind
from mpca.schemas.vehicle import DEFAULT_VEHICLE, load_vehicle
from mpca.service.allocator import Allocator
from mpca.sim_client.campaign.cases import (Case, column_factors, expand, model_vehicle, truth_scenario,
                                            vehicle_digest)
from mpca.sim_client.campaign.flight import fly, report_columns
from mpca.sim_client.campaign.perturb import CommandDelayLink, EffectivenessErrorLink, perturbed_demand
from mpca.sim_client.campaign.spec import CampaignFileError, load_campaign_file, parse_campaign
from mpca.sim_client.report import run_case
from mpca.sim_client.scenarios import load_scenario_file, scenario_vehicle

VEHICLE = load_vehicle()
DIGEST = vehicle_digest(DEFAULT_VEHICLE)


def spec_of(grid=None, random=None, **head):
    data = {"campaign": {"allocators": ["mpca", "moic"], "duration_s": 4.0, "seed": 7, **head}}
    if grid is not None:
        data["grid"] = grid
    if random is not None:
        data["random"] = random
    return parse_campaign(data, "test.toml")


def cases_of(**kwargs):
    return expand(spec_of(**kwargs), VEHICLE, DIGEST)


# ---- campaign files -----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("data, words", [
    ({"campaign": {"allocators": ["mpca"], "colour": 1}}, ["campaign", "colour"]),
    ({"campaign": {"allocators": ["mpca"]}, "grid": {"zeta_wing": [0.7]}}, ["grid", "zeta_wing"]),
    ({"campaign": {"allocators": ["mpca", "simplex"]}}, ["allocators", "simplex"]),
    ({"campaign": {"allocators": ["mpca"], "duration_s": -1}}, ["duration_s", "-1"]),
    ({"campaign": {"allocators": ["mpca"]}, "grid": {"zeta": [0.7, -0.2]}}, ["grid.zeta[1]", "-0.2", "> 0"]),
    ({"campaign": {"allocators": ["mpca"]}, "grid": {"zeta": 0.7}}, ["grid.zeta", "0.7", "list"]),
    ({"campaign": {"allocators": ["mpca"]}, "grid": {"delay_steps": [1.5]}}, ["delay_steps[0]", "1.5", "integer"]),
    ({"campaign": {"allocators": ["mpca"]}, "grid": {"failure_kind": ["stuck"]}}, ["failure_kind[0]", "stuck"]),
    ({"campaign": {"allocators": ["mpca"]}, "grid": {"effectiveness_error": [1.5]}},
     ["effectiveness_error[0]", "1.5", "≤ 1"]),
    ({"campaign": {"allocators": ["mpca"]}, "random": {"zeta": {"min": 0.5, "max": 0.9}}}, ["samples", "None"]),
    ({"campaign": {"allocators": ["mpca"]}, "random": {"samples": 2, "zeta": {"min": 0.9, "max": 0.5}}},
     ["random.zeta", "min ≤ max"]),
    ({"campaign": {"allocators": ["mpca"]}, "random": {"samples": 2, "zeta": {"low": 0.5, "max": 0.9}}},
     ["random.zeta", "low"]),
    ({"campaign": {"allocators": ["mpca"]}, "random": {"samples": 2, "failure_surface": {"min": 0, "max": 1}}},
     ["random.failure_surface", "list"]),
    ({"campaign": {"allocators": ["mpca"]}, "grid": {"zeta": [0.7]}, "random": {"samples": 1, "zeta": [0.5]}},
     ["zeta", "both"]),
    ({"grid": {"zeta": [0.7]}}, ["[campaign]"]),
])
def test_a_bad_campaign_file_is_refused_naming_key_and_value(data, words):
    with pytest.raises(CampaignFileError) as err:
        parse_campaign(data, "bad.toml")
    for word in words:
        assert word in str(err.value)


@pytest.mark.parametrize("kwargs, words", [
    ({"grid": {"failure_surface": ["nose"]}}, ["grid.failure_surface", "nose", "right_tail"]),
    ({"grid": {"failure_surface": ["right_tail"], "failure_time_s": [3.0, 9.0]}},
     ["grid.failure_time_s", "9.0", "duration_s"]),
    ({"random": {"samples": 1, "failure_time_s": {"min": 0.0, "max": 5.0}}, "grid": {"failure_surface": ["left_tail"]}},
     ["random.failure_time_s", "5.0"]),
    ({"grid": {"failure_surface": ["left_flap"], "failure_kind": ["loss"]}}, ["loss_fraction", "missing"]),
])
def test_a_campaign_that_cannot_fly_on_the_vehicle_is_refused(kwargs, words):
    with pytest.raises(CampaignFileError) as err:
        cases_of(**kwargs)
    for word in words:
        assert word in str(err.value)


def test_the_shipped_campaign_files_expand():
    for name, at_least in (("example.toml", 30), ("dispersion_1000.toml", 1000)):
        spec = load_campaign_file(DEFAULT_VEHICLE.parent.parent / "campaigns" / name)
        assert len(expand(spec, VEHICLE, DIGEST)) >= at_least


# ---- expansion and ids --------------------------------------------------------------------------------------------
def test_grid_times_samples_with_the_canonical_form_dropping_what_a_case_does_not_use():
    cases = cases_of(grid={"failure_surface": ["none", "right_tail"], "lock_position_deg": [-3.0, 3.0]},
                     random={"samples": 3, "zeta": {"min": 0.4, "max": 0.9}})
    assert len(cases) == 3 * (1 + 2)           # the healthy case does not care about the lock position
    healthy = [c for c in cases if c.failure_surface == "none"]
    assert all(c.failure_kind is None and c.lock_position_deg is None and c.failure_time_s is None for c in healthy)
    assert len({c.zeta for c in cases}) == 3 and len({c.seed for c in cases}) == 3
    assert all(0.4 <= c.zeta <= 0.9 and round(c.zeta, 4) == c.zeta for c in cases)
    assert len({c.case_id for c in cases}) == len(cases)
    assert {c.lock_position_deg for c in cases if c.failure_surface == "right_tail"} == {-3.0, 3.0}


def test_a_lock_beyond_the_surface_limits_is_clipped_and_loss_and_in_place_are_canonical():
    cases = cases_of(grid={"failure_surface": ["speed_brake", "body_flap"], "lock_position_deg": [-25.0, IN]})
    by = {(c.failure_surface, c.lock_position_deg) for c in cases}
    assert by == {("speed_brake", 0.0), ("speed_brake", None), ("body_flap", -20.0), ("body_flap", None)}
    loss = cases_of(grid={"failure_surface": ["left_tail"], "failure_kind": ["loss", "floating"],
                          "loss_fraction": [0.5], "lock_position_deg": [4.0]})
    assert {(c.failure_kind, c.loss_fraction, c.lock_position_deg) for c in loss} == {("loss", 0.5, None),
                                                                                      ("floating", None, None)}


IN = "in_place"


def test_case_ids_are_stable_across_processes_and_change_with_every_parameter():
    case = cases_of(grid={"failure_surface": ["right_tail"], "lock_position_deg": [-1.5]})[0]
    code = ("from mpca.sim_client.campaign.cases import Case; import json, sys; "
            "print(Case(**json.loads(sys.argv[1])).case_id)")
    other = subprocess.run([sys.executable, "-c", code, case.canonical_json()], capture_output=True, text=True,
                           check=True, timeout=60).stdout.strip()
    assert other == case.case_id and len(case.case_id) == 16
    # the id scheme is part of the results' format: --resume on an older database relies on it
    assert Case(**case.params()).case_id == case.case_id
    assert case.canonical_json().startswith('{"delay_steps":0,"duration_s":4.0,"effectiveness_error":0.0,')
    changed = [replace(case, **{k: v}) for k, v in (("zeta", 0.5), ("seed", 8), ("delay_steps", 1),
                                                     ("lock_position_deg", -1.0), ("vehicle_digest", "x"))]
    assert len({c.case_id for c in changed} | {case.case_id}) == len(changed) + 1


def test_draws_stay_put_when_samples_or_axes_are_added():
    few = cases_of(random={"samples": 2, "zeta": {"min": 0.4, "max": 0.9}})
    more = cases_of(random={"samples": 5, "zeta": {"min": 0.4, "max": 0.9},
                            "delay_steps": {"min": 0, "max": 3}})
    assert [c.zeta for c in few] == [c.zeta for c in more[:2]]
    assert [c.seed for c in few] == [c.seed for c in more[:2]]
    assert set(c.delay_steps for c in more) <= {0, 1, 2, 3}


# ---- the truth, the model and the effectiveness error -------------------------------------------------------------
def test_without_model_error_the_allocator_models_the_truth_exactly():
    case = cases_of(grid={"omega_n_tail_rad_s": [8.0]})[0]
    truth = scenario_vehicle(truth_scenario(case, VEHICLE), VEHICLE)
    assert model_vehicle(case, VEHICLE).surfaces == truth.surfaces
    off = model_vehicle(replace(case, model_zeta_error=-0.2, model_omega_n_error=0.25), VEHICLE)
    assert [s.zeta for s in off.surfaces] == pytest.approx([0.56] * 6)
    assert [s.omega_n_rad_s for s in off.surfaces] == pytest.approx([25.0, 25.0, 10.0, 10.0, 12.5, 12.5])


def test_column_factors_are_seeded_and_within_the_spread():
    case = cases_of()[0]
    assert np.array_equal(column_factors(case, 6), np.ones(6))
    spread = replace(case, effectiveness_error=0.2)
    f = column_factors(spread, 6)
    assert np.array_equal(f, column_factors(spread, 6)) and np.all(np.abs(f - 1.0) <= 0.2) and np.ptp(f) > 0
    assert not np.array_equal(f, column_factors(replace(spread, seed=spread.seed + 1), 6))


def test_the_told_demand_fits_the_measured_acceleration_at_the_operating_point():
    G = np.array([[1.0, -2.0], [0.5, 4.0], [0.0, 1.0]])
    delta = np.array([0.1, -0.2])
    demand = Demand(y_des=np.array([1.0, 2.0, 3.0]), effectiveness=G, preview=np.ones((2, 3)),
                    actuator_state=np.array([0.1, -0.2, 0.0, 0.0]))
    factors, scale = np.array([1.5, 0.8]), np.array([1.0, 0.5])     # surface 1 has lost half its effectiveness
    told = perturbed_demand(demand, factors, scale)
    assert np.allclose(told.effectiveness, [[1.5, -1.6], [0.75, 3.2], [0.0, 0.8]])
    # G'_t δ + ε' = G_t δ + ε: the shift of y_des is (G'_t − G_t) δ
    shift = (told.effectiveness * scale - G * scale) @ delta
    assert np.allclose(told.y_des - demand.y_des, shift) and np.allclose(shift, [0.05 - 0.04, 0.025 + 0.08, 0.02])
    assert np.allclose(told.preview - demand.preview, shift)
    blind = perturbed_demand(replace(demand, actuator_state=None), factors, scale)
    assert np.array_equal(blind.y_des, demand.y_des)


def _demands(n: int):
    """A short sequence of demands: y_des sweeping, G the vehicle's, the measured state moving."""
    G = VEHICLE.effectiveness()
    for k in range(n):
        x = np.concatenate([VEHICLE.preferred_rad + 0.002 * k, np.zeros(6)])
        yield Demand(y_des=np.array([0.0, -0.3 + 0.02 * k, 0.01]), effectiveness=G, actuator_state=x, sequence=k)


def test_the_effectiveness_link_is_the_allocator_on_the_told_demand_and_follows_loss_failures():
    factors = np.array([1.1, 0.9, 1.2, 0.8, 1.05, 0.95])
    link = EffectivenessErrorLink(Allocator(VEHICLE, "pinv"), factors)
    plain = Allocator(VEHICLE, "pinv")
    loss = Failure(surface=2, kind=FailureKind.LOSS, loss_fraction=0.5)
    scale = np.ones(6)
    for k, demand in enumerate(_demands(8)):
        if k == 3:
            link.set_failure(loss)
            plain.set_failure(loss)
            scale[2] = 0.5
        if k == 6:
            link.set_failure(Failure(surface=2, kind=FailureKind.NONE))
            plain.set_failure(Failure(surface=2, kind=FailureKind.NONE))
            scale[2] = 1.0
        expected = plain.step(perturbed_demand(demand, factors, scale)).command_rad
        assert np.array_equal(link.step(demand).command_rad, expected)


def test_the_delay_link_applies_the_command_d_steps_late_holding_the_first_measured_deflection():
    delayed, plain = CommandDelayLink(Allocator(VEHICLE, "wls"), 2), Allocator(VEHICLE, "wls")
    demands = list(_demands(6))
    got = [delayed.step(d).command_rad for d in demands]
    want = [plain.step(d).command_rad for d in demands]
    assert np.array_equal(got[0], demands[0].actuator_state[:6]) and np.array_equal(got[1], got[0])
    for k in range(2, 6):
        assert np.array_equal(got[k], want[k - 2])
    with pytest.raises(ValueError):
        CommandDelayLink(plain, 0)


# ---- flying a case ------------------------------------------------------------------------------------------------
def test_an_unperturbed_case_flies_exactly_as_the_same_scenario_file(tmp_path):
    case = cases_of(grid={"failure_surface": ["right_tail"], "failure_time_s": [1.0], "lock_position_deg": [-1.5],
                          "omega_n_tail_rad_s": [8.0]})[0]
    path = tmp_path / "same.toml"
    path.write_text('[scenario]\nduration_s = 4.0\nbase = "T1-1"\n[actuators]\nomega_n_tail_rad_s = 8.0\n'
                    '[[failure]]\nsurface = "right_tail"\nkind = "locked"\ntime_s = 1.0\nposition_deg = -1.5\n')
    direct = run_case(load_scenario_file(path), "mpca", 4.0).to_json()
    flown = fly(case, "mpca", VEHICLE).to_json()
    for key in ("mse", "max_err", "roll_mse", "roll_max", "yaw_mse", "yaw_max", "unstable", "steps"):
        assert flown[key] == direct[key], key
    assert flown["steps"] == 200 and not flown["unstable"]


def test_mismatch_changes_the_flight_and_a_delay_costs_mpca_tracking():
    case = cases_of(grid={"failure_surface": ["right_tail"], "failure_time_s": [1.0], "lock_position_deg": [-3.0]})[0]
    nominal = fly(case, "mpca", VEHICLE).to_json()
    for changed in (replace(case, effectiveness_error=0.3), replace(case, model_omega_n_error=0.4),
                    replace(case, delay_steps=3)):
        flown = fly(changed, "mpca", VEHICLE).to_json()
        assert flown["steps"] == nominal["steps"] and flown["mse"] != nominal["mse"]
    assert fly(replace(case, delay_steps=3), "mpca", VEHICLE).to_json()["mse"] > nominal["mse"]


def test_report_columns_keep_every_scalar_of_the_report_under_a_flat_name():
    report = {"scenario": "x", "allocator": "mpca", "mse": 1e-8, "max_err": 2e-4, "unstable": False,
              "unstable_time_s": None, "steps": 100, "wall_s": 0.3,
              "solver": {"status_counts": {"SOLVED": 100}, "iterations_p50": 12.0},
              "chatter": {"travel ratio": 1.2, "reversals": 3}, "new_top_level": 0.5, "series": [1, 2]}
    row = report_columns(report)
    assert row["pitch_mse"] == 1e-8 and row["pitch_max_err"] == 2e-4 and row["run_wall_s"] == 0.3
    assert row["solver_status_counts_solved"] == 100 and row["chatter_travel_ratio"] == 1.2
    assert row["chatter_reversals"] == 3 and row["new_top_level"] == 0.5 and row["roll_mse"] is None
    assert "scenario" not in row and "series" not in row and '"series": [1, 2]' in row["report_json"]
    assert math.isfinite(row["solver_iterations_p50"])
