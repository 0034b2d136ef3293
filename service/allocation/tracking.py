"""MPCA stage 2, model-predictive tracking of the target (paper §III.D, eq. 17-20).

On the error system x̄ = x − x^r, ū = u − u^r (eq. 9):

.. math::

    \\min\\; \\sum_{i=1}^{N−1} x̄_i^T Q_i x̄_i + x̄_N^T Ψ x̄_N + \\sum_{i=0}^{N−1} ū_i^T R ū_i
    + ε^T S ε \\quad (17, 20)

    \\text{s.t.}\\; x̄_{i+1} = A x̄_i + B ū_i,\\; u_{min} − u^r_i ≤ ū_i ≤ u_{max} − u^r_i \\text{ (hard)},
    \\; x_{min} − x^r_i − ε^- ≤ x̄_i ≤ x_{max} − x^r_i + ε^+ \\text{ (soft)},\\; ε ≥ 0 \\quad (18, 19)

with Q_i = C_iᵀ Q C_i (C_i = G(θ_k) C_act held over the horizon, Q = q·S_y² with S_y = diag(1/‖G_i‖) so that
q weighs radians of coordinated deflection on every axis: ``effectiveness.axis_scale``), Ψ the solution of the discrete algebraic
Riccati equation for (A, B, Q_i, R), and x̄_0 = x_k − x^r_0 given. The command is u_k = ū_0 + u^r_0, projected
onto the hard limits so they hold exactly (OSQP meets constraints only to its tolerance).

Readings of the paper:
- eq. 18 writes the soft constraints with E = [C_k; −C_k], limits on the output y; the allocator's physical
  limits are the states' (surface position and rate, eq. 7), so those are the soft constraints here.
- eq. 19 uses one slack vector ε_k for the whole horizon; so do we (ε⁺, ε⁻ per state, shared over i).
- eq. 20 penalises ε only quadratically, so an active limit is exceeded in proportion to its multiplier
  (≈ λ/2S). An added linear term would make the penalty exact, but we measured it to cost ADMM hundreds of
  iterations (an L1 penalty is degenerate for it), so S alone is used, large enough that the excess is small.
- Q_i is only positive semidefinite (G has a null space); a small ``state_regularisation``·I is added so the
  surfaces in that null space also settle on the target and the problem stays strictly convex.

Decision vector z = [ū_0..ū_{N−1} (mN) | x̄_1..x̄_N (2mN) | ε⁺ (2m) | ε⁻ (2m)].
"""
from __future__ import annotations

import numpy as np
from scipy.linalg import solve_discrete_are

from .actuator import ActuatorModel
from .effectiveness import axis_scale
from .horizon import add_dynamics, per_step
from .qp import INFINITY, PatternBuilder, QPSolution, QuadraticProgram, RepeatedBlock, within
from .settings import TrackingSettings
from mpca.schemas.contract import SolveStatus


def state_weight(g: np.ndarray, model: ActuatorModel, settings: TrackingSettings) -> np.ndarray:
    """Q_i = C_iᵀ Q C_i + ρI with C_i = G C_act (eq. 17) and Q = q·S_y², S_y = diag(1/‖G_i‖)."""
    return _state_weight(axis_scale(g)[:, None] * g, model, settings)


def _state_weight(scaled_g: np.ndarray, model: ActuatorModel, settings: TrackingSettings) -> np.ndarray:
    c = scaled_g @ model.c_act
    return settings.output_weight * c.T @ c + settings.state_regularisation * np.eye(c.shape[1])


def terminal_weight(g: np.ndarray, model: ActuatorModel, settings: TrackingSettings) -> np.ndarray:
    """Ψ from the discrete algebraic Riccati equation Ψ = AᵀΨA − AᵀΨB(R + BᵀΨB)⁻¹BᵀΨA + Q_i."""
    r = settings.input_weight * np.eye(model.m)
    psi = solve_discrete_are(model.a, model.b, state_weight(g, model, settings), r)
    return 0.5 * (psi + psi.T)


class TrackingProblem:
    """Builder of the eq. 17-20 QP: :meth:`configure` when G or the limits change, then :meth:`update` each
    step; both rewrite values only."""

    def __init__(self, model: ActuatorModel, horizon: int, settings: TrackingSettings):
        self.model, self.horizon, self.settings = model, horizon, settings
        m, nx, N = model.m, 2 * model.m, horizon
        self.u0, self.x0, self.ep0, self.em0 = 0, m * N, m * N + nx * N, m * N + nx * N + nx
        n = self.em0 + nx
        self.r_dyn, self.r_u = 0, nx * N
        self.r_xu = self.r_u + m * N
        self.r_xl = self.r_xu + nx * N
        self.r_e = self.r_xl + nx * N
        rows = self.r_e + 2 * nx

        a = PatternBuilder((rows, n))
        add_dynamics(a, model, N, self.r_dyn, self.u0, self.x0)
        a.add_diagonal(self.r_u, self.u0, np.ones(m * N))
        a.add_diagonal(self.r_xu, self.x0, np.ones(nx * N))
        a.add_diagonal(self.r_xl, self.x0, np.ones(nx * N))
        for i in range(N):
            a.add_diagonal(self.r_xu + i * nx, self.ep0, -np.ones(nx))
            a.add_diagonal(self.r_xl + i * nx, self.em0, np.ones(nx))
        a.add_diagonal(self.r_e, self.ep0, np.ones(2 * nx))
        matrix, _ = a.build()

        s = settings
        p = PatternBuilder((n, n), upper_triangle=True)
        p.add_diagonal(self.u0, self.u0, np.full(m * N, 2 * s.input_weight))
        # Q_i = C_actᵀGᵀQGC_act + ρI: a dense position block and a diagonal, whatever G is
        q_pattern = np.eye(nx, dtype=bool)
        q_pattern[:m, :m] = True
        q_keys = [p.add(self.x0 + i * nx, self.x0 + i * nx, np.ones((nx, nx)), pattern=q_pattern)
                  for i in range(N - 1)]
        psi_key = p.add(self.x0 + (N - 1) * nx, self.x0 + (N - 1) * nx, np.ones((nx, nx)))
        p.add_diagonal(self.ep0, self.ep0, np.full(2 * nx, 2 * s.slack_weight))
        p_matrix, slots = p.build()
        self._q_block = RepeatedBlock([slots[k] for k in q_keys])
        self._psi_block = RepeatedBlock([slots[psi_key]])
        q = np.zeros(n)
        lb, ub = np.full(rows, -INFINITY), np.full(rows, INFINITY)
        lb[self.r_dyn:self.r_u] = ub[self.r_dyn:self.r_u] = 0.0  # model rows; the first block gets A x̄_0
        lb[self.r_e:] = 0.0
        self._qp = QuadraticProgram(P=p_matrix, q=q, A=matrix, lb=lb, ub=ub)
        self._g_terminal = None
        self._step = None   # (x̄_0, [u^r; x^r]) of the last update
        self._unwritten = False   # whether its bounds still wait to be written into the QP

    @property
    def qp(self) -> QuadraticProgram:
        """The QP, with step k's bounds written: :meth:`update` leaves them to the first use, since a step that
        ends on the unconstrained solution needs none of them."""
        if self._unwritten:
            self._write_bounds()
        return self._qp

    def _needs_new_terminal(self, g: np.ndarray) -> bool:
        if self._g_terminal is None:
            return True
        scale = np.linalg.norm(self._g_terminal)
        return np.linalg.norm(g - self._g_terminal) > self.settings.terminal_refresh_change * max(scale, 1e-12)

    def configure(self, g: np.ndarray, scale: np.ndarray, u_lower: np.ndarray, u_upper: np.ndarray,
                  x_lower: np.ndarray, x_upper: np.ndarray, refresh_terminal: bool = False) -> None:
        """Write what changes only with G (refreshed) or the limits: Q_i, the hard input and soft state limits,
        and Ψ when G moved by more than ``terminal_refresh_change`` since it was last computed or on
        ``refresh_terminal`` (a failure); then the unconstrained solution's maps for these weights."""
        qp, N = self._qp, self.horizon
        self._unwritten = False
        q_i = _state_weight(scale[:, None] * g, self.model, self.settings)
        self._q_block.write(qp.P, 2 * q_i)
        if refresh_terminal or self._needs_new_terminal(g):
            self._psi = terminal_weight(g, self.model, self.settings)
            self._psi_block.write(qp.P, 2 * self._psi)
            self._g_terminal = g.copy()
        self._limits = (u_lower, u_upper, x_lower, x_upper)
        u_map, x_map, y_map, value = self._unconstrained_maps(q_i, self._psi)
        # ū and x̄ stacked as the target's [u^r; x^r], so that ū + u^r and x̄ + x^r are checked in one comparison
        self._free_maps = (np.vstack([u_map, x_map]), y_map, value,
                           np.concatenate([np.tile(u_lower, N), np.tile(x_lower, N)]),
                           np.concatenate([np.tile(u_upper, N), np.tile(x_upper, N)]))

    def _unconstrained_maps(self, q_i: np.ndarray, psi: np.ndarray) -> tuple[np.ndarray, ...]:
        """(U, X, Y, V) with ū = U x̄_0, x̄ = X x̄_0 the minimiser of eq. 17 subject to eq. 9's model alone, Y x̄_0
        the model rows' multipliers and x̄_0ᵀ V x̄_0 its cost: the finite-horizon LQ solution by the backward
        Riccati recursion from S_N = Ψ, S_i = Q_i + AᵀS_{i+1}(A − B K_i), K_i = (R + BᵀS_{i+1}B)⁻¹BᵀS_{i+1}A,
        ū_i = −K_i x̄_i."""
        a, b, N = self.model.a, self.model.b, self.horizon
        r = self.settings.input_weight * np.eye(self.model.m)
        s, gains = psi, [None] * N
        for i in reversed(range(N)):
            bs = b.T @ s
            gains[i] = np.linalg.solve(r + bs @ b, bs @ a)
            s = (q_i if i > 0 else 0.0) + a.T @ s @ (a - b @ gains[i])   # S_i; at i = 0 the cost-to-go less Q
        x, inputs, states = np.eye(a.shape[0]), [], []
        for gain in gains:
            inputs.append(-gain @ x)
            x = a @ x + b @ inputs[-1]
            states.append(x)
        # multipliers of the model rows (P z + Aᵀy = 0 on the x̄ columns): y_{N−1} = −2Ψx̄_N,
        # y_{j−1} = −2Q_i x̄_j + Aᵀy_j
        costates = [-2 * psi @ states[-1]]
        for x_j in reversed(states[:-1]):
            costates.append(-2 * q_i @ x_j + a.T @ costates[-1])
        return np.vstack(inputs), np.vstack(states), np.vstack(costates[::-1]), 0.5 * (s + s.T)

    def unconstrained_solution(self) -> QPSolution | None:
        """The QP's exact optimum when no inequality is active at the model-constrained minimiser (after
        :meth:`update`), else None: ū = U x̄_0, x̄ = X x̄_0, ε = 0 (paper §III.E's "unconstrained MPCA problem"),
        kept where it meets the hard input limits and the soft state limits without slack (ū + u^r and x̄ + x^r
        within the limits). In the closed loop whose actuators match the model, x̄_0 is zero to rounding and so
        is the answer."""
        free, y_map, value, lower, upper = self._free_maps
        x_error, reference = self._step
        error = free @ x_error
        if not within(error + reference, lower, upper):
            return None
        qp = self._qp
        z, y = np.zeros(qp.n), np.zeros(qp.lb.size)
        z[self.u0:self.ep0] = error
        y[self.r_dyn:self.r_u] = y_map @ x_error
        return QPSolution(z=z, y=y, status=SolveStatus.SOLVED, iterations=0,
                          objective=float(x_error @ value @ x_error))

    def update(self, x_error: np.ndarray, x_reference: np.ndarray, u_reference: np.ndarray) -> None:
        """Step k from x̄_0 = x_k − x^r_0, the target x^r_1..x^r_N (N, 2m) and u^r (N, m); the bounds are written
        when :attr:`qp` is next used."""
        self._step = (x_error, np.concatenate((u_reference.ravel(), x_reference.ravel())))
        self._unwritten = True

    def _write_bounds(self) -> None:
        """The last :meth:`update`'s bounds: A x̄_0 on the first model rows, the limits less the target."""
        qp, nx, N, m = self._qp, 2 * self.model.m, self.horizon, self.model.m
        u_lower, u_upper, x_lower, x_upper = self._limits
        x_error, reference = self._step
        self._unwritten = False
        u_reference, x_reference = reference[:m * N].reshape(N, m), reference[m * N:].reshape(N, nx)
        qp.lb[self.r_dyn:self.r_dyn + nx] = qp.ub[self.r_dyn:self.r_dyn + nx] = self.model.a @ x_error
        np.subtract(u_lower, u_reference, out=per_step(qp.lb, self.r_u, m, N))
        np.subtract(u_upper, u_reference, out=per_step(qp.ub, self.r_u, m, N))
        np.subtract(x_upper, x_reference, out=per_step(qp.ub, self.r_xu, nx, N))
        np.subtract(x_lower, x_reference, out=per_step(qp.lb, self.r_xl, nx, N))

    def first_input(self, z: np.ndarray) -> np.ndarray:
        """ū_0 of a solution."""
        return z[self.u0:self.u0 + self.model.m]
