"""The static peers of MOIC (service/allocation/pinv.py, wls.py): weighted pseudo-inverse with clipping and
redistribution, and weighted least squares by the active-set method.

- pinv equals the unconstrained weighted least-norm solution when nothing saturates (numpy's lstsq, written
  here), clips otherwise, and with redistribution meets a demand that the unsaturated surfaces can still meet;
- WLS equals cvxpy's solution of the documented problem on random instances (and satisfies its KKT conditions
  exactly), the same from a warm working set as from a cold one but in fewer iterations, and reports its cap;
- both keep MOIC's interface: the rate-limited box, failures, reset, the Allocator's method names and settings.
"""
import math

import cvxpy as cp
import numpy as np
import pytest

from mpca.service.allocation.effectiveness import LOCK_HALF_BAND_RAD
from mpca.service.allocation.moic import rate_limited_box
from mpca.service.allocation.pinv import PseudoInverse, redistributed_pinv, weighted_pinv
from mpca.service.allocation.settings import PinvSettings, WLSSettings
from mpca.schemas.contract import Demand, Failure, FailureKind, Saturation, SolveStatus
from mpca.service.allocation.wls import WLS, wls_active_set
from mpca.service.allocator import Allocator
from mpca.schemas.vehicle import load_vehicle

VEHICLE = load_vehicle()
G = VEHICLE.effectiveness()
M = VEHICLE.m
LO, HI, RATE = VEHICLE.lower_rad, VEHICLE.upper_rad, VEHICLE.rate_max_rad_s
PREFERRED = VEHICLE.preferred_rad
STEP = RATE * 0.02                      # the rate-limited box's half-width, rad

WLS_REFERENCE_ATOL = 1e-6   # rad; vs cvxpy + Clarabel at 1e-12, measured 1.0e-7. At 1e-10 Clarabel is off by 1e-5 here
                            # (its KKT residual then is large; WLS's own is ~1e-15 on the same instances)


def random_g(rng):
    return G * (1.0 + 0.1 * rng.standard_normal(G.shape)) * rng.uniform(0.7, 1.3)


def demand(y, g=G, state=None):
    return Demand(y_des=np.asarray(y, dtype=float), effectiveness=g, actuator_state=state)


# --- pseudo-inverse -----------------------------------------------------------------------------------------

@pytest.mark.parametrize("weighted", [False, True], ids=["W=I", "weighted"])
def test_pinv_is_the_least_norm_solution_when_nothing_saturates(weighted):
    """δ* = δ_p + argmin{‖W_u d‖ : G d = y − Gδ_p}, by numpy's minimum-norm lstsq on G W_u⁻¹ (not the module's
    formula); the previous command within one rate step of δ*, so the box does not bind."""
    rng = np.random.default_rng(1)
    for _ in range(40):
        g = random_g(rng)
        w_u = rng.uniform(0.5, 3.0, M) if weighted else np.ones(M)
        settings = PinvSettings(input_weights=tuple(w_u), output_weights=tuple(rng.uniform(0.5, 2, 3)))
        allocator = PseudoInverse(VEHICLE, settings)
        y = g @ (PREFERRED + np.radians(rng.uniform(-4, 4, M)))
        d = np.linalg.lstsq(g / w_u, y - g @ PREFERRED, rcond=None)[0] / w_u
        expected = PREFERRED + d
        allocator.reset(expected + rng.uniform(-0.5, 0.5, M) * STEP)
        result = allocator.step(demand(y, g))
        np.testing.assert_allclose(result.command_rad, expected, atol=1e-12)
        np.testing.assert_allclose(g @ result.command_rad, y, atol=1e-9)      # full row rank: exact
        assert not np.any(result.saturation) and result.status == SolveStatus.SOLVED and result.iterations == 1


def test_plain_pinv_clips_and_redistribution_meets_what_the_rest_can():
    """A pitch demand the pseudo-inverse would give the body flap beyond its limit (lowered here to +2 deg):
    plain pinv clips it and misses the demand; redistribution fixes it at the limit, re-solves with the other
    five surfaces and meets the demand exactly."""
    rng = np.random.default_rng(2)
    lower, upper = LO.copy(), HI.copy()
    upper[4] = math.radians(2.0)
    w = np.ones(3), np.ones(M)
    misses = 0
    for _ in range(20):
        y = G @ (PREFERRED + np.radians(rng.uniform(-3, 3, M))) + G[:, 4] * math.radians(8.0)
        raw = weighted_pinv(G, y, PREFERRED, *w)
        assert raw[4] > upper[4]
        plain, solves = redistributed_pinv(G, y, PREFERRED, lower, upper, *w, passes=0)
        np.testing.assert_allclose(plain, np.clip(raw, lower, upper), atol=1e-14)
        assert solves == 1
        redistributed, solves = redistributed_pinv(G, y, PREFERRED, lower, upper, *w, passes=5)
        assert redistributed[4] == upper[4] and solves >= 2
        assert np.all(redistributed >= lower) and np.all(redistributed <= upper)
        np.testing.assert_allclose(G @ redistributed, y, atol=1e-9)
        misses += np.linalg.norm(G @ plain - y) > 1e-3
    assert misses == 20


def test_pinv_redistribution_reconfigures_around_a_locked_tail():
    """The right tail locked at −1.5 deg (the paper's case) and small demands near δ_p, held for 20 steps so the
    rate limits stop binding: with redistribution the five healthy surfaces meet every demand; plain clipping
    leaves the locked surface's share of it unmet."""
    rng = np.random.default_rng(3)
    for redistribute in (False, True):
        allocator = PseudoInverse(VEHICLE, PinvSettings(redistribute=redistribute))
        allocator.set_failure(Failure(2, FailureKind.LOCKED, position_rad=math.radians(-1.5)))
        misses = []
        for _ in range(10):
            y = G @ (PREFERRED + np.radians(rng.uniform(-2, 2, M)))
            for _ in range(20):
                result = allocator.step(demand(y))
            assert abs(result.command_rad[2] - math.radians(-1.5)) <= LOCK_HALF_BAND_RAD + 1e-12
            misses.append(np.linalg.norm(result.unallocated))
        if redistribute:
            assert max(misses) < 1e-9            # five healthy surfaces still span the three axes
        else:
            assert min(misses) > 1e-3            # plain clipping leaves the locked surface's share unmet


# --- weighted least squares ---------------------------------------------------------------------------------

def wls_by_cvxpy(g, y, preferred, lower, upper, settings):
    """The documented problem written with cvxpy: min ‖W_v(Gδ − y)‖² + γ‖W_u(δ − δ_p)‖² over the box."""
    w_v = np.asarray(settings.output_weights)
    w_u = np.ones(M) if not settings.input_weights else np.asarray(settings.input_weights)
    d = cp.Variable(M)
    cost = cp.sum_squares(cp.multiply(w_v, g @ d - y)) + settings.gamma * cp.sum_squares(cp.multiply(w_u, d - preferred))
    cp.Problem(cp.Minimize(cost), [d >= lower, d <= upper]).solve(
        solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12, max_iter=500)
    return d.value


def projected_gradient(A, b, lower, upper, d):
    """The KKT residual of min ‖Ad − b‖² over the box: the gradient, zeroed where a bound holds it back."""
    grad = A.T @ (A @ d - b)
    at_lower, at_upper = d <= lower, d >= upper
    return np.abs(np.where(at_lower, np.minimum(grad, 0), np.where(at_upper, np.maximum(grad, 0), grad))).max()


def test_wls_matches_cvxpy_on_random_instances():
    rng = np.random.default_rng(4)
    worst, kkt, iterations = 0.0, 0.0, []
    for k in range(80):
        g = random_g(rng)
        settings = WLSSettings(output_weights=tuple(rng.uniform(0.5, 2, 3)),
                               input_weights=tuple(rng.uniform(0.5, 2, M)) if k % 2 else (),
                               gamma=float(10 ** rng.uniform(-4, -2)))
        allocator = WLS(VEHICLE, settings)
        previous = np.clip(PREFERRED + np.radians(rng.uniform(-20, 20, M)), LO, HI)
        allocator.reset(previous)
        reachable = k % 3 != 0
        y = g @ (previous + rng.uniform(-1, 1, M) * STEP * (0.5 if reachable else 4.0)) \
            + (0 if reachable else g @ np.radians(rng.uniform(-30, 30, M)))
        result = allocator.step(demand(y, g))
        assert result.status == SolveStatus.SOLVED
        lower, upper = rate_limited_box(previous, LO, HI, RATE, 0.02)
        preferred = np.clip(PREFERRED, LO, HI)
        reference = wls_by_cvxpy(g, y, preferred, lower, upper, settings)
        worst = max(worst, np.abs(result.command_rad - reference).max())
        w_v, w_u = np.asarray(settings.output_weights), allocator.w_u
        A = np.vstack([w_v[:, None] * g, math.sqrt(settings.gamma) * np.diag(w_u)])
        b = np.concatenate([w_v * y, math.sqrt(settings.gamma) * w_u * preferred])
        kkt = max(kkt, projected_gradient(A, b, lower, upper, result.command_rad) / max(1.0, np.abs(A.T @ b).max()))
        cost = np.sum((A @ result.command_rad - b) ** 2)
        assert cost <= np.sum((A @ np.clip(reference, lower, upper) - b) ** 2) + 1e-12 * max(1.0, cost)
        iterations.append(result.iterations)
    assert worst <= WLS_REFERENCE_ATOL
    assert kkt <= 1e-12
    assert max(iterations) < WLSSettings().max_iterations


def test_wls_warm_start_gives_the_same_answer_in_fewer_iterations():
    """A slow sweep of an unreachable demand that keeps several surfaces on their position limits: warm, the
    working set carries over and one iteration usually confirms it; cold, each step rebuilds it."""
    pitch_authority = np.abs(G[1]) @ np.radians(np.full(M, 30.0))     # rad/s², more than the surfaces give
    commands, counts, active = {}, {}, []
    for warm in (True, False):
        allocator = WLS(VEHICLE, WLSSettings(warm_start=warm))
        out, its = [], []
        for k in range(150):
            y = np.array([0.0, 1.5 * pitch_authority * math.sin(0.01 * k), 0.0])
            result = allocator.step(demand(y))
            assert result.status == SolveStatus.SOLVED
            out.append(result.command_rad)
            its.append(result.iterations)
            active.append(np.count_nonzero(allocator.working))
        commands[warm], counts[warm] = np.array(out), np.array(its)
    np.testing.assert_allclose(commands[True], commands[False], atol=1e-10)
    assert np.mean(np.array(active) >= 2) > 0.5        # the instance is what it claims: limits active
    assert counts[True].sum() < 0.7 * counts[False].sum()
    assert np.median(counts[True]) <= 2


def test_wls_iteration_cap_reports_max_iter_with_a_feasible_command():
    allocator = WLS(VEHICLE, WLSSettings(max_iterations=1, warm_start=False))
    previous = PREFERRED.copy()
    allocator.reset(previous)
    result = allocator.step(demand(G @ np.radians([25, -25, 25, -25, 20, 60])))   # far beyond one rate step
    assert result.status == SolveStatus.MAX_ITER and result.iterations == 1
    lower, upper = rate_limited_box(previous, LO, HI, RATE, 0.02)
    assert np.all(result.command_rad >= lower) and np.all(result.command_rad <= upper)


def test_wls_active_set_from_any_working_set():
    """The solver alone, from random (even nonsensical) starting working sets: the same optimum."""
    rng = np.random.default_rng(6)
    for _ in range(50):
        g = random_g(rng)
        A = np.vstack([g, 1e-2 * np.eye(M)])
        lower = LO + rng.uniform(0, 0.3, M)
        upper = np.maximum(lower + 0.01, HI - rng.uniform(0, 0.3, M))
        b = np.concatenate([g @ rng.uniform(-1, 1, M) * rng.uniform(0.2, 3), 1e-2 * np.clip(PREFERRED, lower, upper)])
        cold = wls_active_set(A, b, lower, upper, np.clip(PREFERRED, lower, upper), np.zeros(M, int), 100)
        warm = wls_active_set(A, b, lower, upper, rng.uniform(-1, 1, M), rng.integers(-1, 2, M), 100)
        assert cold[3] and warm[3]
        np.testing.assert_allclose(warm[0], cold[0], atol=1e-10)


# --- the interface both share with MOIC ---------------------------------------------------------------------

@pytest.mark.parametrize("method", ["pinv", "wls"])
def test_static_peers_keep_the_rate_limited_box_and_flag_saturation(method):
    allocator = Allocator(VEHICLE, method)
    big = G @ np.radians([25, -25, 25, -25, 20, 60])
    previous = PREFERRED.copy()
    for _ in range(5):
        result = allocator.step(demand(big))
        assert np.all(np.abs(result.command_rad - previous) <= STEP + 1e-12)
        assert np.any(result.saturation & (Saturation.RATE_UPPER | Saturation.RATE_LOWER))
        np.testing.assert_allclose(result.unallocated, big - G @ result.command_rad, atol=1e-12)
        assert result.method == method
        previous = result.command_rad
    start = np.radians([10, -10, 5, -5, 10, 40])
    allocator.core.reset(start)                   # the rate box now starts there
    result = allocator.step(demand(big))
    assert np.all(np.abs(result.command_rad - start) <= STEP + 1e-12)


@pytest.mark.parametrize("method", ["pinv", "wls"])
def test_static_peers_apply_failures_and_their_end(method):
    allocator = Allocator(VEHICLE, method)
    allocator.set_failure(Failure(0, FailureKind.LOCKED, position_rad=math.radians(3.0)))
    y = G @ (PREFERRED + np.radians([-3, 3, 1, -1, 0, 0]))
    for _ in range(10):
        result = allocator.step(demand(y))
    assert abs(result.command_rad[0] - math.radians(3.0)) <= LOCK_HALF_BAND_RAD + 1e-12
    allocator.set_failure(Failure(0, FailureKind.NONE))
    for _ in range(10):
        result = allocator.step(demand(y))
    assert abs(result.command_rad[0] - math.radians(3.0)) > 0.01
    with pytest.raises(ValueError):
        allocator.set_failure(Failure(M, FailureKind.LOCKED))


def test_settings_by_name_and_refused_values():
    assert isinstance(Allocator(VEHICLE, "pinv", {"redistribute": False}).core, PseudoInverse)
    assert Allocator(VEHICLE, "wls", {"gamma": 1e-3, "max_iterations": 20}).core.settings.gamma == 1e-3
    with pytest.raises(ValueError, match="unknown WLSSettings"):
        Allocator(VEHICLE, "wls", {"lambda": 1.0})
    with pytest.raises(ValueError, match="input_weights"):
        Allocator(VEHICLE, "pinv", {"input_weights": [1.0, 2.0]})
    with pytest.raises(ValueError, match="gamma"):
        Allocator(VEHICLE, "wls", {"gamma": 0.0})
