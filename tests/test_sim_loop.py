"""The closed loop (sim_client/loop.py) with the controller and predictor (sim_client/controller.py)."""
import math

import numpy as np
import pytest

from mpca.schemas.contract import AllocationResult, Failure, FailureKind, SolveStatus
from mpca.sim_client.aero import TruthAero
from mpca.sim_client.loop import UNSTABLE_RATE_RAD_S, compute_metrics, run
from mpca.sim_client.scenarios import LOCK_IN_PLACE, Scenario, get_scenario, scenario_vehicle

N = 10


class PerfectAllocator:
    """Exact inverse of the identified affine model, no limits: δ = δ_k + lstsq(G_eff, y_des − G δ_k).

    The minimum-change least-squares solution of G_eff δ = y_des (G_eff: failed surfaces' columns removed, since
    they cannot be moved); stepping from the measured δ_k keeps the truth's nonlinearity second order.
    """

    def __init__(self, m=6, gain=1.0):
        self.fixed = np.zeros(m, dtype=bool)
        self.failures = []
        self.gain = gain
        self.demands = 0

    def set_failure(self, failure):
        self.failures.append((self.demands, failure))
        self.fixed[failure.surface] = failure.kind in (FailureKind.LOCKED, FailureKind.FLOATING)

    def step(self, demand):
        m = len(self.fixed)
        g, delta = demand.effectiveness, demand.actuator_state[:m]
        g_eff = np.where(self.fixed, 0.0, g)
        cmd = delta + self.gain * np.linalg.lstsq(g_eff, demand.y_des - g @ delta, rcond=None)[0]
        self.demands += 1
        return AllocationResult(command_rad=cmd, unallocated=np.zeros(3), saturation=(), status=SolveStatus.SOLVED,
                                iterations=0, method="perfect", compute_time_s=1e-4)


class HoldAllocator(PerfectAllocator):
    def step(self, demand):
        self.demands += 1
        return AllocationResult(command_rad=demand.actuator_state[:len(self.fixed)].copy(), unallocated=np.zeros(3),
                                saturation=(), status=SolveStatus.SOLVED, iterations=0, method="hold")


@pytest.fixture(scope="module")
def ideal_runs():
    sc = get_scenario("T1-1")
    return {flag: run(sc, PerfectAllocator(), ideal_actuators=True, predict_flow_angles=flag) for flag in (False, True)}


def test_perfect_allocator_and_ideal_actuators_follow_the_reference_model(ideal_runs):
    r = ideal_runs[False]
    assert r.metrics.steps == 2500 and not r.metrics.unstable
    assert np.max(np.abs(r.omega_m[:, 1])) > math.radians(4.5)  # the manoeuvre really happened
    assert np.ptp(r.alpha) > math.radians(5.0) and np.max(np.abs(r.y_des)) > 0.3
    assert r.metrics.pitch_max_error < 1e-3 and r.metrics.roll_max_error < 1e-3 and r.metrics.yaw_max_error < 1e-3
    assert r.metrics.pitch_mse < 1e-7
    # the reference model is the Euler-discretised prefilter ω_m(k+1) = ω_m(k) + T_s K_m (ω_cmd(k) − ω_m(k))
    np.testing.assert_allclose(r.omega_m[1:], r.omega_m[:-1] + 0.02 * 5.0 * (r.omega_cmd - r.omega_m)[:-1], atol=1e-15)
    assert np.abs(r.omega_m[r.t.searchsorted(7.99), 1] - math.radians(5.0)) < 1e-4  # settled on the 5 deg/s hold
    # the surfaces deliver what was asked: g_true(δ(k+1)) = y_des(k) + ε(k) (ideal actuators, exact inverse)
    np.testing.assert_allclose(r.control_accel[1:], (r.y_des + r.intercept)[:-1], atol=2e-3)


def preview_errors(r):
    n = len(r.t)
    return np.array([r.preview[k] - r.y_des[k + 1:k + N + 1] for k in range(n - N)])  # (n − N, N, 3)


def test_preview_with_flow_angles_predicted_equals_the_future_demand(ideal_runs):
    r = ideal_runs[True]
    assert r.preview.shape == (2500, N, 3)
    err = np.abs(preview_errors(r))
    assert err.max() < 3e-3  # against |y_des| up to ~0.5 rad/s²
    assert err[:, 0].max() < 3e-4  # one step ahead


def test_preview_with_theta_held_misses_exactly_the_flow_angle_drift(ideal_runs):
    """Paper reading (θ_k held): the only mismatch left is ∂f/∂α·Δα + ∂f/∂β·Δβ over the horizon."""
    r = ideal_runs[False]
    aero = TruthAero(scenario_vehicle(r.scenario))
    n = len(r.t)
    drift = np.array([aero.f(np.zeros((N, 3)), r.alpha[k + 1:k + N + 1], r.beta[k + 1:k + N + 1])
                      - aero.f(np.zeros(3), r.alpha[k], r.beta[k]) for k in range(n - N)])
    err = preview_errors(r)
    assert np.abs(err).max() > 0.02  # θ held is a visible approximation on this vehicle ...
    assert np.abs(err - drift).max() < 3e-3  # ... and it is the only one (y_des carries −f)


def test_truth_actuator_lag_matters():
    sc = get_scenario("T1-6")
    lagged = run(sc, PerfectAllocator(), duration_s=20.0)
    ideal = run(sc, PerfectAllocator(), duration_s=20.0, ideal_actuators=True)
    assert lagged.metrics.pitch_max_error > 5 * ideal.metrics.pitch_max_error
    assert not lagged.metrics.unstable
    assert np.any(lagged.deflection != lagged.command)


def test_table_failure_reported_at_once_and_run_starts_trimmed():
    alloc = PerfectAllocator()
    r = run(get_scenario("T2-5"), alloc, ideal_actuators=True, duration_s=10.0)
    ((when, f),) = alloc.failures
    assert when == 0 and f.surface == 2 and f.kind == FailureKind.LOCKED
    assert f.position_rad == pytest.approx(math.radians(-1.5))
    assert r.failures == ((0.0, f),)
    assert np.all(r.deflection[:, 2] == f.position_rad)
    assert r.metrics.pitch_max_error < 1e-3 and r.metrics.roll_max_error < 1e-3
    # trimmed start: with surfaces held and a zero command (first 3 s) nothing moves
    held = run(get_scenario("T2-5"), HoldAllocator(), duration_s=2.0)
    assert np.max(np.abs(held.omega)) < 1e-9
    untrimmed = run(get_scenario("T2-5"), HoldAllocator(), duration_s=2.0, trim_initial=False)
    assert np.max(np.abs(untrimmed.omega[:, 0])) > 1e-2  # the locked tail's roll moment, uncompensated


def test_mid_flight_lock_in_place_with_truth_actuators():
    sc = Scenario(id="mid", zeta=0.7, omega_n_wing=20.0, omega_n_tail=12.0, omega_n_body=10.0,
                  failures=((4.0, Failure(surface=2, kind=FailureKind.LOCKED, position_rad=LOCK_IN_PLACE)),))
    alloc = PerfectAllocator()
    r = run(sc, alloc, duration_s=8.0)
    ((when, f),) = alloc.failures
    assert when == 200 and r.failures[0][0] == pytest.approx(4.0)
    assert f.position_rad == r.deflection[200, 2]  # reported where it actually stopped
    assert np.all(r.deflection[200:, 2] == f.position_rad) and np.all(r.rate[200:, 2] == 0.0)
    assert np.ptp(r.deflection[:200, 2]) > 1e-3  # it had been moving
    assert np.ptp(r.command[200:, 2]) == 0.0  # the allocator stopped commanding it (G_eff column removed)
    assert not r.metrics.unstable


def test_unstable_run_stops_and_is_marked():
    r = run(get_scenario("T1-1"), PerfectAllocator(gain=-1.0), duration_s=50.0)
    m = r.metrics
    assert m.unstable and m.steps < 2500 and m.unstable_time_s == pytest.approx(m.steps * 0.02)
    assert len(r.t) == m.steps and len(r.method) == m.steps
    assert m.to_dict()["unstable"] is True
    stable = run(get_scenario("T1-1"), PerfectAllocator(), duration_s=1.0, ideal_actuators=True)
    assert np.max(np.abs(stable.omega)) < UNSTABLE_RATE_RAD_S and not stable.metrics.unstable


def test_bad_command_is_refused():
    class Bad(PerfectAllocator):
        def step(self, demand):
            res = super().step(demand)
            return AllocationResult(res.command_rad[:5], res.unallocated, (), res.status, 0, "bad")

    with pytest.raises(ValueError, match="step 0"):
        run(get_scenario("T1-1"), Bad(), duration_s=1.0)


def test_deterministic_records_and_progress():
    calls = []
    a = run(get_scenario("T1-5"), PerfectAllocator(), duration_s=6.0, progress=lambda t, d: calls.append((t, d)))
    b = run(get_scenario("T1-5"), PerfectAllocator(), duration_s=6.0)
    for key in ("omega", "omega_m", "y_des", "command", "deflection", "rate", "preview", "intercept"):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
    assert calls[-1] == pytest.approx((6.0, 6.0)) and len(calls) >= 6
    assert a.method == ("perfect",) * 300 and a.metrics.compute_p50_ms == pytest.approx(0.1)
    assert a.sim_time_s <= a.wall_time_s and a.metrics.call_p50_ms > 0.0
    d = a.metrics.to_dict()
    assert set(d) >= {"pitch_mse", "pitch_max_error", "roll_max_error", "yaw_max_error", "unstable",
                      "compute_p50_ms", "compute_p99_ms", "steps"}


def test_compute_metrics_definitions():
    t = np.arange(4) * 0.02
    wm = np.zeros((4, 3))
    w = np.array([[0.1, 0.0, 0.0], [0.0, 0.2, 0.0], [0.0, -0.4, 0.3], [0.0, 0.0, 0.0]])
    m = compute_metrics(t, wm, w, np.array([1e-3, 2e-3, 3e-3, 4e-3]))
    assert m.pitch_mse == pytest.approx((0.04 + 0.16) / 4) and m.pitch_max_error == pytest.approx(0.4)
    assert m.roll_max_error == pytest.approx(0.1) and m.yaw_max_error == pytest.approx(0.3)
    assert m.compute_p50_ms == pytest.approx(2.5) and m.steps == 4 and not m.unstable
    m2 = compute_metrics(t, wm, w, np.zeros(4), call_time_s=np.array([1e-3, 1e-3, 1e-3, 5e-3]))
    assert m2.compute_p50_ms == 0.0 and m2.call_p50_ms == pytest.approx(1.0) and m2.call_p99_ms > 4.0
