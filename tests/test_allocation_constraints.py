"""Limits hold on every command (docs/design.md §3-4), over the generated step sequences of tools/step_sequences.py.

The limits in force are computed here from the segment's failure, not read back from the allocator: the
vehicle's position limits; for the locked right tail the band −1.5 deg ± 0.05 deg; for the floating body flap
the band ± 0.05 deg about its measured position at that step. Both allocators project their command onto the
limits, so the position checks have no tolerance. MOIC's rate-limited box also holds exactly. MPCA meets the
rate limits "through the model" (soft constraints): the linear model's rate one step after each command.
"""
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from mpca.service.allocation.actuator import ActuatorModel
from mpca.service.allocation.effectiveness import LOCK_HALF_BAND_RAD
from mpca.service.allocation.moic import MOIC
from mpca.service.allocation.mpca import MPCA
from mpca.schemas.contract import USABLE
from mpca.schemas.vehicle import load_vehicle

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tools"))
from step_sequences import (FLOATING_SURFACE, LOCKED_SURFACE, SEGMENTS, generate_steps,  # noqa: E402
                            replay)

VEHICLE = load_vehicle()
MODEL = ActuatorModel.from_vehicle(VEHICLE)
DT_S = 0.02
STEPS_PER_SEGMENT = 100
LOCK_POSITION_RAD = math.radians(-1.5)   # the sequence's locked right tail
REACHABLE = ("nominal", "locked", "loss", "floating")
UNREACHABLE = ("saturated", "infeasible_target")
RATE_SOFT_TOLERANCE = 0.05    # of the 60 deg/s limit, on reachable demands; measured excess 0.32 % (locked)
RATE_BOUNDED_EXCESS = 0.15    # on unreachable demands; measured excess 1.5 % (saturated), 0.6 % (infeasible)


def limits_in_force(segment, measured_state):
    lower, upper = VEHICLE.lower_rad.copy(), VEHICLE.upper_rad.copy()
    if segment == "locked":
        j, centre = LOCKED_SURFACE, LOCK_POSITION_RAD
    elif segment == "floating":
        j = FLOATING_SURFACE
        centre = min(max(float(measured_state[j]), VEHICLE.lower_rad[j]), VEHICLE.upper_rad[j])
    else:
        return lower, upper
    lower[j], upper[j] = centre - LOCK_HALF_BAND_RAD, centre + LOCK_HALF_BAND_RAD
    return lower, upper


def run(make, seed):
    """Replay the sequence through fresh allocators (one per segment); record what each step needs checking."""
    steps = generate_steps(VEHICLE, STEPS_PER_SEGMENT, seed)
    records = []
    current = {}

    def allocate(step, demand):
        if step.index == 0:
            current["allocator"], current["previous"] = make(), VEHICLE.preferred_rad.copy()
        allocator = current["allocator"]
        if step.failure is not None:
            allocator.set_failure(step.failure)
        result = allocator.step(demand)
        records.append({"segment": step.segment, "command": result.command_rad, "status": result.status,
                        "previous": current["previous"], "state": demand.actuator_state,
                        "next_state": MODEL.predict(demand.actuator_state, result.command_rad)})
        current["previous"] = result.command_rad
        return result.command_rad

    replay(VEHICLE, steps, allocate)
    assert len(records) == STEPS_PER_SEGMENT * len(SEGMENTS)
    return records


@pytest.fixture(scope="module")
def mpca_records():
    return run(lambda: MPCA(VEHICLE), seed=11)


@pytest.fixture(scope="module")
def moic_records():
    return run(lambda: MOIC(VEHICLE), seed=11)


@pytest.mark.parametrize("which", ["mpca", "moic"])
def test_every_command_is_within_the_position_limits_in_force(which, request):
    records = request.getfixturevalue(f"{which}_records")
    for r in records:
        assert r["status"] in USABLE  # measured: all SOLVED (at eps_abs 3e-5, 2 of 600 were INACCURATE)
        lower, upper = limits_in_force(r["segment"], r["state"])
        assert np.all(r["command"] >= lower) and np.all(r["command"] <= upper), r["segment"]


@pytest.mark.parametrize("which", ["mpca", "moic"])
def test_locked_surface_stays_in_its_band_and_the_band_is_used(which, request):
    locked = [r["command"][LOCKED_SURFACE] for r in request.getfixturevalue(f"{which}_records")
              if r["segment"] == "locked"]
    assert len(locked) == STEPS_PER_SEGMENT
    for c in locked:
        assert LOCK_POSITION_RAD - LOCK_HALF_BAND_RAD <= c <= LOCK_POSITION_RAD + LOCK_HALF_BAND_RAD
    # the healthy surfaces still work hard in that segment (the band check is not vacuous: others move)
    others = np.array([r["command"] for r in request.getfixturevalue(f"{which}_records") if r["segment"] == "locked"])
    assert np.ptp(others[:, 0]) > math.radians(5.0)


def test_moic_respects_the_rate_limited_box_exactly(moic_records):
    rate_step = VEHICLE.rate_max_rad_s * DT_S
    binding = 0
    for r in moic_records:
        lower, upper = limits_in_force(r["segment"], r["state"])
        box_lower = np.maximum(lower, r["previous"] - rate_step)
        box_upper = np.minimum(upper, r["previous"] + rate_step)
        empty = box_lower > box_upper          # a failure moved the band out of one step's reach
        box_lower, box_upper = np.where(empty, lower, box_lower), np.where(empty, upper, box_upper)
        assert np.all(r["command"] >= box_lower) and np.all(r["command"] <= box_upper), r["segment"]
        binding += int(np.sum(np.isclose(np.abs(r["command"] - r["previous"]), rate_step, rtol=0, atol=1e-12)))
    assert binding > 50  # the sequences really drive the rate limit


def _rate_ratio(records, segments):
    return max(float(np.max(np.abs(r["next_state"][VEHICLE.m:]) / VEHICLE.rate_max_rad_s))
               for r in records if r["segment"] in segments)


def test_mpca_rates_through_the_model_on_reachable_demands(mpca_records):
    ratio = _rate_ratio(mpca_records, REACHABLE)
    assert ratio <= 1.0 + RATE_SOFT_TOLERANCE
    assert ratio > 0.95  # the limit is reached in these segments (measured 0.99-1.003), so the check bites


def test_mpca_rate_excess_stays_bounded_on_unreachable_demands(mpca_records):
    ratio = _rate_ratio(mpca_records, UNREACHABLE)
    assert 0.99 < ratio <= 1.0 + RATE_BOUNDED_EXCESS
