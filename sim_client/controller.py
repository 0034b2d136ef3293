"""Model-reference dynamic-inversion flight controller and the demand predictor (paper §II, §III.C; docs/design.md §3).

Controller, at each step k (T_s = 0.02 s)::

    ω̇_m(k)    = K_m (ω_cmd(k) − ω_m(k))                    reference model W_m(s) = (sI + K_m)⁻¹ K_m
    ω̃(k)      = ω_m(k) − ω(k),   ∫ω̃(k) = ∫ω̃(k−1) + T_s ω̃(k)
    ω̇_des(k)  = ω̇_m(k) + K_p ω̃(k) + K_i ∫ω̃(k) + K_d (ω̃(k) − ω̃(k−1)) / T_s     (PID with unit feed-forward)
    y_des(k)  = ω̇_des(k) − f(ω(k), θ_k) − ε(θ_k)           (eq. 4), f = I⁻¹ (G_wb − ω × Iω)
    ω_m(k+1)  = ω_m(k) + T_s ω̇_m(k)

The reference model is discretised by forward Euler on the control step (a digital prefilter; pole 1 − K_m T_s =
0.9 against exp(−0.1) = 0.905 for the exact one). This choice makes the feed-forward ω̇_m(k) exactly the model's
increment over the step, so a loop that achieves ω̇ = ω̇_des follows ω_m sample for sample, and the predictor below
(whose step is the same Euler step) reproduces the model exactly. Gains (docs/design.md §3): K_m = diag(5, 5, 5) rad/s,
K_p = diag(10, 10, 10), K_i = diag(5, 5, 5), K_d = 0.

Predictor (paper §III.C, with docs/design.md §3's corrections). θ_k (α, β, q̄, V) and ε_k are held over the horizon;
ω_cmd(k..k+N) is known from the command schedule::

    ω̂(k)       = ω_m(k)                                    (the paper prints ω̂(k) = ω(k); see below)
    ω̂(k+i+1)   = ω̂(k+i) + T_s K_m (ω_cmd(k+i) − ω̂(k+i))     (the paper prints (1/T_s) K_m: a typo, the
                                                             dimensionally right Euler step has T_s)
    ŷ(k+i)     = K_m (ω_cmd(k+i) − ω̂(k+i)) − f(ω̂(k+i), θ_k) − ε_k,        i = 0..N
    preview_i  = ŷ(k+i) + (y_des(k) − ŷ(k)),                                  i = 1..N

Reading chosen: the feed-forward prediction starts from the reference model's own state ω_m(k), so that ω̂
reproduces ω_m(k+i) and K_m(ω_cmd − ω̂) reproduces the ω̇_m(k+i) the controller will compute; starting from ω(k)
would add a spurious catch-up term K_m(ω − ω_m) that the controller never produces. The offset (the actual
demand minus the predictor's own value at i = 0) carries the feedback terms K_p ω̃ + K_i ∫ω̃ and f(ω) − f(ω_m)
into every preview step, so the preview starts from the demand actually sent.

Option ``propagate_flow_angles`` (off = the paper's θ held; the closed loop turns it on wherever the FDM has a flow
model, ``fdm.has_flow_model``): also predict α and β with the rigid body's kinematics (Heun's method on the same
step), driven by ω̂. With θ held, the preview misses Cm_α·Δα over the
horizon, which on the default vehicle is most of y_des's change over 0.2 s during a pitch manoeuvre: on the T1-1
run with ideal actuators the preview at i = N is off by up to 0.05 rad/s² (|y_des| ≤ 0.5) with θ held, and by
1.4e-3 rad/s² with the flow angles predicted.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mpca.schemas.contract import HORIZON_STEPS, SAMPLE_PERIOD_S

from mpca.sim_client.fdm import FlightDynamics



def _diag(values) -> np.ndarray:
    return np.diag(np.asarray(values, dtype=float))


@dataclass(frozen=True)
class Gains:
    """Controller gains (3 × 3 matrices; the paper's are diagonal). Units: K_m, K_p 1/s; K_i 1/s²; K_d 1."""

    k_m: np.ndarray = field(default_factory=lambda: _diag([5.0, 5.0, 5.0]))
    k_p: np.ndarray = field(default_factory=lambda: _diag([10.0, 10.0, 10.0]))
    k_i: np.ndarray = field(default_factory=lambda: _diag([5.0, 5.0, 5.0]))
    k_d: np.ndarray = field(default_factory=lambda: _diag([0.0, 0.0, 0.0]))


@dataclass(frozen=True)
class ControlOutput:
    """One controller step; all (3,) in rad/s or rad/s². ``omega_m`` is ω_m(k), before the model's update."""

    y_des: np.ndarray
    omega_dot_des: np.ndarray
    omega_m: np.ndarray
    omega_dot_m: np.ndarray


class FlightController:
    """Reference model + PID outer loop + dynamic inversion (paper §II, eq. 4). Deterministic; keeps its state."""

    def __init__(self, aero: FlightDynamics, ts: float = SAMPLE_PERIOD_S, gains: Gains | None = None):
        self.aero = aero
        self.ts = float(ts)
        self.gains = gains or Gains()
        self.reset()

    def reset(self, omega_m0: np.ndarray | None = None) -> None:
        """Reference-model state ω_m(0) (default 0); integral and derivative memory cleared."""
        self.omega_m = np.zeros(3) if omega_m0 is None else np.array(omega_m0, dtype=float)
        self.integral = np.zeros(3)
        self._prev_error: np.ndarray | None = None

    def step(self, omega_cmd: np.ndarray, omega: np.ndarray, alpha: float, beta: float,
             intercept: np.ndarray) -> ControlOutput:
        """y_des(k) from ω_cmd(k), the measured ω(k), α(k), β(k) and the identified ε(k) (eq. 4)."""
        g, ts = self.gains, self.ts
        omega_m = self.omega_m
        omega_dot_m = g.k_m @ (omega_cmd - omega_m)
        error = omega_m - omega
        self.integral = self.integral + ts * error
        deriv = np.zeros(3) if self._prev_error is None else (error - self._prev_error) / ts
        self._prev_error = error
        omega_dot_des = omega_dot_m + g.k_p @ error + g.k_i @ self.integral + g.k_d @ deriv
        y_des = omega_dot_des - self.aero.f(omega, alpha, beta) - intercept
        self.omega_m = omega_m + ts * omega_dot_m
        return ControlOutput(y_des=y_des, omega_dot_des=omega_dot_des, omega_m=omega_m, omega_dot_m=omega_dot_m)


class Predictor:
    """Preview y_des(k+1..k+N) of the demand (paper §III.C with docs/design.md §3's corrections; module docstring)."""

    def __init__(self, aero: FlightDynamics, ts: float = SAMPLE_PERIOD_S, k_m: np.ndarray | None = None, horizon: int = HORIZON_STEPS,
                 propagate_flow_angles: bool = False):
        if horizon < 1:
            raise ValueError(f"horizon = {horizon!r}: must be ≥ 1")
        self.aero = aero
        self.ts = float(ts)
        self.k_m = Gains().k_m if k_m is None else np.asarray(k_m, dtype=float)
        self.horizon = int(horizon)
        self.propagate_flow_angles = bool(propagate_flow_angles)
        # ω̂(k+i) = Aⁱ ω̂(k) + Σ_{j<i} A^{i−1−j} B ω_cmd(k+j), A = I − T_s K_m, B = T_s K_m: stacked over i = 0..N
        n = self.horizon + 1
        a = np.eye(3) - self.ts * self.k_m
        b = self.ts * self.k_m
        self._from_start = np.zeros((n, 3, 3))
        self._from_cmd = np.zeros((n, 3, n, 3))
        power = np.eye(3)
        for i in range(n):
            self._from_start[i] = power
            power = a @ power
        for i in range(n):
            for j in range(i):
                self._from_cmd[i, :, j, :] = np.linalg.matrix_power(a, i - 1 - j) @ b
        self._from_start = self._from_start.reshape(3 * n, 3)
        self._from_cmd = self._from_cmd.reshape(3 * n, 3 * n)

    def omega_hat(self, omega_cmd: np.ndarray, omega_start: np.ndarray) -> np.ndarray:
        """ω̂(k..k+N) (N+1, 3) from ω_cmd(k..k+N) (N+1, 3) and ω̂(k)."""
        n = self.horizon + 1
        return (self._from_start @ omega_start + self._from_cmd @ np.reshape(omega_cmd, 3 * n)).reshape(n, 3)

    def preview(self, omega_cmd: np.ndarray, omega_m: np.ndarray, alpha: float, beta: float,
                intercept: np.ndarray, y_des: np.ndarray) -> np.ndarray:
        """Preview (N, 3) of y_des(k+1..k+N), rad/s².

        ``omega_cmd`` is ω_cmd(k..k+N) (N+1, 3); ``omega_m`` is ω_m(k) (the controller's ω_m before its update);
        α, β and ε are this step's; ``y_des`` is the demand actually computed at k.
        """
        w = self.omega_hat(omega_cmd, omega_m)
        if self.propagate_flow_angles:
            alpha, beta = self._flow_angles(w, alpha, beta)
        y_hat = (np.asarray(omega_cmd) - w) @ self.k_m.T - self.aero.f(w, alpha, beta) - intercept
        return y_hat[1:] + (y_des - y_hat[0])

    def _flow_angles(self, w: np.ndarray, alpha: float, beta: float) -> tuple[np.ndarray, np.ndarray]:
        """α̂, β̂ over the horizon (N+1,) from the rigid body's small-angle kinematics driven by ω̂ (Heun)."""
        aero, h = self.aero, self.ts
        n = self.horizon + 1
        al, be = np.empty(n), np.empty(n)
        a, b = float(alpha), float(beta)
        wl = w.tolist()

        def rates(a, b, om):
            p, q, r = om
            sa, ca = math.sin(a), math.cos(a)
            return (q - b * (p * ca + r * sa) - aero.z_alpha * (a - aero.alpha0), p * sa - r * ca + aero.y_beta * b)

        for i in range(n):
            al[i], be[i] = a, b
            if i + 1 < n:
                da1, db1 = rates(a, b, wl[i])
                da2, db2 = rates(a + h * da1, b + h * db1, wl[i + 1])
                a, b = a + 0.5 * h * (da1 + da2), b + 0.5 * h * (db1 + db2)
        return al, be
