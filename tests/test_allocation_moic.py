"""MOIC (service/allocation/moic.py, paper eq. 5): HiGHS against the cvxpy/Clarabel reference and an independent LP.

The independent LP is written here from eq. 5 itself (not from ``MOICProblem``) and solved by scipy's interior-point
HiGHS (``highs-ipm``), so a mistake in the builder shows even though the production solver and the reference read
the same builder data. 1-norm LPs can have ties: objectives are compared always, commands only where a range check
(min and max of every δ_j over the optimal face) shows the solution to be unique.
"""
import math
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import linprog

from mpca.service.allocation.moic import MOIC, rate_limited_box
from mpca.service.allocation.reference import ReferenceSolver
from mpca.service.allocation.settings import MOICSettings
from mpca.schemas.contract import Demand, SolveStatus
from mpca.schemas.vehicle import load_vehicle

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tools"))
from step_sequences import generate_steps, replay  # noqa: E402

VEHICLE = load_vehicle()
G_NOMINAL = VEHICLE.effectiveness()
M = VEHICLE.m
DT_S = 0.02
LAM = MOICSettings().lam
OBJECTIVE_RTOL = 1e-6    # measured: HiGHS vs the independent LP 4e-13 relative, the reference 2.2e-8
COMMAND_ATOL_RAD = 1e-6  # where the solution is unique; measured 3.2e-8 rad against the reference
UNIQUE_RANGE_RAD = 1e-7  # a δ_j whose optimal range is narrower than this counts as unique


def eq5_objective(g, y, delta, preferred):
    return float(np.abs(y - g @ delta).sum() + LAM * np.abs(delta - preferred).sum())


def independent_lp(g, y, box_lower, box_upper, preferred):
    """eq. 5 as an LP in z = [δ, s ≥ 0 (3), t ≥ 0 (m)]: min 1ᵀs + λ1ᵀt, |y − Gδ| ≤ s, |δ − δ_p| ≤ t, box on δ."""
    c = np.concatenate([np.zeros(M), np.ones(3), LAM * np.ones(M)])
    i3, im, z3, zm = np.eye(3), np.eye(M), np.zeros((3, M)), np.zeros((M, 3))
    a_ub = np.block([[g, -i3, z3], [-g, -i3, z3], [im, zm, -im], [-im, zm, -im]])
    b_ub = np.concatenate([y, -y, preferred, -preferred])
    bounds = [(box_lower[j], box_upper[j]) for j in range(M)] + [(0, None)] * (3 + M)
    best = linprog(c, A_ub=a_ub, b_ub=b_ub, bounds=bounds, method="highs-ipm")
    assert best.status == 0, best.message
    # the optimal face: every δ_j's range over {z feasible, cᵀz ≤ J* + slack}
    a_face = np.vstack([a_ub, c])
    b_face = np.concatenate([b_ub, [best.fun + 1e-10 * max(1.0, best.fun)]])
    ranges = []
    for j in range(M):
        e = np.zeros(c.size)
        e[j] = 1.0
        low = linprog(e, A_ub=a_face, b_ub=b_face, bounds=bounds, method="highs")
        high = linprog(-e, A_ub=a_face, b_ub=b_face, bounds=bounds, method="highs")
        ranges.append(-high.fun - low.fun)
    return best.fun, best.x[:M], np.array(ranges)


def random_instance(rng, reachable):
    """G near the vehicle's (each entry ±10 %, q̄ 0.6-1.4×), a random previous command (so the ±1.2 deg rate box
    bites on every surface), and a demand G δ* with δ* inside the box (reachable) or across 3× the range (not)."""
    g = G_NOMINAL * (1.0 + 0.1 * rng.standard_normal(G_NOMINAL.shape)) * rng.uniform(0.6, 1.4)
    lo, hi = VEHICLE.lower_rad, VEHICLE.upper_rad
    previous = rng.uniform(lo, hi)
    box_lower, box_upper = rate_limited_box(previous, lo, hi, VEHICLE.rate_max_rad_s, DT_S)
    if reachable:
        target = rng.uniform(box_lower, box_upper)
    else:
        target = rng.uniform(lo - (hi - lo), hi + (hi - lo))
    return g, g @ target, previous, box_lower, box_upper


def moic_pair(previous):
    production, reference = MOIC(VEHICLE), MOIC(VEHICLE, solver=ReferenceSolver())
    production.reset(previous)
    reference.reset(previous)
    return production, reference


@pytest.mark.parametrize("reachable", [True, False], ids=["reachable", "unreachable"])
def test_moic_equals_reference_and_independent_lp_on_random_instances(reachable):
    rng = np.random.default_rng(10 if reachable else 11)
    compared_commands = 0
    for _ in range(20):
        g, y, previous, box_lower, box_upper = random_instance(rng, reachable)
        production, reference = moic_pair(previous)
        got = production.step(Demand(y_des=y, effectiveness=g))
        ref = reference.step(Demand(y_des=y, effectiveness=g))
        assert got.status == ref.status == SolveStatus.SOLVED
        preferred = np.clip(VEHICLE.preferred_rad, VEHICLE.lower_rad, VEHICLE.upper_rad)
        optimum, lp_delta, ranges = independent_lp(g, y, box_lower, box_upper, preferred)

        # the command is inside the rate-limited box, exactly
        assert np.all(got.command_rad >= box_lower) and np.all(got.command_rad <= box_upper)
        # it is optimal for eq. 5 (objective evaluated at the returned command, not the solver's report)
        assert eq5_objective(g, y, got.command_rad, preferred) == pytest.approx(optimum, rel=OBJECTIVE_RTOL)
        assert production.last_solution.objective == pytest.approx(optimum, rel=OBJECTIVE_RTOL)
        assert reference.last_solution.objective == pytest.approx(production.last_solution.objective,
                                                                  rel=OBJECTIVE_RTOL)
        if reachable:
            # λ = 0.01 is an exact penalty: a reachable demand is met exactly, the rest goes to δ − δ_p
            np.testing.assert_allclose(g @ got.command_rad, y, rtol=0, atol=1e-9)
            np.testing.assert_allclose(got.unallocated, 0.0, atol=1e-9)
        else:
            assert optimum > 0.1  # the demand really is out of reach (rad/s²)
            np.testing.assert_allclose(got.unallocated, y - g @ got.command_rad, rtol=0, atol=1e-12)
        if np.all(ranges < UNIQUE_RANGE_RAD):
            compared_commands += 1
            np.testing.assert_allclose(got.command_rad, ref.command_rad, rtol=0, atol=COMMAND_ATOL_RAD)
            np.testing.assert_allclose(got.command_rad, lp_delta, rtol=0, atol=COMMAND_ATOL_RAD)
    assert compared_commands >= 10  # most instances have a unique solution: the command check really ran


def test_moic_hand_computable_single_axis_case():
    """A pitch demand with only the body flap able to move (G has one nonzero entry): δ_BF = y/G (+ box)."""
    g = np.zeros((3, M))
    g[1, 4] = -2.0
    moic = MOIC(VEHICLE)
    moic.reset(VEHICLE.preferred_rad)
    result = moic.step(Demand(y_des=np.array([0.0, -0.02, 0.0]), effectiveness=g))
    # min |−0.02 + 2δ_BF| + λ|δ_BF − δ_p|: δ_BF = 0.01 rad, approached from δ_p = 5 deg at 1.2 deg per step;
    # the surfaces without effectiveness stay at their preferred deflections
    step_rad = VEHICLE.rate_max_rad_s[4] * DT_S
    np.testing.assert_allclose(result.command_rad[4], VEHICLE.preferred_rad[4] - step_rad, atol=1e-12)
    np.testing.assert_allclose(result.command_rad[[0, 1, 2, 3, 5]], VEHICLE.preferred_rad[[0, 1, 2, 3, 5]],
                               atol=1e-12)
    for _ in range(10):  # 5 deg − 0.57 deg = 4.4 deg in all, 1.2 deg per step: four steps reach it
        result = moic.step(Demand(y_des=np.array([0.0, -0.02, 0.0]), effectiveness=g))
    np.testing.assert_allclose(result.command_rad[4], 0.01, atol=1e-12)
    np.testing.assert_allclose(result.unallocated, 0.0, atol=1e-12)


def test_moic_equals_reference_along_generated_sequences():
    """verify_offline's MOIC twin: the reference gets the production state before every step."""
    steps = generate_steps(VEHICLE, steps_per_segment=30, seed=5)
    gaps = []
    pair = {}

    def allocate(step, demand):
        if step.index == 0:
            pair["production"], pair["reference"] = MOIC(VEHICLE), MOIC(VEHICLE, solver=ReferenceSolver())
        production, reference = pair["production"], pair["reference"]
        if step.failure is not None:
            production.set_failure(step.failure)
        reference.previous_command = production.previous_command.copy()
        reference.failures = production.failures
        got, ref = production.step(demand), reference.step(demand)
        a, b = production.last_solution.objective, reference.last_solution.objective
        gaps.append(abs(a - b) / max(abs(a), 1e-3))
        assert got.status == SolveStatus.SOLVED
        return got.command_rad

    replay(VEHICLE, steps, allocate)
    assert len(gaps) == 180
    assert max(gaps) <= OBJECTIVE_RTOL
