"""Truth aerodynamics, identification and rigid body (sim_client/aero.py, sim_client/rigid_body.py)."""
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from mpca.schemas.contract import Failure, FailureKind
from mpca.schemas.vehicle import load_vehicle
from mpca.sim_client.aero import TruthAero, effectiveness_scale
from mpca.sim_client.rigid_body import RigidBody

VEH = load_vehicle()
AERO = TruthAero(VEH)
DELTA = np.radians([12.0, -7.0, 20.0, -25.0, 18.0, 55.0])


def test_jacobian_at_zero_is_the_linear_effectiveness():
    np.testing.assert_allclose(AERO.control_accel_jacobian(np.zeros(VEH.m)), VEH.effectiveness(), rtol=1e-14)
    np.testing.assert_allclose(AERO.truth_moment_jacobian(np.zeros(VEH.m)), VEH.moment_derivatives(), rtol=1e-14)


def test_truth_is_nonlinear_and_jacobians_match_finite_differences():
    scale = np.array([1.0, 0.4, 1.0, 1.0, 0.7, 1.0])
    for fn, jac in ((AERO.truth_moment, AERO.truth_moment_jacobian), (AERO.control_accel, AERO.control_accel_jacobian)):
        h = 1e-6
        fd = np.column_stack([(fn(DELTA + h * e, scale) - fn(DELTA - h * e, scale)) / (2 * h) for e in np.eye(VEH.m)])
        np.testing.assert_allclose(jac(DELTA, scale), fd, rtol=1e-7, atol=1e-9)
    # falloff: one surface's truth moment is C_δ·δ_f·tanh(δ/δ_f), below the linear C_δ·δ at large δ
    one = np.zeros(VEH.m)
    one[0] = math.radians(25.0)
    ratio = AERO.truth_moment(one)[0] / (VEH.moment_derivatives() @ one)[0]
    falloff = VEH.deflection_falloff_rad
    assert ratio == pytest.approx(falloff * math.tanh(one[0] / falloff) / one[0]) and ratio < 0.95
    # quadratic pitch term of the body flap
    bf = np.zeros(VEH.m)
    bf[4] = math.radians(15.0)
    pitch = AERO.truth_moment(bf)[1]
    flap = VEH.surfaces[4]
    expected = VEH.dynamic_pressure_pa * VEH.area_m2 * VEH.chord_m * (
        flap.cm_per_rad * falloff * math.tanh(bf[4] / falloff) + flap.cm_quadratic_per_rad2 * bf[4] ** 2)
    assert pitch == pytest.approx(expected)
    # vectorised over leading axes
    batch = np.stack([DELTA, -DELTA, np.zeros(VEH.m)])
    np.testing.assert_allclose(AERO.control_accel(batch, scale)[1], AERO.control_accel(-DELTA, scale))


def test_identification_reproduces_the_true_acceleration_with_failures():
    failures = {1: Failure(1, FailureKind.LOSS, loss_fraction=0.6), 2: Failure(2, FailureKind.LOCKED, 0.1)}
    scale = effectiveness_scale(failures, VEH.m)
    np.testing.assert_array_equal(scale, [1.0, 0.4, 1.0, 1.0, 1.0, 1.0])
    ident = AERO.identify(DELTA, scale)
    healthy = AERO.control_accel_jacobian(DELTA)
    np.testing.assert_array_equal(ident.effectiveness, healthy)  # healthy G: the allocator applies failures
    g_true = healthy * scale
    np.testing.assert_allclose(g_true @ DELTA + ident.intercept, AERO.control_accel(DELTA, scale), atol=1e-15)
    np.testing.assert_allclose(ident.control_accel, AERO.control_accel(DELTA, scale))
    # first order about δ_k: the affine model's error is second order in the step (halving it quarters the error)
    d = np.radians([1.0, -0.5, 0.8, 0.3, -1.0, 2.0])

    def affine_error(step):
        return np.abs(g_true @ (DELTA + step) + ident.intercept - AERO.control_accel(DELTA + step, scale)).max()

    assert affine_error(d) > 1e-5
    assert affine_error(d / 2) == pytest.approx(affine_error(d) / 4, rel=0.05)


def test_vehicle_trims_at_preferred_deflections():
    total = AERO.f(np.zeros(3), VEH.alpha_rad, 0.0) + AERO.control_accel(VEH.preferred_rad)
    np.testing.assert_allclose(total, 0.0, atol=1e-15)
    assert abs(AERO.control_accel(VEH.preferred_rad)[1]) > 1e-3  # the trim moment is not trivially zero
    # pitch stiffness and damping with the documented signs
    assert AERO.f(np.zeros(3), VEH.alpha_rad + 0.01, 0.0)[1] < 0
    assert AERO.f(np.array([0.0, 0.1, 0.0]), VEH.alpha_rad, 0.0)[1] < 0


def test_rigid_body_derivative_matches_aero_f_and_kinematics():
    body = RigidBody(AERO)
    rng = np.random.default_rng(2)
    for _ in range(5):
        s = np.concatenate([rng.normal(0, 0.3, 3), [VEH.alpha_rad + rng.normal(0, 0.05), rng.normal(0, 0.05)]])
        g = rng.normal(0, 0.5, 3)
        d = np.array(body.derivative(s, g))
        np.testing.assert_allclose(d[:3], AERO.f(s[:3], s[3], s[4]) + g, rtol=1e-12, atol=1e-14)
        p, q, r, a, b = s
        assert d[3] == pytest.approx(q - b * (p * math.cos(a) + r * math.sin(a)) - AERO.z_alpha * (a - VEH.alpha_rad))
        assert d[4] == pytest.approx(p * math.sin(a) - r * math.cos(a) + AERO.y_beta * b)


def test_rk4_matches_an_accurate_integration():
    body = RigidBody(AERO)

    def g_of_t(t):
        return np.array([0.3 * math.sin(3 * t), 0.5 * math.cos(2 * t), -0.2 * math.sin(5 * t)])

    s0 = np.array([0.05, 0.02, -0.03, VEH.alpha_rad, 0.01])
    ref = solve_ivp(lambda t, s: body.derivative(s, g_of_t(t)), (0, 2.0), s0, rtol=1e-11, atol=1e-13)
    s, ts, n = tuple(s0), 0.02, 2
    for k in range(100):
        t0 = k * ts
        samples = np.array([g_of_t(t0 + j * ts / (2 * n)) for j in range(2 * n + 1)])
        s = body.step(s, ts, samples)
    np.testing.assert_allclose(s, ref.y[:, -1], atol=1e-8)
