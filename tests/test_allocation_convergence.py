"""A constant reachable demand is met asymptotically by MPCA on its own linear actuator model (docs/design.md §4:
the target is "a feasible inverse of the actuator model: inputs u^r whose outputs meet the preview r").

The loop is closed on ActuatorModel.predict (the measured state passed every step), no preview (the allocator
holds the demand), y_des = G δ* for a δ* inside the limits. Measured with the default settings (u^p = minimum-energy
input): output error ≤ 2.4e-6 rad/s² by 1 s and ≤ 6e-7 from 1.5 s on, rates ≤ 1e-5 rad/s from 2 s on.

History: until commit 55fc5cd the default was u^p = δ_p; with the target's quadratic-only output penalty
(w_1 = 0) that is a ridge regression against R_r and left a steady error of 0.028-0.073 rad/s² on these demands
(these tests failed then). The ``preferred`` option still behaves so, as documented; it is pinned below.
"""
import math

import numpy as np
import pytest

from mpca.service.allocation.actuator import ActuatorModel
from mpca.service.allocation.effectiveness import axis_scale
from mpca.service.allocation.moic import MOIC
from mpca.service.allocation.mpca import MPCA
from mpca.service.allocation.settings import MPCASettings, PreferredInput, TargetSettings
from mpca.schemas.contract import USABLE, Demand
from mpca.schemas.vehicle import load_vehicle

VEHICLE = load_vehicle()
G = VEHICLE.effectiveness()
MODEL = ActuatorModel.from_vehicle(VEHICLE)
AT_REST = np.concatenate([VEHICLE.preferred_rad, np.zeros(VEHICLE.m)])
TARGETS_DEG = {"mixed": [5.0, -3.0, 4.0, -2.0, 8.0, 25.0],
               "roll": [10.0, -10.0, 0.0, 0.0, 5.0, 20.0],
               "large": [-12.0, -12.0, -12.0, -12.0, -10.0, 40.0]}
SETTLE_STEPS = 75                 # 1.5 s
OUTPUT_ERROR_RAD_S2 = 1e-4        # measured (default): ≤ 2.4e-6 by 1 s, ≤ 6e-7 from 1.5 s
RATE_AT_REST_RAD_S = 1e-4         # measured ≤ 1e-5 (default) and ≤ 2e-6 (preferred) from 2 s
DEFAULT = MPCASettings()
PREFERRED = MPCASettings(target=TargetSettings(preferred_input=PreferredInput.PREFERRED))


def closed_loop(settings, demands, x0=AT_REST):
    """(output error ‖Gδ − y‖∞, max |δ̇|, command) after each step, the state following the linear model."""
    mpca = MPCA(VEHICLE, settings)
    mpca.reset(x0)
    x, errors, rates, commands = x0.copy(), [], [], []
    for y in demands:
        result = mpca.step(Demand(y_des=y, effectiveness=G, actuator_state=x.copy()))
        assert result.status in USABLE
        x = MODEL.predict(x, result.command_rad)
        errors.append(float(np.max(np.abs(G @ x[:VEHICLE.m] - y))))
        rates.append(float(np.max(np.abs(x[VEHICLE.m:]))))
        commands.append(result.command_rad)
    return np.array(errors), np.array(rates), np.array(commands)


def demand(name):
    return G @ np.radians(TARGETS_DEG[name])


@pytest.mark.parametrize("name", list(TARGETS_DEG))
def test_constant_reachable_demand_is_met_asymptotically(name):
    errors, rates, _ = closed_loop(DEFAULT, [demand(name)] * 150)
    assert np.max(errors[SETTLE_STEPS:]) < OUTPUT_ERROR_RAD_S2
    assert np.max(rates[100:]) < RATE_AT_REST_RAD_S


def test_step_in_a_reachable_demand_is_met_asymptotically():
    first, second = demand("mixed"), G @ np.radians([-8.0, 6.0, -10.0, 3.0, 0.0, 35.0])
    errors, rates, _ = closed_loop(DEFAULT, [first] * 75 + [second] * 150)
    assert np.max(errors[75 - 10:75]) < OUTPUT_ERROR_RAD_S2          # met before the step
    assert np.max(errors[75:80]) > 0.1                               # the step really moves the demand
    assert np.max(errors[75 + SETTLE_STEPS:]) < OUTPUT_ERROR_RAD_S2  # and met again 1.5 s after it
    assert np.max(rates[-50:]) < RATE_AT_REST_RAD_S


def test_demand_reached_through_the_rate_limit_is_still_met():
    """The speed brake 20 deg away (0.33 s at 60 deg/s) and the flaps 12 deg: the rate limit is reached on the
    way, and the demand is met afterwards all the same."""
    errors, rates, _ = closed_loop(DEFAULT, [demand("large")] * 150)
    assert np.max(rates[:20]) > 0.95 * VEHICLE.rate_max_rad_s[0]
    assert np.max(errors[SETTLE_STEPS:]) < OUTPUT_ERROR_RAD_S2


@pytest.mark.parametrize("settings", [DEFAULT, PREFERRED], ids=["default", "preferred"])
@pytest.mark.parametrize("name", list(TARGETS_DEG))
def test_loop_comes_to_rest(settings, name):
    _, rates, commands = closed_loop(settings, [demand(name)] * 150)
    assert np.max(rates[100:]) < RATE_AT_REST_RAD_S
    assert math.degrees(np.max(np.abs(commands[-1] - commands[-25]))) < 1e-2


def test_preferred_option_leaves_the_ridge_compromise_of_the_target():
    """With u^p = δ_p (documented) the steady error is, to 2 %, that of min P_r‖S_y(Gu − y)‖² + R_r‖u − δ_p‖²:
    what the default (minimum-energy u^p) removes."""
    y = demand("mixed")
    errors, _, _ = closed_loop(PREFERRED, [y] * 150)
    s = PREFERRED.target
    k = axis_scale(G)[:, None] * G
    u = np.linalg.solve(s.output_slack_weight * k.T @ k + s.input_weight * np.eye(VEHICLE.m),
                        s.output_slack_weight * k.T @ (axis_scale(G) * y) + s.input_weight * VEHICLE.preferred_rad)
    ridge_error = float(np.max(np.abs(G @ u - y)))
    assert ridge_error > 0.01
    assert errors[-1] == pytest.approx(ridge_error, rel=0.02)


def test_moic_meets_the_same_demand_exactly():
    """The static baseline meets it (exact 1-norm penalty), so the demand really is reachable."""
    moic = MOIC(VEHICLE)
    y = demand("large")
    for _ in range(60):  # up to 20 deg of travel at 1.2 deg per step
        result = moic.step(Demand(y_des=y, effectiveness=G))
    np.testing.assert_allclose(G @ result.command_rad, y, rtol=0, atol=1e-9)
