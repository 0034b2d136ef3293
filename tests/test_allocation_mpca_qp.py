"""MPCA's two QPs (target.py eq. 11-13, tracking.py eq. 17-20) against the cvxpy/Clarabel reference.

Three levels:

1. production OSQP (default settings) against the reference on the very QP data of a production step:
   objective gap and first input (the command) — the solver error alone;
2. tight OSQP against the reference: the whole solution vector;
3. an independent cvxpy formulation written here from the modules' documented maths (not from the builders'
   matrices), so that a builder that encodes the wrong problem fails even though OSQP and the reference agree.

Instances are random: G near the vehicle's, random actuator states, reachable demands (a slow deflection path
from rest inside half the limits) and unreachable ones (deflections up to 3× the limits, jumping every step).
"""
import copy
import math
import sys
from pathlib import Path

import cvxpy as cp
import numpy as np
import pytest

from mpca.service.allocation.effectiveness import axis_scale
from mpca.service.allocation.mpca import MPCA
from mpca.service.allocation.qp import OsqpSettings
from mpca.service.allocation.reference import ReferenceSolver
from mpca.service.allocation.settings import MPCASettings, PreferredInput, TargetSettings
from mpca.service.allocation.tracking import terminal_weight
from mpca.schemas.contract import Demand, SolveStatus
from mpca.schemas.vehicle import load_vehicle

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tools"))
from step_sequences import generate_steps, replay  # noqa: E402
from tests.conftest import clarabel_direct

VEHICLE = load_vehicle()
G_NOMINAL = VEHICLE.effectiveness()
M, N = VEHICLE.m, 10
LO, HI, RATE = VEHICLE.lower_rad, VEHICLE.upper_rad, VEHICLE.rate_max_rad_s
TIGHT = OsqpSettings(eps_abs=1e-9, eps_rel=0.0, max_iter=100000, polishing=True)

# measured values are the worst over this file's instances
OBJECTIVE_GAP = 1e-3          # |J_osqp − J_ref| / max(1, |J_ref|); measured 9.5e-8 (random), 1.1e-6 (sequences)
FIRST_COMMAND_DEG = 0.05      # docs/design.md §9; measured 2.1e-4 deg (random), 0.013 deg (floating segment)
WHOLE_VECTOR_ATOL = 5e-5      # tight OSQP vs ReferenceSolver, every entry (rad, rad/s); measured 1.9e-5, and it is
                              # the reference that is off: cvxpy + Clarabel at gap/feasibility 1e-10 is accurate in
                              # z only to ~2e-5 on min-energy targets of unreachable demands (|q| ~ 600), see below
NATIVE_ATOL = 2e-6            # tight OSQP vs Clarabel called directly at 1e-12; measured 5.7e-7 (target), 4e-8
INDEPENDENT_ATOL = 2e-5       # builder vs the formulation written here (cvxpy, Clarabel 1e-11); measured 4.7e-6


def gap(a, b):
    return abs(a - b) / max(1.0, abs(b))


def random_instance(rng, reachable):
    """(G, actuator state x_k, demand y_des, preview (N, 3))."""
    g = G_NOMINAL * (1.0 + 0.1 * rng.standard_normal(G_NOMINAL.shape)) * rng.uniform(0.7, 1.3)
    centre, half = 0.5 * (HI + LO), 0.5 * (HI - LO)
    if reachable:
        start = centre + half * rng.uniform(-0.5, 0.5, M)
        x = np.concatenate([start, np.zeros(M)])
        speed = RATE * rng.uniform(-0.2, 0.2, M)             # rad/s, well inside the rate limit
        path = start + speed * 0.02 * np.arange(N + 1)[:, None]
    else:
        x = np.concatenate([centre + half * rng.uniform(-0.9, 0.9, M), RATE * rng.uniform(-0.9, 0.9, M)])
        path = centre + half * rng.uniform(-3.0, 3.0, (N + 1, M))
    y = path @ g.T
    return g, x, y[0], y[1:]


def solved_pair(g, x, y, preview, settings=MPCASettings()):
    """A production MPCA stepped once on the instance, and the reference solutions of its two QPs' data."""
    mpca = MPCA(VEHICLE, settings)
    mpca.reset(x)
    result = mpca.step(Demand(y_des=y, effectiveness=g, preview=preview, actuator_state=x))
    target_ref = ReferenceSolver().solve(mpca.target.qp)
    tracking_ref = ReferenceSolver().solve(mpca.tracking.qp)
    assert target_ref.status == tracking_ref.status == SolveStatus.SOLVED
    return mpca, result, target_ref, tracking_ref


@pytest.mark.parametrize("reachable", [True, False], ids=["reachable", "unreachable"])
def test_production_osqp_matches_reference_on_the_same_qp_data(reachable):
    rng = np.random.default_rng(20 if reachable else 21)
    for _ in range(12):
        g, x, y, preview = random_instance(rng, reachable)
        mpca, result, target_ref, tracking_ref = solved_pair(g, x, y, preview)
        assert result.status == SolveStatus.SOLVED
        target, tracking = mpca.last_target, mpca.last_tracking
        assert gap(target.objective, target_ref.objective) <= OBJECTIVE_GAP
        assert gap(tracking.objective, tracking_ref.objective) <= OBJECTIVE_GAP
        # u^r_0, and ū_0 of the tracking QP: the two parts of the command
        u_r0, u_r0_ref = mpca.target.unpack(target.z)[0][0], mpca.target.unpack(target_ref.z)[0][0]
        assert math.degrees(np.max(np.abs(u_r0 - u_r0_ref))) <= FIRST_COMMAND_DEG
        first, first_ref = mpca.tracking.first_input(tracking.z), mpca.tracking.first_input(tracking_ref.z)
        assert math.degrees(np.max(np.abs(first - first_ref))) <= FIRST_COMMAND_DEG
        # the instance is what it claims: the reference target meets a reachable preview closely (up to the
        # quadratic relaxation's compromise) and misses an unreachable one by far, in scaled output (rad)
        _, x_r = mpca.target.unpack(target_ref.z)
        miss = np.max(np.abs(axis_scale(g) * (x_r[:, :M] @ g.T - preview)))
        assert (miss < 0.05) if reachable else (miss > 0.2)


@pytest.mark.parametrize("reachable", [True, False], ids=["reachable", "unreachable"])
def test_tight_osqp_matches_reference_in_every_entry(reachable):
    rng = np.random.default_rng(22 if reachable else 23)
    for _ in range(8):
        g, x, y, preview = random_instance(rng, reachable)
        mpca, result, target_ref, tracking_ref = solved_pair(g, x, y, preview, MPCASettings(osqp=TIGHT))
        assert result.status == SolveStatus.SOLVED
        np.testing.assert_allclose(mpca.last_target.z, target_ref.z, rtol=0, atol=WHOLE_VECTOR_ATOL)
        np.testing.assert_allclose(mpca.last_tracking.z, tracking_ref.z, rtol=0, atol=WHOLE_VECTOR_ATOL)
        np.testing.assert_allclose(mpca.last_target.z, clarabel_direct(mpca.target.qp), rtol=0, atol=NATIVE_ATOL)
        np.testing.assert_allclose(mpca.last_tracking.z, clarabel_direct(mpca.tracking.qp), rtol=0,
                                   atol=NATIVE_ATOL)


def test_production_mpca_command_matches_reference_twin_along_generated_sequences():
    """verify_offline's MPCA twin on all six segments (nominal, saturated, infeasible target, locked, loss,
    floating): the reference twin gets the production state before every step, so only the solvers differ."""
    steps = generate_steps(VEHICLE, steps_per_segment=20, seed=7)
    diffs, gaps = [], []
    pair = {}

    def allocate(step, demand):
        if step.index == 0:
            pair["p"], pair["r"] = MPCA(VEHICLE), MPCA(VEHICLE, solver_factory=ReferenceSolver)
        production, reference = pair["p"], pair["r"]
        if step.failure is not None:
            production.set_failure(step.failure)
        reference.state = copy.deepcopy(production.state)
        got, ref = production.step(demand), reference.step(demand)
        assert got.status == ref.status == SolveStatus.SOLVED
        diffs.append(math.degrees(np.max(np.abs(got.command_rad - ref.command_rad))))
        gaps.append(max(gap(production.last_target.objective, reference.last_target.objective),
                        gap(production.last_tracking.objective, reference.last_tracking.objective)))
        return got.command_rad

    replay(VEHICLE, steps, allocate)
    assert len(diffs) == 120
    assert max(diffs) <= FIRST_COMMAND_DEG
    assert max(gaps) <= OBJECTIVE_GAP


# --- the unconstrained solution (MPCASettings.unconstrained_first) ------------------------------------------

EXACT_ATOL = 1e-7   # the unconstrained solution vs Clarabel at 1e-12 (rad, rad/s); measured below 1e-8


def mismatched_second_step(rng, settings=MPCASettings()):
    """An MPCA after two steps of a reachable instance, the second from an actuator state 1e-4 rad/(rad/s) off the
    model's prediction, so that the tracking QP starts away from its target (x̄_0 ≠ 0)."""
    g, x, y, preview = random_instance(rng, reachable=True)
    mpca = MPCA(VEHICLE, settings)
    mpca.reset(x)
    mpca.step(Demand(y_des=y, effectiveness=g, preview=preview, actuator_state=x))
    x_next = mpca.state.state_estimate + 1e-4 * rng.standard_normal(2 * M)
    result = mpca.step(Demand(y_des=preview[0], effectiveness=g, preview=np.vstack([preview[1:], preview[-1:]]),
                              actuator_state=x_next))
    return mpca, result


def test_unconstrained_solution_is_the_exact_optimum_where_no_constraint_is_active():
    """Both QPs answered without an iteration (reachable targets, a small tracking error): each z equals a tight
    interior-point solution of the same QP data, the objective is the QP's own at z, and the tracking QP's
    multipliers satisfy stationarity Pz + q + Aᵀy = 0 (only its model rows carry one)."""
    rng, checked = np.random.default_rng(40), 0
    for _ in range(30):
        mpca, result = mismatched_second_step(rng)
        target, tracking = mpca.last_target, mpca.last_tracking
        assert result.status == SolveStatus.SOLVED
        if target.iterations or tracking.iterations:   # a limit binds on this instance (about half): OSQP's
            continue
        checked += 1
        assert np.max(np.abs(mpca.tracking.first_input(tracking.z))) > 1e-6       # the tracking QP did act
        for solution, qp in ((target, mpca.target.qp), (tracking, mpca.tracking.qp)):
            np.testing.assert_allclose(solution.z, clarabel_direct(qp), rtol=0, atol=EXACT_ATOL)
            assert solution.objective == pytest.approx(qp.objective(solution.z), rel=1e-9, abs=1e-12)
        qp = mpca.tracking.qp
        p_full = qp.P + qp.P.T - np.diag(qp.P.diagonal())
        stationarity = p_full @ tracking.z + qp.q + qp.A.T @ tracking.y
        assert np.max(np.abs(stationarity)) <= 1e-9 * max(1.0, np.max(np.abs(p_full @ tracking.z)))
    assert checked >= 10


def test_unconstrained_first_leaves_binding_limits_to_osqp_and_matches_it_when_free():
    """Where a limit binds (unreachable demands) the QPs go to OSQP (iterations > 0); where none does, the
    command equals OSQP's on the same steps within OSQP's production tolerance (docs/design.md §9)."""
    rng = np.random.default_rng(41)
    for _ in range(6):
        g, x, y, preview = random_instance(rng, reachable=False)
        mpca, result, _, _ = solved_pair(g, x, y, preview)
        assert mpca.last_target.iterations > 0
    compared = 0
    for seed in range(12):
        exact, _ = mismatched_second_step(np.random.default_rng(seed))
        iterative, _ = mismatched_second_step(np.random.default_rng(seed), MPCASettings(unconstrained_first=False))
        assert iterative.last_target.iterations > 0
        if exact.last_target.iterations:
            continue
        compared += 1
        assert math.degrees(np.max(np.abs(exact.state.last_command - iterative.state.last_command))) <= FIRST_COMMAND_DEG
    assert compared >= 3


def test_a_noted_refresh_gives_the_same_numbers_whether_prepare_writes_it_or_the_next_step():
    """The daemon calls prepare() after each answer (it writes a refresh of G the step noted); an in-process
    loop does not, and the next step writes it: the commands are the same to the bit. Both allocators are
    warmed up first as the deadline monitor does (a step, a reset, the solvers set up)."""
    steps = generate_steps(VEHICLE, steps_per_segment=60, seed=3)
    runs = {}
    for prepared in (False, True):
        commands, pair = [], {}

        def allocate(step, demand):
            if step.index == 0:
                pair["a"] = MPCA(VEHICLE)
                pair["a"].step(demand)
                pair["a"].reset()
                pair["a"].prepare()
            if step.failure is not None:
                pair["a"].set_failure(step.failure)
            command = pair["a"].step(demand).command_rad
            if prepared:
                pair["a"].prepare()
            commands.append(command)
            return command

        replay(VEHICLE, steps, allocate)
        runs[prepared] = np.array(commands)
    assert np.array_equal(runs[False], runs[True])


# --- independent formulations -------------------------------------------------------------------------------

def riccati_by_iteration(a, b, q, r, iterations=5000):
    """Ψ as the limit of the Riccati difference equation (independent of scipy's DARE solver)."""
    p = q.copy()
    for _ in range(iterations):
        bp = b.T @ p
        p_next = q + a.T @ p @ a - a.T @ p @ b @ np.linalg.solve(r + bp @ b, bp @ a)
        if np.max(np.abs(p_next - p)) <= 1e-13 * np.max(np.abs(p)):
            return 0.5 * (p_next + p_next.T)
        p = p_next
    raise AssertionError("Riccati iteration did not converge")


def target_by_the_book(mpca, g, x_start, reference, lower, upper):
    """eq. 12-13 as target.py documents them (w_1 = w_2 = 0), written with cvxpy variables:

    min P_r‖r^s‖² + Q_r‖x^s‖² + R_r‖u^r − u^p‖²  s.t.  x^r_{i+1} = A x^r_i + B u^r_i (x^r_0 given),
    r^s_i = S_y(G C_act x^r_i − r_i), x_min + Δx ≤ x^r_i − x^s_i ≤ x_max − Δx, u_min + Δu ≤ u^r_i ≤ u_max − Δu,
    Δ = fraction × range; u^p = u_0 = δ_p clipped into the tightened box (``preferred``), or the minimum-energy
    input about it, u^p = u_0 + K⁺(S_y r − H x^r_0 − K u_0) with y = H x^r_0 + K U the scaled outputs of eq. 10
    (``min_energy``)."""
    s = mpca.settings.target
    a, b = mpca.model.a, mpca.model.b
    f = s.tightening_fraction
    du = f * (upper - lower)
    u_lo, u_hi = lower + du, upper - du
    x_lo = np.concatenate([u_lo, -RATE + 2 * f * RATE])
    x_hi = np.concatenate([u_hi, RATE - 2 * f * RATE])
    k = axis_scale(g)[:, None] * g
    u_p = np.tile(np.clip(VEHICLE.preferred_rad, u_lo, u_hi), (N, 1))
    if s.preferred_input == PreferredInput.MIN_ENERGY:
        big_k, big_h = np.zeros((3 * N, M * N)), np.zeros((3 * N, 2 * M))
        for i in range(N):      # y_{i+1} = S_y G C_act (A^{i+1} x_0 + Σ_{j≤i} A^{i−j} B u_j)
            big_h[3 * i:3 * i + 3] = k @ np.linalg.matrix_power(a, i + 1)[:M]
            for j in range(i + 1):
                big_k[3 * i:3 * i + 3, M * j:M * j + M] = k @ (np.linalg.matrix_power(a, i - j) @ b)[:M]
        residual = (axis_scale(g) * reference).ravel() - big_h @ x_start - big_k @ u_p.ravel()
        u_p = u_p + (np.linalg.pinv(big_k) @ residual).reshape(N, M)
    u = cp.Variable((N, M))
    x = cp.Variable((N, 2 * M))
    xs = cp.Variable((N, 2 * M))
    cons, cost = [], 0
    previous = x_start
    for i in range(N):
        cons.append(x[i] == a @ previous + b @ u[i])
        previous = x[i]
        cons += [u[i] >= u_lo, u[i] <= u_hi, x[i] - xs[i] >= x_lo, x[i] - xs[i] <= x_hi]
        rs = k @ x[i, :M] - axis_scale(g) * reference[i]
        cost += s.output_slack_weight * cp.sum_squares(rs) + s.state_slack_weight * cp.sum_squares(xs[i]) \
            + s.input_weight * cp.sum_squares(u[i] - u_p[i])
    cp.Problem(cp.Minimize(cost), cons).solve(solver=cp.CLARABEL, tol_gap_abs=1e-11, tol_gap_rel=1e-11,
                                              tol_feas=1e-11)
    return u.value, x.value


def tracking_by_the_book(mpca, g, x_error, u_ref, x_ref, lower, upper):
    """eq. 17-20 as tracking.py documents them, with Ψ from the Riccati iteration above:

    min Σ_{i=1}^{N−1} x̄_iᵀQ_i x̄_i + x̄_NᵀΨx̄_N + Σ_{i=0}^{N−1} ū_iᵀRū_i + εᵀSε,
    Q_i = q (S_y G C_act)ᵀ(S_y G C_act) + ρI, s.t. x̄_{i+1} = A x̄_i + B ū_i, hard u_min − u^r_i ≤ ū_i ≤ u_max − u^r_i,
    soft x_min − x^r_i − ε⁻ ≤ x̄_i ≤ x_max − x^r_i + ε⁺, ε ≥ 0 shared over the horizon."""
    s = mpca.settings.tracking
    a, b, c_act = mpca.model.a, mpca.model.b, mpca.model.c_act
    c = (axis_scale(g)[:, None] * g) @ c_act
    q_i = s.output_weight * c.T @ c + s.state_regularisation * np.eye(2 * M)
    psi = riccati_by_iteration(a, b, q_i, s.input_weight * np.eye(M))
    psi_root = np.linalg.cholesky(psi)
    x_lo, x_hi = np.concatenate([lower, -RATE]), np.concatenate([upper, RATE])
    ub = cp.Variable((N, M))
    xb = cp.Variable((N, 2 * M))
    ep, em = cp.Variable(2 * M, nonneg=True), cp.Variable(2 * M, nonneg=True)
    cons = []
    cost = s.slack_weight * (cp.sum_squares(ep) + cp.sum_squares(em))
    previous = x_error
    for i in range(N):
        cons.append(xb[i] == a @ previous + b @ ub[i])
        previous = xb[i]
        cons += [ub[i] >= lower - u_ref[i], ub[i] <= upper - u_ref[i],
                 xb[i] <= x_hi - x_ref[i] + ep, xb[i] >= x_lo - x_ref[i] - em]
        cost += s.input_weight * cp.sum_squares(ub[i])
        if i < N - 1:
            cost += s.output_weight * cp.sum_squares(c @ xb[i]) + s.state_regularisation * cp.sum_squares(xb[i])
        else:
            cost += cp.sum_squares(psi_root.T @ xb[i])
    cp.Problem(cp.Minimize(cost), cons).solve(solver=cp.CLARABEL, tol_gap_abs=1e-11, tol_gap_rel=1e-11,
                                              tol_feas=1e-11)
    return ub.value


@pytest.mark.parametrize("preferred", list(PreferredInput), ids=[p.value for p in PreferredInput])
@pytest.mark.parametrize("reachable", [True, False], ids=["reachable", "unreachable"])
def test_builders_encode_the_documented_problems(reachable, preferred):
    """Second step of a tight MPCA (so x^r_0 is the carried reference and x̄_0 = x_k − x^r_0 ≠ 0) against the
    problems written from the docstrings."""
    rng = np.random.default_rng(24 if reachable else 25)
    for _ in range(3):
        g, x1, y1, preview1 = random_instance(rng, reachable)
        mpca = MPCA(VEHICLE, MPCASettings(osqp=TIGHT, target=TargetSettings(preferred_input=preferred)))
        mpca.reset(x1)
        first = mpca.step(Demand(y_des=y1, effectiveness=g, preview=preview1, actuator_state=x1))
        # the surfaces did not quite follow the model: the measured state is off the prediction
        x2 = mpca.model.predict(x1, first.command_rad) + np.concatenate(
            [np.radians(rng.uniform(-1, 1, M)), np.radians(rng.uniform(-10, 10, M))])
        x2[:M] = np.clip(x2[:M], LO, HI)
        x_lower, x_upper = np.concatenate([LO, -RATE]), np.concatenate([HI, RATE])
        x_r0 = np.clip(mpca.state.reference_state, x_lower, x_upper)
        y2, preview2 = preview1[0], preview1[1:]          # the preview runs one step short: its last row held
        result = mpca.step(Demand(y_des=y2, effectiveness=g, preview=preview2, actuator_state=x2))
        assert result.status == SolveStatus.SOLVED

        reference = np.vstack([preview2, preview2[-1:]])
        u_ref, x_ref = target_by_the_book(mpca, g, x_r0, reference, LO, HI)
        got_u, got_x = mpca.target.unpack(mpca.last_target.z)
        np.testing.assert_allclose(got_u, u_ref, rtol=0, atol=INDEPENDENT_ATOL)
        np.testing.assert_allclose(got_x, x_ref, rtol=0, atol=INDEPENDENT_ATOL)

        u_bar = tracking_by_the_book(mpca, g, x2 - x_r0, u_ref, x_ref, LO, HI)
        got_ubar = mpca.last_tracking.z[:M * N].reshape(N, M)   # z = [ū_0..ū_{N−1} | …] (tracking.py)
        np.testing.assert_allclose(got_ubar, u_bar, rtol=0, atol=INDEPENDENT_ATOL)
        np.testing.assert_allclose(result.command_rad, np.clip(u_bar[0] + u_ref[0], LO, HI), rtol=0,
                                   atol=INDEPENDENT_ATOL)


@pytest.mark.parametrize("zeta, omega_n", [(0.7, {"wing": 20.0, "tail": 12.0, "body": 10.0}),
                                           (0.5, {"wing": 12.0, "tail": 8.0, "body": 5.0})])
def test_terminal_weight_solves_the_riccati_equation(zeta, omega_n):
    vehicle = VEHICLE.with_actuators(zeta, omega_n)
    mpca = MPCA(vehicle)
    settings = mpca.settings.tracking
    psi = terminal_weight(G_NOMINAL, mpca.model, settings)
    c = (axis_scale(G_NOMINAL)[:, None] * G_NOMINAL) @ mpca.model.c_act
    q_i = settings.output_weight * c.T @ c + settings.state_regularisation * np.eye(2 * M)
    want = riccati_by_iteration(mpca.model.a, mpca.model.b, q_i, settings.input_weight * np.eye(M))
    np.testing.assert_allclose(psi, want, rtol=1e-8, atol=1e-10 * np.max(np.abs(want)))
    assert np.all(np.linalg.eigvalsh(psi) > 0)
