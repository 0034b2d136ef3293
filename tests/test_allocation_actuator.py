"""Actuator model of the allocator (service/allocation/actuator.py, paper eq. 6-7 and 10).

The exact zero-order-hold model is checked against an independent fine RK4 integration of the second-order
surface equation δ̈ = ωn²(δ_cmd − δ) − 2ζωn δ̇ written out here (not taken from ``continuous_model``), and the
stacked prediction (Phi, Gamma) against repeated one-step predictions.
"""
import math

import numpy as np
import pytest

from mpca.service.allocation.actuator import ActuatorModel, continuous_model, prediction_matrices, zoh_discretise
from mpca.schemas.vehicle import load_vehicle

DT_S = 0.02
RK4_SUBSTEPS = 2000          # 1e-5 s: truncation error ~ (h·ωn)^5 per substep, far below roundoff here
ZOH_RELATIVE_TOLERANCE = 1e-9  # measured: worst relative difference 3e-15 (default and case 5 sets)

DEFAULT = load_vehicle()
ACTUATOR_SETS = {
    "default (0.7; 20, 12, 10)": DEFAULT,
    "table 1 case 5 (0.5; 12, 8, 5)": DEFAULT.with_actuators(0.5, {"wing": 12.0, "tail": 8.0, "body": 5.0}),
}


def rk4_one_sample(zeta, omega_n, x0, u, dt_s=DT_S, substeps=RK4_SUBSTEPS):
    """Integrate δ̈ = ωn²(u − δ) − 2ζωn δ̇ with u held, for K samples at once: x0 (K, 2m), u (K, m)."""
    zeta, wn = np.asarray(zeta, float), np.asarray(omega_n, float)
    m = wn.size

    def f(x):
        delta, rate = x[:, :m], x[:, m:]
        return np.hstack([rate, wn**2 * (u - delta) - 2.0 * zeta * wn * rate])

    h = dt_s / substeps
    x = np.array(x0, dtype=float)
    for _ in range(substeps):
        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


def random_states_and_inputs(vehicle, samples, rng):
    lo, hi, rate = vehicle.lower_rad, vehicle.upper_rad, vehicle.rate_max_rad_s
    delta = rng.uniform(lo, hi, size=(samples, vehicle.m))
    delta_dot = rng.uniform(-2.0 * rate, 2.0 * rate, size=(samples, vehicle.m))  # beyond the limit: linear model
    u = rng.uniform(lo - 0.2, hi + 0.2, size=(samples, vehicle.m))
    return np.hstack([delta, delta_dot]), u


def relative_error(got, want):
    return float(np.max(np.abs(got - want)) / max(1.0, float(np.max(np.abs(want)))))


@pytest.mark.parametrize("name", list(ACTUATOR_SETS))
def test_zoh_prediction_equals_fine_rk4_integration(name):
    vehicle = ACTUATOR_SETS[name]
    model = ActuatorModel.from_vehicle(vehicle, DT_S)
    rng = np.random.default_rng(1)
    x0, u = random_states_and_inputs(vehicle, 64, rng)
    want = rk4_one_sample(vehicle.zeta, vehicle.omega_n_rad_s, x0, u)
    got = np.array([model.predict(x0[k], u[k]) for k in range(len(x0))])
    assert relative_error(got, want) <= ZOH_RELATIVE_TOLERANCE


def test_zoh_equals_rk4_for_random_damping_including_critical_and_overdamped():
    """ζ from 0.2 to 1.5 (ζ = 1 gives a repeated eigenvalue), ωn from 3 to 40 rad/s."""
    zeta = np.array([0.2, 0.5, 0.7, 1.0, 1.2, 1.5])
    omega_n = np.array([40.0, 3.0, 15.0, 20.0, 8.0, 30.0])
    a_act, b_act, _ = continuous_model(zeta, omega_n)
    a, b = zoh_discretise(a_act, b_act, DT_S)
    rng = np.random.default_rng(2)
    x0 = rng.normal(0.0, 0.5, size=(32, 12))
    u = rng.normal(0.0, 0.5, size=(32, 6))
    want = rk4_one_sample(zeta, omega_n, x0, u)
    got = x0 @ a.T + u @ b.T
    assert relative_error(got, want) <= ZOH_RELATIVE_TOLERANCE


def test_rk4_reference_is_sharp_enough_to_reject_a_forward_euler_model():
    """The comparison above can fail: a first-order (Euler) discretisation is off by far more than the tolerance."""
    vehicle = DEFAULT
    a_act, b_act, _ = continuous_model(vehicle.zeta, vehicle.omega_n_rad_s)
    rng = np.random.default_rng(3)
    x0, u = random_states_and_inputs(vehicle, 16, rng)
    want = rk4_one_sample(vehicle.zeta, vehicle.omega_n_rad_s, x0, u)
    euler = x0 + DT_S * (x0 @ a_act.T + u @ b_act.T)
    assert relative_error(euler, want) > 1e-3


def test_continuous_model_structure_matches_the_surface_equation():
    """eq. 6 written out for one surface: [[0, 1], [−ωn², −2ζωn]], B = [0; ωn²], C = [1, 0]."""
    zeta, wn = np.array([0.7, 0.5]), np.array([20.0, 8.0])
    a_act, b_act, c_act = continuous_model(zeta, wn)
    for j in range(2):
        idx = [j, 2 + j]
        np.testing.assert_array_equal(a_act[np.ix_(idx, idx)], [[0.0, 1.0], [-wn[j] ** 2, -2 * zeta[j] * wn[j]]])
        np.testing.assert_array_equal(b_act[idx, j], [0.0, wn[j] ** 2])
        np.testing.assert_array_equal(c_act[j, idx], [1.0, 0.0])
    # surfaces do not couple
    assert a_act[0, 3] == a_act[2, 1] == a_act[2, 3] == b_act[2, 1] == 0.0


@pytest.mark.parametrize("name", list(ACTUATOR_SETS))
def test_unit_dc_gain_and_rest_is_an_equilibrium(name):
    """A surface at rest at its command stays there: A [u; 0] + B u = [u; 0]."""
    model = ActuatorModel.from_vehicle(ACTUATOR_SETS[name], DT_S)
    u = np.radians([3.0, -7.0, 12.0, -1.0, 5.0, 33.0])
    x = np.concatenate([u, np.zeros(6)])
    np.testing.assert_allclose(model.predict(x, u), x, rtol=0, atol=1e-14)


def test_model_carries_the_vehicle_limits_and_sample_time():
    model = ActuatorModel.from_vehicle(DEFAULT)
    assert model.dt_s == DT_S and model.m == 6
    np.testing.assert_array_equal(model.u_lower, DEFAULT.lower_rad)
    np.testing.assert_array_equal(model.u_upper, DEFAULT.upper_rad)
    np.testing.assert_array_equal(model.x_upper, np.concatenate([DEFAULT.upper_rad, DEFAULT.rate_max_rad_s]))
    np.testing.assert_array_equal(model.x_lower, np.concatenate([DEFAULT.lower_rad, -DEFAULT.rate_max_rad_s]))
    assert math.isclose(DEFAULT.rate_max_rad_s[0], math.radians(60.0))


@pytest.mark.parametrize("horizon", [1, 3, 10])
def test_prediction_matrices_reproduce_repeated_one_step_predictions(horizon):
    model = ActuatorModel.from_vehicle(ACTUATOR_SETS["table 1 case 5 (0.5; 12, 8, 5)"])
    phi, gamma = prediction_matrices(model.a, model.b, horizon)
    n, m = model.b.shape
    assert phi.shape == (horizon * n, n) and gamma.shape == (horizon * n, horizon * m)
    rng = np.random.default_rng(4)
    for _ in range(5):
        x0 = rng.normal(0.0, 0.3, n)
        inputs = rng.normal(0.0, 0.3, (horizon, m))
        stacked = phi @ x0 + gamma @ inputs.ravel()
        x = x0
        for i in range(horizon):
            x = model.predict(x, inputs[i])
            np.testing.assert_allclose(stacked[i * n:(i + 1) * n], x, rtol=0, atol=1e-12)


def test_prediction_is_causal():
    """Gamma is block lower triangular: u_j does not move x_i for i ≤ j (X = [x_1..x_N], U = [u_0..u_{N−1}])."""
    model = ActuatorModel.from_vehicle(DEFAULT)
    horizon, n, m = 6, 12, 6
    _, gamma = prediction_matrices(model.a, model.b, horizon)
    for i in range(horizon):
        for j in range(horizon):
            block = gamma[i * n:(i + 1) * n, j * m:(j + 1) * m]
            if j > i:
                assert not block.any()
            else:
                np.testing.assert_allclose(block, np.linalg.matrix_power(model.a, i - j) @ model.b, atol=1e-14)
