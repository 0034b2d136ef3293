"""The tracking QP as an LCP, solved by Lemke's method (service/allocation/lcp.py, paper §III.E, eq. 21-22).

1. the formulation: M and q of a small QP written out by hand, and the reading of the paper's signs;
2. Lemke's method alone: random PSD LCPs and heavily degenerate ones (duplicated rows, constraints through the
   optimum) against cvxpy; a ray on an infeasible LCP; the pivot cap;
3. the tracking QP: on ≥ 500 random and recorded instances the command (ū_0) of Lemke's solution equals tight
   OSQP's within 1e-6 rad (and cvxpy/Clarabel's on a subset), with the pivot count reported; the multipliers it
   returns satisfy the QP's own KKT conditions; the warm start's effect on pivots;
4. MPCA with ``tracking_solver = "lcp"``: the same commands as MPCA on OSQP, settings by name, the monitor's calls.
"""
import copy
import math
import sys
from dataclasses import replace
from pathlib import Path

import cvxpy as cp
import numpy as np
import pytest
from scipy import sparse

from mpca.service.allocation.lcp import LcpSolver, Termination, lemke
from mpca.service.allocation.mpca import MPCA
from mpca.service.allocation.qp import INFINITY, OsqpSettings, OsqpSolver, QuadraticProgram
from mpca.service.allocation.reference import ReferenceSolver
from mpca.service.allocation.settings import (LcpSettings, LcpWarmStart, MPCASettings, TrackingSolver,
                                         settings_from_mapping)
from mpca.schemas.contract import Demand, Failure, FailureKind, SolveStatus
from mpca.service.allocator import Allocator
from mpca.schemas.vehicle import load_vehicle

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tools"))
from step_sequences import generate_steps, replay  # noqa: E402
from tests.conftest import clarabel_direct

VEHICLE = load_vehicle()
G_NOMINAL = VEHICLE.effectiveness()
M_SURF, N = VEHICLE.m, 10
LO, HI, RATE = VEHICLE.lower_rad, VEHICLE.upper_rad, VEHICLE.rate_max_rad_s
TIGHT = OsqpSettings(eps_abs=1e-10, eps_rel=0.0, max_iter=200000, polishing=True)
LCP = MPCASettings(tracking_solver="lcp")

COMMAND_ATOL_RAD = 1e-6    # the bound on ū (ū_0 is the command's part), vs tight OSQP and Clarabel at 1e-12
REFERENCE_ATOL_RAD = 1e-5  # vs ReferenceSolver (cvxpy + Clarabel at 1e-10), whose own error in z reaches 2.5e-6
                           # rad on one instance here (there LCP = tight OSQP to 8e-16, = Clarabel at 1e-12 to 5e-8,
                           # and its objective is below the reference's): the bound is the reference's accuracy
KKT_ATOL = 1e-8           # the QP's stationarity ‖Pz + q + Aᵀy‖∞ from the returned (z, y); measured 4e-14


def tracking_eliminated(mpca):
    return np.arange(mpca.tracking.x0, mpca.tracking.ep0)


def random_instance(rng, reachable):
    """(G, actuator state x_k, demand y_des, preview (N, 3)): slow reachable paths, or jumps up to 3× the limits."""
    g = G_NOMINAL * (1.0 + 0.1 * rng.standard_normal(G_NOMINAL.shape)) * rng.uniform(0.7, 1.3)
    centre, half = 0.5 * (HI + LO), 0.5 * (HI - LO)
    if reachable:
        start = centre + half * rng.uniform(-0.5, 0.5, M_SURF)
        x = np.concatenate([start, np.zeros(M_SURF)])
        path = start + RATE * rng.uniform(-0.2, 0.2, M_SURF) * 0.02 * np.arange(N + 1)[:, None]
    else:
        x = np.concatenate([centre + half * rng.uniform(-0.9, 0.9, M_SURF), RATE * rng.uniform(-0.9, 0.9, M_SURF)])
        path = centre + half * rng.uniform(-3.0, 3.0, (N + 1, M_SURF))
    y = path @ g.T
    return g, x, y[0], y[1:]


def random_failure(rng):
    kind = rng.choice([FailureKind.NONE, FailureKind.LOCKED, FailureKind.LOSS])
    return Failure(int(rng.integers(M_SURF)), FailureKind(kind), position_rad=math.radians(rng.uniform(-5, 5)),
                   loss_fraction=float(rng.uniform(0, 0.8)))


def random_tracking_steps(count, seed):
    """MPCA on LCP stepped twice on random instances (the second step has x̄_0 ≠ 0: the surfaces missed the
    model), some with a failure; yields the MPCA after each step."""
    rng = np.random.default_rng(seed)
    for k in range(count):
        g, x, y, preview = random_instance(rng, reachable=k % 2 == 0)
        mpca = MPCA(VEHICLE, LCP)
        if k % 3 == 0:
            mpca.set_failure(random_failure(rng))
        mpca.reset(x)
        first = mpca.step(Demand(y_des=y, effectiveness=g, preview=preview, actuator_state=x))
        yield mpca
        x2 = mpca.model.predict(x, first.command_rad) + np.concatenate(
            [np.radians(rng.uniform(-1, 1, M_SURF)), np.radians(rng.uniform(-10, 10, M_SURF))])
        x2[:M_SURF] = np.clip(x2[:M_SURF], LO, HI)
        mpca.step(Demand(y_des=preview[0], effectiveness=g, preview=preview[1:], actuator_state=x2))
        yield mpca


def recorded_tracking_steps(steps_per_segment, seed):
    """MPCA on LCP along the generated verification sequence (nominal, saturated, infeasible target, locked,
    loss, floating): one persistent solver per segment, as on the step path. Yields the MPCA after each step."""
    out = []
    holder = {}

    def allocate(step, demand):
        if step.index == 0:
            holder["m"] = MPCA(VEHICLE, LCP)
        if step.failure is not None:
            holder["m"].set_failure(step.failure)
        result = holder["m"].step(demand)
        out.append(copy.deepcopy(holder["m"].tracking.qp))
        out.append(holder["m"].last_tracking)
        return result.command_rad

    replay(VEHICLE, generate_steps(VEHICLE, steps_per_segment, seed), allocate)
    return [(out[i], out[i + 1]) for i in range(0, len(out), 2)]


def kkt_residual(qp, z, y):
    """Stationarity ‖Pz + q + Aᵀy‖∞, primal feasibility and the sign/complementarity of y (OSQP's convention)."""
    p_full = qp.P + sparse.triu(qp.P, k=1).T
    stationarity = np.abs(p_full @ z + qp.q + qp.A.T @ y).max()
    az = qp.A @ z
    finite_lb, finite_ub = qp.lb > -INFINITY / 10, qp.ub < INFINITY / 10
    primal = max(np.max(np.where(finite_lb, qp.lb - az, 0.0)), np.max(np.where(finite_ub, az - qp.ub, 0.0)))
    upper, lower = y > 0, y < 0       # a multiplier on a side with no bound is an error in itself: inf
    complementarity = max(np.max(np.where(finite_ub[upper], y[upper] * (qp.ub[upper] - az[upper]), np.inf),
                                 initial=0.0),
                          np.max(np.where(finite_lb[lower], -y[lower] * (az[lower] - qp.lb[lower]), np.inf),
                                 initial=0.0))
    return stationarity, primal, complementarity


# --- 1. the formulation -------------------------------------------------------------------------------------

def test_a_small_qp_becomes_the_papers_lcp():
    """min ½‖y − t‖²_diag(2,1) + … with one model row: x = y_0 + y_1 + e (eliminated), bounds 0 ≤ y_0 ≤ 1,
    −1 ≤ y_1, and the general row x ≤ 2. Condensed: L = diag(2, 1) + 1·11ᵀ (x's weight 1), the shift lo = (0, −1),
    R = [e_0; (1, 1)], c = [1 − 0; 2 − e − (0 − 1)], b = q_K + (x's weight)(e)·1 + q_x·1 + L lo — written here
    from eq. 21-22 and the module docstring's reading, not from the code."""
    e, t = 0.5, np.array([3.0, -4.0])
    # z = [y0, y1, x]; P = diag(2, 1, 1); q = [−2 t0, −t1, 0.3]
    P = sparse.csc_matrix(np.diag([2.0, 1.0, 1.0]))
    q = np.array([-2 * t[0], -t[1], 0.3])
    A = sparse.csc_matrix(np.array([[-1.0, -1.0, 1.0],     # x − y0 − y1 = e (model row)
                                    [1.0, 0.0, 0.0],       # 0 ≤ y0 ≤ 1
                                    [0.0, 1.0, 0.0],       # −1 ≤ y1
                                    [0.0, 0.0, 1.0]]))     # x ≤ 2
    qp = QuadraticProgram(P=P, q=q, A=A, lb=np.array([e, 0.0, -1.0, -INFINITY]),
                          ub=np.array([e, 1.0, INFINITY, 2.0]))
    solver = LcpSolver(eliminated=[2])
    solution = solver.solve(qp)
    lcp = solver.lcp
    L = np.diag([2.0, 1.0]) + np.ones((2, 2))
    lo = np.array([0.0, -1.0])
    R = np.array([[1.0, 0.0], [1.0, 1.0]])
    c = np.array([1.0 - 0.0, 2.0 - e - (lo.sum())])
    b = q[:2] + (1.0 * e + q[2]) * np.ones(2)
    np.testing.assert_allclose(lcp.L, L, atol=1e-14)
    np.testing.assert_allclose(lcp.R, R, atol=1e-14)
    np.testing.assert_allclose(lcp.M, np.block([[np.zeros((2, 2)), -R], [R.T, L]]), atol=1e-14)
    lcp_q, _, _ = lcp.vectors(qp, lcp.bounds(qp))
    np.testing.assert_allclose(lcp_q, np.concatenate([c, b + L @ lo]), atol=1e-14)
    # the solution by cvxpy on the original (uncondensed) problem
    z = cp.Variable(3)
    cp.Problem(cp.Minimize(0.5 * cp.quad_form(z, P.toarray()) + q @ z),
               [z[2] - z[0] - z[1] == e, z[0] >= 0, z[0] <= 1, z[1] >= -1, z[2] <= 2]).solve(
        solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
    assert solution.status == SolveStatus.SOLVED
    np.testing.assert_allclose(solution.z, z.value, atol=1e-8)
    stationarity, primal, complementarity = kkt_residual(qp, solution.z, solution.y)
    assert stationarity < 1e-12 and primal < 1e-12 and complementarity < 1e-12


def test_the_lcp_solution_is_the_qps_kkt_point():
    """z from the LCP and the paper's multipliers: w = Lu + b + Rᵀv ≥ 0, ε_k = c − Ru ≥ 0, uᵀw = vᵀε_k = 0."""
    g, x, y, preview = random_instance(np.random.default_rng(5), reachable=False)
    mpca = MPCA(VEHICLE, LCP)
    mpca.reset(x)
    mpca.step(Demand(y_des=y, effectiveness=g, preview=preview, actuator_state=x))
    lcp, result = mpca.tracking_solver.lcp, mpca.tracking_solver.last
    assert result.termination == Termination.SOLUTION and result.pivots > 0
    lcp_q, _, _ = lcp.vectors(mpca.tracking.qp, lcp.bounds(mpca.tracking.qp))
    rows = lcp.n_rows
    v, u = result.z[:rows], result.z[rows:]
    eps_k = lcp_q[:rows] - lcp.R @ u
    w = lcp.L @ u + lcp_q[rows:] + lcp.R.T @ v
    scale = max(1.0, np.abs(lcp_q).max())
    assert min(u.min(), v.min()) >= 0 and min(eps_k.min(), w.min()) >= -1e-9 * scale
    assert abs(u @ w) + abs(v @ eps_k) <= 1e-9 * scale
    assert (v > 0).sum() > 0   # the instance has active constraints: the test is not about the unconstrained case


# --- 2. Lemke's method --------------------------------------------------------------------------------------

def random_qp_lcp(rng, degenerate):
    """(M, q, L, b, R, c) of min ½uᵀLu + bᵀu s.t. u ≥ 0, Ru ≤ c. Degenerate: rows duplicated and most c_i = 0,
    so that many constraints pass through one vertex."""
    nu, nr = int(rng.integers(3, 9)), int(rng.integers(3, 14))
    R = rng.standard_normal((nr, nu))
    if degenerate:
        R = np.vstack([R, R[rng.integers(0, nr, 3)]])
        c = np.where(rng.random(R.shape[0]) < 0.3, rng.uniform(0, 1), 0.0)
    else:
        c = rng.uniform(0.0, 2.0, nr)                               # u = 0 feasible
    B = rng.standard_normal((nu, nu))
    L = B @ B.T + 0.1 * np.eye(nu)
    b = 3 * rng.standard_normal(nu)
    p = R.shape[0]
    return np.block([[np.zeros((p, p)), -R], [R.T, L]]), np.concatenate([c, b]), L, b, R, c


def qp_by_cvxpy(L, b, R, c):
    u = cp.Variable(L.shape[0])
    cp.Problem(cp.Minimize(0.5 * cp.quad_form(u, L) + b @ u), [u >= 0, R @ u <= c]).solve(
        solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10, max_iter=500)
    return u.value


@pytest.mark.parametrize("degenerate", [False, True], ids=["generic", "degenerate"])
def test_lemke_solves_qp_lcps_and_terminates_on_degenerate_ones(degenerate):
    rng = np.random.default_rng(11 if degenerate else 10)
    ties = 0
    for _ in range(60):
        M, q, L, b, R, c = random_qp_lcp(rng, degenerate)
        result = lemke(M, q)
        assert result.termination == Termination.SOLUTION, result.reason
        w = q + M @ result.z
        assert result.z.min() >= 0 and w.min() >= -1e-9 and abs(result.z @ w) <= 1e-9
        np.testing.assert_allclose(result.w, w, atol=1e-9)
        np.testing.assert_allclose(result.z[R.shape[0]:], qp_by_cvxpy(L, b, R, c), atol=1e-6)
        ties += result.ties
    if degenerate:   # the lexicographic rule really decided pivots (measured: 30 ties over these 60)
        assert ties >= 10


def test_lemke_from_a_warm_basis_reaches_the_same_solution():
    rng = np.random.default_rng(12)
    for _ in range(40):
        M, q, *_ = random_qp_lcp(rng, degenerate=False)
        cold = lemke(M, q)
        guess = cold.basis.copy()
        flip = rng.integers(0, q.size, 2)
        guess[flip] = ~guess[flip]               # a near miss of the optimal basis
        warm = lemke(M, q, warm_basis=guess)
        exact = lemke(M, q, warm_basis=cold.basis)
        assert warm.termination == exact.termination == Termination.SOLUTION
        assert exact.pivots == 0 and exact.start == 0
        np.testing.assert_allclose(warm.z, cold.z, atol=1e-9)


def test_lemke_ends_on_a_ray_when_the_qp_is_infeasible():
    """u ≥ 0 and u ≤ −1: R = [1], c = [−1]; Lemke's method must end on a secondary ray, never 'solve' it."""
    L, b, R, c = np.eye(1), np.zeros(1), np.eye(1), np.array([-1.0])
    M = np.block([[np.zeros((1, 1)), -R], [R.T, L]])
    result = lemke(M, np.concatenate([c, b]))
    assert result.termination == Termination.RAY and "ray" in result.reason
    # through the QP back end: status FAILED, the reason kept
    qp = QuadraticProgram(P=sparse.csc_matrix(np.eye(1)), q=np.zeros(1), A=sparse.csc_matrix(np.array([[1.0], [1.0]])),
                          lb=np.array([0.0, -INFINITY]), ub=np.array([INFINITY, -1.0]))
    solver = LcpSolver()
    solution = solver.solve(qp)
    assert solution.status == SolveStatus.FAILED and solver.last.termination == Termination.RAY
    assert "infeasible" in solver.last.reason


def test_pivot_cap_gives_max_iter():
    g, x, y, preview = random_instance(np.random.default_rng(13), reachable=False)
    settings = MPCASettings(tracking_solver="lcp", lcp=LcpSettings(max_pivots=2))
    mpca = MPCA(VEHICLE, settings)
    mpca.reset(x)
    result = mpca.step(Demand(y_des=y, effectiveness=g, preview=preview, actuator_state=x))
    assert mpca.tracking_solver.last.termination == Termination.MAX_PIVOTS
    assert result.status == SolveStatus.MAX_ITER
    assert np.all(result.command_rad >= LO) and np.all(result.command_rad <= HI)


# --- 3. the tracking QP: LCP = OSQP = cvxpy -----------------------------------------------------------------

def test_lcp_command_equals_osqp_and_cvxpy_on_500_random_and_recorded_tracking_qps(capsys):
    instances = [(copy.deepcopy(m.tracking.qp), m.last_tracking) for m in random_tracking_steps(140, seed=30)]
    instances += recorded_tracking_steps(steps_per_segment=50, seed=31)
    assert len(instances) >= 500
    diffs, clarabel_diffs, ref_diffs, pivots = [], [], [], []
    for k, (qp, solution) in enumerate(instances):
        assert solution.status == SolveStatus.SOLVED
        tight = OsqpSolver(TIGHT).solve(qp)
        assert tight.status == SolveStatus.SOLVED
        diffs.append(np.max(np.abs(solution.z[:M_SURF] - tight.z[:M_SURF])))
        # the whole input sequence ū_0..ū_{N−1} as well
        assert np.max(np.abs(solution.z[:M_SURF * N] - tight.z[:M_SURF * N])) <= COMMAND_ATOL_RAD
        pivots.append(solution.iterations)
        if k % 4 == 0:
            clarabel_diffs.append(np.max(np.abs(solution.z[:M_SURF * N] - clarabel_direct(qp)[:M_SURF * N])))
        if k % 6 == 0:
            reference = ReferenceSolver().solve(qp)
            ref_diffs.append(np.max(np.abs(solution.z[:M_SURF] - reference.z[:M_SURF])))
            assert solution.objective <= reference.objective + 1e-9 * max(1.0, abs(reference.objective))
    pivots = np.array(pivots)
    with capsys.disabled():
        print(f"\nLCP vs tight OSQP over {len(diffs)} tracking QPs: max |Δū_0| {max(diffs):.2e} rad; vs Clarabel "
              f"over {len(clarabel_diffs)}: max |Δū| {max(clarabel_diffs):.2e} rad; vs cvxpy over {len(ref_diffs)}: "
              f"max |Δū_0| {max(ref_diffs):.2e} rad; pivots p50 {np.median(pivots):g}, "
              f"p99 {np.percentile(pivots, 99):g}, max {pivots.max()}, {np.mean(pivots > 0):.0%} with a pivot")
    assert max(diffs) <= COMMAND_ATOL_RAD
    assert max(clarabel_diffs) <= COMMAND_ATOL_RAD
    assert max(ref_diffs) <= REFERENCE_ATOL_RAD
    assert pivots.max() < LcpSettings().max_pivots and pivots.max() > 0


def test_the_returned_multipliers_certify_optimality_of_the_original_qp():
    """(z, y) from LcpSolver satisfy the uncondensed QP's KKT conditions: no reference solver needed."""
    worst = [0.0, 0.0, 0.0]
    for mpca in random_tracking_steps(20, seed=32):
        s = mpca.last_tracking
        residuals = kkt_residual(mpca.tracking.qp, s.z, s.y)
        worst = [max(a, b) for a, b in zip(worst, residuals)]
    assert worst[0] <= KKT_ATOL and worst[1] <= 1e-9 and worst[2] <= 1e-9


def test_degenerate_tracking_qps_terminate():
    """Zero-width input boxes (lb = ub on every ū of one surface, at its optimum), and a second surface's upper
    bound placed exactly on its optimum (active with a zero multiplier): degenerate vertices."""
    rng = np.random.default_rng(33)
    for k in range(8):
        g, x, y, preview = random_instance(rng, reachable=k % 2 == 0)
        mpca = MPCA(VEHICLE, LCP)
        mpca.reset(x)
        mpca.step(Demand(y_des=y, effectiveness=g, preview=preview, actuator_state=x))
        qp = copy.deepcopy(mpca.tracking.qp)
        t = mpca.tracking
        rows = t.r_u + np.arange(N) * M_SURF + k % M_SURF
        optimum = OsqpSolver(TIGHT).solve(qp).z
        qp.lb[rows] = qp.ub[rows] = np.clip(optimum[rows - t.r_u], qp.lb[rows], qp.ub[rows])
        other = t.r_u + np.arange(N) * M_SURF + (k + 1) % M_SURF     # a second surface: box on its optimum
        qp.ub[other] = np.maximum(optimum[other - t.r_u], qp.lb[other])
        solver = LcpSolver(tracking_eliminated(mpca))
        solution = solver.solve(qp)
        assert solution.status == SolveStatus.SOLVED, solver.last.reason
        reference = OsqpSolver(TIGHT).solve(qp)
        np.testing.assert_allclose(solution.z[:M_SURF * N], reference.z[:M_SURF * N], atol=COMMAND_ATOL_RAD)
        for warm in LcpWarmStart:     # every start terminates on the same solution
            other_solver = LcpSolver(tracking_eliminated(mpca), LcpSettings(warm_start=warm))
            again = other_solver.solve(qp)
            assert again.status == SolveStatus.SOLVED
            np.testing.assert_allclose(again.z[:M_SURF * N], solution.z[:M_SURF * N], atol=1e-9)


def test_warm_start_from_the_unconstrained_solution_saves_pivots(capsys):
    """Along the generated sequence's saturated and infeasible-target segments (constraints active): mean pivots
    per step with each start. Measured (30 steps per segment): none 168.4, previous 18.0, unconstrained 10.4,
    best 8.6."""
    mean = {}
    for warm in LcpWarmStart:
        settings = MPCASettings(tracking_solver="lcp", lcp=LcpSettings(warm_start=warm))
        pivots, commands = [], []
        holder = {}

        def allocate(step, demand):
            if step.index == 0:
                holder["m"] = MPCA(VEHICLE, settings)
            if step.failure is not None:
                holder["m"].set_failure(step.failure)
            result = holder["m"].step(demand)
            if step.segment in ("saturated", "infeasible_target"):
                pivots.append(holder["m"].last_tracking.iterations)
            commands.append(result.command_rad)
            return result.command_rad

        steps = [s for s in generate_steps(VEHICLE, 30, seed=34) if s.segment in ("saturated", "infeasible_target")]
        replay(VEHICLE, steps, allocate)
        mean[warm] = np.mean(pivots)
        if warm == LcpWarmStart.NONE:
            cold_commands = np.array(commands)
        else:
            warm_commands = np.array(commands)
    with capsys.disabled():
        print("\nmean Lemke pivots per step, saturated and infeasible-target segments: "
              + ", ".join(f"{w.value} {v:.1f}" for w, v in mean.items()))
    np.testing.assert_allclose(warm_commands, cold_commands, atol=1e-9)   # the start changes pivots, not answers
    assert mean[LcpWarmStart.UNCONSTRAINED] < 0.2 * mean[LcpWarmStart.NONE]
    assert mean[LcpWarmStart.PREVIOUS] < 0.2 * mean[LcpWarmStart.NONE]
    assert mean[LcpWarmStart.BEST] < min(mean[LcpWarmStart.UNCONSTRAINED], mean[LcpWarmStart.PREVIOUS])


# --- 4. MPCA on LCP -----------------------------------------------------------------------------------------

def test_mpca_on_lcp_commands_equal_mpca_on_osqp_along_generated_sequences():
    """Twins stepped through every segment with synchronised state, so that only the tracking back end differs.
    Tight OSQP for both targets and the OSQP twin's tracking: commands within 1e-6 rad; production OSQP: within
    docs/design.md §9's 0.05 deg (measured 0.013 deg, the production tolerance of OSQP)."""
    for settings, bound in ((MPCASettings(osqp=TIGHT), COMMAND_ATOL_RAD), (MPCASettings(), math.radians(0.05))):
        diffs = []
        pair = {}

        def allocate(step, demand):
            if step.index == 0:
                pair["o"], pair["l"] = MPCA(VEHICLE, settings), MPCA(VEHICLE, replace(settings, tracking_solver="lcp"))
            osqp_twin, lcp_twin = pair["o"], pair["l"]
            if step.failure is not None:
                osqp_twin.set_failure(step.failure)
                lcp_twin.set_failure(step.failure)
            lcp_twin.state = copy.deepcopy(osqp_twin.state)
            a, b = osqp_twin.step(demand), lcp_twin.step(demand)
            assert a.status == b.status == SolveStatus.SOLVED
            diffs.append(np.max(np.abs(a.command_rad - b.command_rad)))
            return a.command_rad

        replay(VEHICLE, generate_steps(VEHICLE, 12, seed=35), allocate)
        assert max(diffs) <= bound


def test_tracking_solver_by_name_and_in_the_allocator():
    assert MPCASettings(tracking_solver="lcp").tracking_solver == TrackingSolver.LCP
    with pytest.raises(ValueError):
        MPCASettings(tracking_solver="simplex")
    settings = settings_from_mapping(MPCASettings, {"tracking_solver": "lcp", "lcp": {"max_pivots": 50,
                                                                                     "warm_start": "previous"}})
    assert settings.lcp == LcpSettings(max_pivots=50, warm_start=LcpWarmStart.PREVIOUS)
    with pytest.raises(ValueError, match="unknown LcpSettings"):
        settings_from_mapping(MPCASettings, {"lcp": {"pivots": 5}})
    allocator = Allocator(VEHICLE, "mpca", {"tracking_solver": "lcp"})
    assert isinstance(allocator.core.tracking_solver, LcpSolver)
    assert isinstance(allocator.core.target_solver, OsqpSolver)      # the target QP stays on OSQP
    y = G_NOMINAL @ np.radians([2, -1, 3, 0, 1, 5])
    result = allocator.step(Demand(y_des=y, effectiveness=G_NOMINAL))
    assert result.status == SolveStatus.SOLVED and result.method == "mpca"


def test_the_monitors_calls_reach_the_lcp_back_end():
    mpca = MPCA(VEHICLE, LCP)
    mpca.prepare()                                   # sets both back ends up (the deadline monitor's warm-up)
    assert mpca.tracking_solver.lcp is not None
    mpca.set_time_limit(0.004)                       # accepted; Lemke's method is bounded by its pivot cap
    mpca.tracking_solver.update_settings(max_iter=7)
    assert mpca.tracking_solver.settings.max_pivots == 7
    with pytest.raises(ValueError):
        mpca.tracking_solver.update_settings(eps_abs=1e-3)
