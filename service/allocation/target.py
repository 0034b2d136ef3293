"""MPCA stage 1, target calculation (paper §III.B, eq. 8 and 10-13).

A feasible inverse of the actuator model over the horizon: inputs u^r whose outputs meet the preview.

.. math::

    \\min\\; r^{sT} P_r r^s + x^{sT} Q_r x^s + (u^r − u^p)^T R_r (u^r − u^p) \\quad (12,\\; w_1 = w_2 = 0)

    \\text{s.t.}\\; x^r_{i+1} = A x^r_i + B u^r_i,\\; S_y(C_k x^r_i − r_{k+i}) = r^s_i,
    \\; x_{min} + Δx ≤ x^r_i − x^s_i ≤ x_{max} − Δx,\\; u_{min} + Δu ≤ u^r_i ≤ u_{max} − Δu \\quad (13)

for i = 1..N (inputs i = 0..N−1), with C_k = G(θ_k) C_act held over the horizon and x^r_0 the reference state
carried from the previous step (eq. 10: "the state trajectory … yielding the initial state for the moving
interval I_{k+1}"). The first x^r_0 is the measured actuator state (the paper lets the optimiser pick it).

Readings of the paper:
- eq. 12 also has linear slack weights w_1, w_2 (exact penalties) on non-negative slacks r^s ≥ |C x^r − r|.
  With w = 0 a non-negative slack bounding |e| is the same problem as a free slack e, which is what is solved
  here. We measured w_1 > 0 to cost OSQP 10-15× the iterations (an L1 penalty on an equality is degenerate
  for ADMM: 835 against 55 at eps 1e-5), so the quadratic weights alone carry the relaxation.
- the output slack is measured after dividing each axis by its control authority, S_y = diag(1/‖G_i‖)
  (``effectiveness.axis_scale``): P_r weighs radians of coordinated deflection on every axis.
- eq. 13's last two rows are printed with y_max, y_min; they bound the state trajectory (F x^r + G u^r ∈ X),
  so they are the tightened state limits here (positions and rates).
- the paper stacks the horizon backwards (x_{k+N} first); here it runs forward. States are variables with the
  model as equality rows (the sparse form of eq. 10): the same problem, fewer nonzeros.
- indexing (DESIGN.md §4): u^r_0 is sent at k and first moves the surfaces at k+1, so preview step i is met by
  x^r_i; the demand at k itself can no longer be met by this command.
- Δ of eq. 13 is ``tightening_fraction`` times each limit's range, so a locked surface's ±0.05 deg band is
  tightened in proportion and never vanishes.

Decision vector z = [u^r_0..u^r_{N−1} (mN) | x^r_1..x^r_N (2mN) | r^s_1..r^s_N (3N) | x^s_1..x^s_N (2mN)].
"""
from __future__ import annotations

import numpy as np

from .actuator import ActuatorModel, prediction_matrices
from .horizon import add_dynamics, per_step, shifted
from .qp import INFINITY, PatternBuilder, QuadraticProgram, RepeatedBlock
from .settings import PreferredInput, TargetSettings


class TargetProblem:
    """Builder of the eq. 12-13 QP; :meth:`update` rewrites only values."""

    def __init__(self, model: ActuatorModel, horizon: int, settings: TargetSettings):
        self.model, self.horizon, self.settings = model, horizon, settings
        m, nx, N = model.m, 2 * model.m, horizon
        self.u0, self.x0, self.rs0 = 0, m * N, m * N + nx * N
        self.xs0 = self.rs0 + 3 * N
        n = self.xs0 + nx * N
        # rows: dynamics | input box | outputs | state limits
        self.r_dyn, self.r_u = 0, nx * N
        self.r_y = self.r_u + m * N
        self.r_x = self.r_y + 3 * N
        rows = self.r_x + nx * N

        a = PatternBuilder((rows, n))
        add_dynamics(a, model, N, self.r_dyn, self.u0, self.x0)
        a.add_diagonal(self.r_u, self.u0, np.ones(m * N))
        c_keys = [a.add(self.r_y + 3 * i, self.x0 + i * nx, np.ones((3, m))) for i in range(N)]
        a.add_diagonal(self.r_y, self.rs0, -np.ones(3 * N))
        a.add_diagonal(self.r_x, self.x0, np.ones(nx * N))
        a.add_diagonal(self.r_x, self.xs0, -np.ones(nx * N))
        matrix, slots = a.build()
        self._c_block = RepeatedBlock([slots[k] for k in c_keys])  # C_k = G C_act in every step

        s = settings
        p_diag = np.concatenate([np.full(m * N, 2 * s.input_weight), np.zeros(nx * N),
                                 np.full(3 * N, 2 * s.output_slack_weight),
                                 np.full(nx * N, 2 * s.state_slack_weight)])
        p = PatternBuilder((n, n), upper_triangle=True)
        p.add_diagonal(0, 0, p_diag)
        p_matrix, _ = p.build()
        lb, ub = np.full(rows, -INFINITY), np.full(rows, INFINITY)
        lb[self.r_dyn:self.r_u] = ub[self.r_dyn:self.r_u] = 0.0  # model rows; the first block gets A x^r_0
        self.qp = QuadraticProgram(P=p_matrix, q=np.zeros(n), A=matrix, lb=lb, ub=ub)
        self._g = None
        self.z_steps = ((self.u0, m), (self.x0, nx), (self.rs0, 3), (self.xs0, nx))
        self.y_steps = ((self.r_dyn, nx), (self.r_u, m), (self.r_y, 3), (self.r_x, nx))
        self._phi, self._gamma = prediction_matrices(model.a, model.b, horizon)  # eq. 10, for u^p

    def tightened_limits(self, u_lower: np.ndarray, u_upper: np.ndarray):
        """(u_lo, u_hi, x_lo, x_hi) after the Δ of eq. 13, for the given (failure-adjusted) position limits."""
        f = self.settings.tightening_fraction
        du = f * (u_upper - u_lower)
        rate = self.model.rate_max_rad_s
        x_lo = np.concatenate([u_lower + du, -rate * (1 - 2 * f)])
        x_hi = np.concatenate([u_upper - du, rate * (1 - 2 * f)])
        return u_lower + du, u_upper - du, x_lo, x_hi

    def update(self, g: np.ndarray, scale: np.ndarray, u_lower: np.ndarray, u_upper: np.ndarray,
               x_start: np.ndarray, reference: np.ndarray, preferred: np.ndarray) -> bool:
        """Write step k's data: G with its axis scale S_y, the limits, x^r_0, the preview r_{k+1..k+N} (N, 3)
        and u^p (N, m). Returns True when the matrix values changed (G differs from the last step)."""
        qp, N, m, nx = self.qp, self.horizon, self.model.m, 2 * self.model.m
        changed = self._g is None or not np.array_equal(g, self._g)
        if changed:
            self._c_block.write(qp.A, scale[:, None] * g)
            self._g = g.copy()
        u_lo, u_hi, x_lo, x_hi = self.tightened_limits(u_lower, u_upper)
        qp.lb[self.r_dyn:self.r_dyn + nx] = qp.ub[self.r_dyn:self.r_dyn + nx] = self.model.a @ x_start
        per_step(qp.lb, self.r_u, m, N)[:] = u_lo
        per_step(qp.ub, self.r_u, m, N)[:] = u_hi
        qp.lb[self.r_y:self.r_x] = qp.ub[self.r_y:self.r_x] = (reference * scale).ravel()
        per_step(qp.lb, self.r_x, nx, N)[:] = x_lo
        per_step(qp.ub, self.r_x, nx, N)[:] = x_hi
        qp.q[self.u0:self.x0] = -2 * self.settings.input_weight * preferred.ravel()
        return changed

    def preferred_input(self, g: np.ndarray, u_lower, u_upper, x_start, reference, preferred_rad) -> np.ndarray:
        """u^p (N, m): the preferred deflections, or the paper's weighted minimum-energy input (W = I) about them:
        u^p = u_0 + Kᵀ(KKᵀ)⁻¹(r − H x^r_0 − K u_0), K the condensed input-to-output map of eq. 10."""
        u_lo, u_hi, _, _ = self.tightened_limits(u_lower, u_upper)
        base = np.tile(np.clip(preferred_rad, u_lo, u_hi), (self.horizon, 1))
        if self.settings.preferred_input == PreferredInput.PREFERRED:
            return base
        c = np.kron(np.eye(self.horizon), g @ self.model.c_act)
        k, h = c @ self._gamma, c @ self._phi
        residual = reference.ravel() - h @ x_start - k @ base.ravel()
        return base + np.linalg.lstsq(k, residual, rcond=None)[0].reshape(self.horizon, -1)

    def unpack(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(u^r (N, m), x^r_1..x^r_N (N, 2m)) from a solution."""
        N, m = self.horizon, self.model.m
        return z[self.u0:self.x0].reshape(N, m), z[self.x0:self.rs0].reshape(N, 2 * m)

    def warm_start(self, z: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The previous primal and dual solutions shifted one step (the horizon moves by one sample)."""
        return shifted(z, self.z_steps, self.horizon), shifted(y, self.y_steps, self.horizon)
