"""MPCA stage 1, target calculation (paper §III.B, eq. 8 and 10-13).

A feasible inverse of the actuator model over the horizon: inputs u^r whose outputs meet the preview.
In the condensed form of eq. 10, x^r = F x^r_0 + G u^r (here Phi, Gamma) and y^r = H x^r_0 + K u^r:

.. math::

    \\min_{u^r, x^s}\\; \\|S_y(K u^r − r_k)\\|^2_{P_r} + x^{sT} Q_r x^s + (u^r − u^p)^T R_r (u^r − u^p)
    \\quad (12,\\; w_1 = w_2 = 0)

    \\text{s.t.}\\; u_{min} + Δu ≤ u^r ≤ u_{max} − Δu,
    \\; x_{min} + Δx ≤ Phi\\, x^r_0 + Gamma\\, u^r − x^s ≤ x_{max} − Δx \\quad (11, 13)

with r_k = [r_{k+1}; …; r_{k+N}] − H x^r_0, C_k = G(θ_k) C_act held over the horizon, and x^r_0 the reference
state carried from the previous step (eq. 10: "the state trajectory … yielding the initial state for the
moving interval I_{k+1}"). The first x^r_0 is the measured actuator state (the paper lets the optimiser pick
it).

Readings of the paper:
- eq. 12 also has linear slack weights w_1, w_2 (exact penalties) on non-negative slacks r^s ≥ |K u^r − r|.
  With w = 0 the output slack is just the residual K u^r − r, so it is folded into the cost here (no slack
  variables, no equality rows). We measured w_1 > 0 to cost OSQP 10-15× the iterations (an L1 penalty on an
  equality is degenerate for ADMM: 835 against 55 at eps 1e-5), so the quadratic weights alone relax.
- the output residual is measured after dividing each axis by its control authority, S_y = diag(1/‖G_i‖)
  (``effectiveness.axis_scale``): P_r weighs radians of coordinated deflection on every axis.
- eq. 13's last two rows are printed with y_max, y_min; they bound the state trajectory (F x^r + G u^r ∈ X),
  so they are the tightened state limits here (positions and rates), softened by x^s.
- the paper stacks the horizon backwards (x_{k+N} first); here it runs forward.
- indexing (docs/design.md §4): u^r_0 is sent at k and first moves the surfaces at k+1, so preview step i is met by
  x^r_i; the demand at k itself can no longer be met by this command.
- Δ of eq. 13 is ``tightening_fraction`` times each limit's range, so a locked surface's ±0.05 deg band is
  tightened in proportion and never vanishes.
- u^p of eq. 12 (``preferred_input``, default ``MIN_ENERGY``) is the paper's *weighted* minimum-energy input
  W⁻¹Kᵀ(KW⁻¹Kᵀ)⁻¹r with W⁻¹ = diag(1 on a healthy surface, 0 on a locked or floating one): a surface that no
  longer follows commands is left at its lock (the band's centre). With W = I it asked the locked surface
  for its share, the box refused it, and R_r then pulled the others toward a u^p that misses the preview:
  a ridge compromise (target output residual p50 2.9e-3 rad of coordinated deflection in T2-1, 7e-8 nominal)
  that cost 3.7× the nominal pitch-rate MSE with the right flap locked (8.1e-8 against 2.1e-8).
- G between matrix refreshes (eq. 10-11 hold C_k = G(θ_k) C_act): K and H are rewritten only when G moves by
  more than ``MPCASettings.effectiveness_refresh_change`` (1 %; 0.1 % when the chatter below was measured), so
  between refreshes they hold an older G_used. Each step the preview is corrected by the difference
  (:func:`current_effectiveness_reference`):
  r_i − (G(θ_k) − G_used) δ̂_i, with δ̂ the last plan's positions, so the target meets the preview through
  the present G to first order, as the paper's K_k does, and a refresh no longer steps the model.

Why the commands chattered (measured on the closed loop before this reading): the target meets the preview
exactly through the actuator model, i.e. it inverts the model over the horizon, and the ZOH discretisation of
a second-order actuator has a sampling zero near −1 (−0.83 at ωn T_s = 0.4 to −0.97 at 0.1, ζ = 0.5-0.7),
which the inverse turns into a pole: any step in what the target must meet rings at 25 Hz (the Nyquist
frequency), decaying by about that zero per step, with amplitude ≈ step / C_act B (C_act B = 0.005-0.07).
The step came from the refresh: G drifts about 1e-5 per step, so every ~100 steps the matrices jumped by
0.1 % and the exact inverse answered with a burst (T1-2: all 11 bursts began at the 11 refresh steps;
right flap 1.63, 0.83, 1.51, 0.96, … deg while the flap moved smoothly 1.13 → 1.30 deg). The tracking QP
started each step on the target (x̄_0 < 5e-15) and returned ū = 0, which is why its weights did not reach
it. With the correction, command travel is 1.00-1.02× surface travel in all 14 cases (7.8× in T1-2 before)
and under 0.1 % of steps reverse a command by more than 0.1 deg (5-20 % on the worst surface before), with no
new weight: the paper's cost and constraints are unchanged.

Measured and not chosen (T1-2, T1-6, T2-4, T2-6, 25 s, without the correction): a penalty
r_Δ‖u^r_i − u^r_{i−1}‖² in this QP smooths only by giving up tracking (r_Δ = 1: pitch-rate MSE 2×, travel
still 1.4-4.8×; r_Δ = 10: clean, MSE 7×), a second difference likewise, u^p = each step's static inverse 6-11×
the MSE; refreshing the matrices every step would remove the steps too, at a refactorisation per step. What
the correction leaves: a step in the demand itself (or a failure mid-flight) still rings the exact inverse
(a 0.1 rad/s² pitch step: −25, +29, −19, … deg commands, decaying by ~12 % a step); r_Δ would tame it only at a
tracking cost (r_Δ = 0.1 with the correction: +14 % pitch MSE, the step still 87× the surface travel).

The condensed form is used (rather than states as variables) because it has no equality rows: ADMM then
needs about half the iterations on this problem (measured), and G enters only the dense Hessian block
KᵀK, rewritten when G is refreshed.

Decision vector z = [u^r_0..u^r_{N−1} (mN) | x^s_1..x^s_N (2mN)].
"""
from __future__ import annotations

import numpy as np
from numpy.linalg import LinAlgError
from scipy.linalg import cho_factor, cho_solve

from .actuator import ActuatorModel, prediction_matrices
from .horizon import per_step
from .qp import INFINITY, PatternBuilder, QPSolution, QuadraticProgram, RepeatedBlock, within
from .settings import PreferredInput, TargetSettings
from mpca.schemas.contract import SolveStatus


WELL_CONDITIONED = 1e-6   # smallest/largest Cholesky pivot of KW⁻¹Kᵀ (condition ≤ ~1e12) for the direct solve


def weighted_right_inverse(k: np.ndarray, w_inv: np.ndarray) -> tuple[np.ndarray, bool]:
    """(W⁻¹Kᵀ(KW⁻¹Kᵀ)⁻¹, exact) for a 0/1 diagonal W⁻¹ (``w_inv``): the minimum-energy input map of u^p, the
    paper's weighted pseudo-inverse. By a Cholesky factorisation of KW⁻¹Kᵀ (3N × 3N), a tenth of the cost of an
    SVD of K, which every refresh of G pays; where KW⁻¹Kᵀ is singular (an axis the free surfaces cannot move) or
    nearly so, the pseudo-inverse W⁻¹(KW⁻¹)⁺, its limit. ``exact``: the first case, in which K u^p meets the
    preview exactly."""
    kw = k * w_inv
    try:
        factor = cho_factor(kw @ k.T)
        diagonal = np.abs(np.diag(factor[0]))
        if diagonal.min() > WELL_CONDITIONED * diagonal.max():
            return cho_solve(factor, kw).T, True
    except LinAlgError:
        pass
    return w_inv[:, None] * np.linalg.pinv(kw), False


def current_effectiveness_reference(reference: np.ndarray, planned_positions: np.ndarray, g_now: np.ndarray,
                                    g_used: np.ndarray) -> np.ndarray:
    """The preview the target must meet through the G_used in its matrices so that the present G(θ_k) meets
    ``reference`` (eq. 10-11 with C_k = G(θ_k) C_act): r_i − (G(θ_k) − G_used) δ̂_i, i = 1..N (N, 3).

    Exact to first order in the drift: G(θ_k)δ_i = G_used δ_i + (G(θ_k) − G_used)(δ̂_i + (δ_i − δ̂_i)), and the
    term left out is (≤ the refresh change, 1 %) × (how far the new plan moves from the last).
    ``planned_positions`` δ̂ (N, m):
    the last target's positions shifted one step (its last held), or x^r_0's where there is no plan yet."""
    return reference - planned_positions @ (g_now - g_used).T


class TargetProblem:
    """Builder of the eq. 11-13 QP in condensed form: :meth:`configure` when G or the limits change, then
    :meth:`update` each step; both rewrite values only."""

    def __init__(self, model: ActuatorModel, horizon: int, settings: TargetSettings):
        self.model, self.horizon, self.settings = model, horizon, settings
        m, nx, N = model.m, 2 * model.m, horizon
        self.u0, self.xs0 = 0, m * N
        n = self.xs0 + nx * N
        self.r_u, self.r_x = 0, m * N                    # rows: input box | state limits
        rows = self.r_x + nx * N
        self._phi, self._gamma = prediction_matrices(model.a, model.b, horizon)  # eq. 10: F, G

        a = PatternBuilder((rows, n))
        a.add_diagonal(self.r_u, self.u0, np.ones(m * N))
        a.add(self.r_x, self.u0, self._gamma, pattern=self._gamma != 0)
        a.add_diagonal(self.r_x, self.xs0, -np.ones(nx * N))
        matrix, _ = a.build()

        s = settings
        p = PatternBuilder((n, n), upper_triangle=True)
        hessian_key = p.add(self.u0, self.u0, np.ones((m * N, m * N)))  # 2(P_r KᵀK + R_r I): dense
        p.add_diagonal(self.xs0, self.xs0, np.full(nx * N, 2 * s.state_slack_weight))
        p_matrix, slots = p.build()
        self._hessian = RepeatedBlock([slots[hessian_key]])
        self._qp = QuadraticProgram(P=p_matrix, q=np.zeros(n), A=matrix, lb=np.full(rows, -INFINITY),
                                    ub=np.full(rows, INFINITY))
        self._k = self._h = None     # K = S_y C̄ Gamma, H = S_y C̄ Phi for the G in use
        self._fixed = np.zeros(m, dtype=bool)   # surfaces that no longer follow commands (configure)
        self._exact = None     # the affine map of the exact u^p and its trajectory (configure), where there is one
        self._step = None      # (x^r_0, preview, u^p) of the last update
        self._unwritten = False   # whether its vectors still wait to be written into the QP
        self._exact_z = None   # the last unconstrained solution's z (its trajectory is in _stacked)

    @property
    def qp(self) -> QuadraticProgram:
        """The QP, with step k's vectors q, lb, ub written: :meth:`update` leaves them to the first use, since a
        step that ends on the unconstrained solution needs none of them."""
        if self._unwritten:
            self._write_vectors()
        return self._qp

    def tightened_limits(self, u_lower: np.ndarray, u_upper: np.ndarray):
        """(u_lo, u_hi, x_lo, x_hi) after the Δ of eq. 13, for the given (failure-adjusted) position limits."""
        f = self.settings.tightening_fraction
        du = f * (u_upper - u_lower)
        rate = self.model.rate_max_rad_s
        x_lo = np.concatenate([u_lower + du, -rate * (1 - 2 * f)])
        x_hi = np.concatenate([u_upper - du, rate * (1 - 2 * f)])
        return u_lower + du, u_upper - du, x_lo, x_hi

    def configure(self, g: np.ndarray, scale: np.ndarray, limits: tuple, fixed: np.ndarray | None = None,
                  preferred_rad: np.ndarray | None = None) -> None:
        """Write what changes only with G (refreshed) or the limits (failures): the Hessian block
        2(P_r KᵀK + R_r I) with K = S_y C̄ Gamma, and the tightened ``limits`` from :meth:`tightened_limits`.
        ``fixed`` (m,) marks the surfaces that no longer follow commands (locked, floating): the minimum-energy
        u^p leaves them at their lock (W⁻¹ = 0 on them). ``preferred_rad`` δ_p (m,; 0 without): u_0 of eq. 12
        (:meth:`preferred_input`)."""
        qp, N, m, s = self._qp, self.horizon, self.model.m, self.settings
        self._unwritten = False
        self._fixed = np.zeros(m, dtype=bool) if fixed is None else np.asarray(fixed, dtype=bool)
        c_bar = np.kron(np.eye(N), (scale[:, None] * g) @ self.model.c_act)
        self._k, self._h = c_bar @ self._gamma, c_bar @ self._phi
        self._k_pinv, self._k_pinv_exact = weighted_right_inverse(self._k, np.tile(~self._fixed, N))  # with K
        self._hessian.write(qp.P, 2 * (s.output_slack_weight * self._k.T @ self._k + s.input_weight * np.eye(m * N)))
        self._scale = scale
        u_lo, u_hi, x_lo, x_hi = limits
        per_step(qp.lb, self.r_u, m, N)[:] = u_lo
        per_step(qp.ub, self.r_u, m, N)[:] = u_hi
        self._x_lo, self._x_hi = np.tile(x_lo, N), np.tile(x_hi, N)
        preferred = np.zeros(m) if preferred_rad is None else preferred_rad
        self._base = np.tile(np.where(self._fixed, 0.5 * (u_lo + u_hi), np.clip(preferred, u_lo, u_hi)), N)
        exact = s.preferred_input == PreferredInput.MIN_ENERGY and self._k_pinv_exact
        self._exact = self._exact_map(np.tile(u_lo, N), np.tile(u_hi, N)) if exact else None

    def _exact_map(self, u_lo: np.ndarray, u_hi: np.ndarray) -> tuple[np.ndarray, ...]:
        """(M, c, lo, hi): [u^p; x^r_1..x^r_N] = c + M [r; x^r_0] for the minimum-energy u^p of eq. 12 and its
        trajectory by eq. 10, where K u^p meets the preview exactly, with the tightened limits (eq. 11, 13) of
        both stacked the same way. u^p = u_0 + K⁺(S_y r − H x^r_0 − K u_0) and x^r = Phi x^r_0 + Gamma u^p are
        affine in (r, x^r_0), so the step needs one product for both and one comparison."""
        pinv, gamma = self._k_pinv, self._gamma
        on_preview = pinv * np.tile(self._scale, self.horizon)     # K⁺ S_y
        on_start = -pinv @ self._h                                # −K⁺ H
        offset = self._base - pinv @ (self._k @ self._base)
        matrix = np.block([[on_preview, on_start], [gamma @ on_preview, self._phi + gamma @ on_start]])
        return (matrix, np.concatenate([offset, gamma @ offset]), np.concatenate([u_lo, self._x_lo]),
                np.concatenate([u_hi, self._x_hi]))

    def update(self, x_start: np.ndarray, reference: np.ndarray) -> np.ndarray:
        """Step k from x^r_0 and the preview r_{k+1..k+N} (N, 3), after :meth:`configure`; returns the u^p (N, m)
        of eq. 12 (:meth:`preferred_input`). The vectors q, lb, ub are written when :attr:`qp` is next used."""
        self._exact_z = None
        if self._exact is None:
            preferred = self.preferred_input(self._residual(x_start, reference))
        else:
            matrix, offset = self._exact[:2]
            self._stacked = offset + matrix @ np.concatenate((reference.ravel(), x_start))
            preferred = self._stacked[:self.xs0].reshape(self.horizon, -1)
        self._step, self._unwritten = (x_start, reference, preferred), True
        return preferred

    def _residual(self, x_start: np.ndarray, reference: np.ndarray) -> np.ndarray:
        """S_y r_k of eq. 11: the scaled preview less the free response H x^r_0."""
        return (reference * self._scale).ravel() - self._h @ x_start

    def _write_vectors(self) -> None:
        """q, lb, ub of the last :meth:`update`: q = −2(P_r Kᵀ S_y r_k + R_r u^p), the state limits less
        Phi x^r_0."""
        qp, s = self._qp, self.settings
        x_start, reference, preferred = self._step
        residual = self._residual(x_start, reference)
        qp.q[self.u0:self.xs0] = -2 * (s.output_slack_weight * self._k.T @ residual
                                       + s.input_weight * preferred.ravel())
        free = self._phi @ x_start
        np.subtract(self._x_lo, free, out=qp.lb[self.r_x:])
        np.subtract(self._x_hi, free, out=qp.ub[self.r_x:])
        self._unwritten = False

    def preferred_input(self, residual: np.ndarray) -> np.ndarray:
        """u^p (N, m) of eq. 12 for the scaled preview residual r_k = S_y r − H x^r_0 (eq. 11).

        ``MIN_ENERGY`` (default): the paper's weighted minimum-energy input taken about the preferred
        deflections u_0, u^p = u_0 + W⁻¹Kᵀ(KW⁻¹Kᵀ)⁻¹(r_k − K u_0), W⁻¹ = diag(1 healthy, 0 locked or floating):
        it meets the preview exactly with the surfaces that can move, so R_r only resolves the redundancy and a
        reachable demand is met with no output error (with u^p = δ_p the quadratic output penalty is a ridge
        regression against R_r and leaves a steady error). ``PREFERRED``: u^p = u_0 (the paper's "u^p = 0").
        u_0 = δ_p clipped into the tightened box; on a fixed surface the centre of its band (where it is).
        Where K u^p meets the preview exactly, :meth:`update` takes the same u^p from :meth:`_exact_map`."""
        base = self._base
        if self.settings.preferred_input == PreferredInput.MIN_ENERGY:
            base = base + self._k_pinv @ (residual - self._k @ base)
        return base.reshape(self.horizon, -1)

    def unconstrained_solution(self) -> QPSolution | None:
        """The QP's optimum z = [u^p | 0] when no constraint is active there, else None (after :meth:`update`).

        The cost of eq. 12 is zero at u^r = u^p, x^s = 0 when K u^p meets the preview exactly (``MIN_ENERGY``
        with K W⁻¹Kᵀ well conditioned): that is its unconstrained minimiser (paper §III.E's "unconstrained MPCA
        problem"). Where u^p lies in the tightened box and its trajectory Phi x^r_0 + Gamma u^p within the
        tightened state limits (eq. 11, 13 with x^s = 0), no constraint is active and it is the QP's exact
        optimum, found without an iteration. Its objective ½zᵀPz + qᵀz is then −(P_r‖S_y r_k‖² + R_r‖u^p‖²)
        (eq. 12's zero less the constant the QP leaves out)."""
        if self._exact is None:
            return None
        lo, hi = self._exact[2:]
        if not within(self._stacked, lo, hi):
            return None
        s, u = self.settings, self._stacked[:self.xs0]
        residual = self._residual(*self._step[:2])
        z = self._exact_z = np.zeros(self._qp.n)
        z[self.u0:self.xs0] = u
        return QPSolution(z=z, y=np.zeros(self._qp.lb.size), status=SolveStatus.SOLVED, iterations=0,
                          objective=-float(s.output_slack_weight * residual @ residual + s.input_weight * u @ u))

    def unpack(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(u^r (N, m), x^r_1..x^r_N (N, 2m)) from a solution, the states by eq. 10 from the last x^r_0."""
        N, m = self.horizon, self.model.m
        u = z[self.u0:self.xs0]
        x = self._stacked[self.xs0:] if z is self._exact_z else self._phi @ self._step[0] + self._gamma @ u
        return u.reshape(N, m), x.reshape(N, 2 * m)
