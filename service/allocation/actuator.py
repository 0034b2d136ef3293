"""Actuator model of the allocator (paper §III.A, eq. 6-7, and the stacked prediction of eq. 10).

Each surface is a second-order system ``δ̈ = ωn²(δ_cmd − δ) − 2ζωn δ̇``. For m surfaces the state is
``x = [δ; δ̇]`` (2m), the input ``u = δ_cmd`` (m), and::

    ẋ = A_act x + B_act u,   δ = C_act x                                   (eq. 6)
    x_{k+1} = A x_k + B u_k,  y_k = G(θ_k) C_act x_k                        (eq. 7)

(A, B) is the exact zero-order-hold discretisation at T_s, computed with ``scipy.linalg.expm``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from mpca.schemas.contract import SAMPLE_PERIOD_S

DEFAULT_DT_S = SAMPLE_PERIOD_S


def continuous_model(zeta: np.ndarray, omega_n_rad_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A_act, B_act, C_act) of eq. 6 for surfaces with damping ``zeta`` and natural frequency ``omega_n``."""
    zeta = np.asarray(zeta, dtype=float)
    wn = np.asarray(omega_n_rad_s, dtype=float)
    m = wn.size
    eye, zero = np.eye(m), np.zeros((m, m))
    a_act = np.block([[zero, eye], [-np.diag(wn**2), -np.diag(2.0 * zeta * wn)]])
    b_act = np.vstack([zero, np.diag(wn**2)])
    c_act = np.hstack([eye, zero])
    return a_act, b_act, c_act


def zoh_discretise(a_act: np.ndarray, b_act: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH discretisation (eq. 7): expm([[A, B], [0, 0]]·T_s) = [[A_d, B_d], [0, I]]."""
    n, m = b_act.shape
    block = np.zeros((n + m, n + m))
    block[:n, :n] = a_act
    block[:n, n:] = b_act
    phi = expm(block * dt_s)
    return phi[:n, :n], phi[:n, n:]


def prediction_matrices(a: np.ndarray, b: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Stacked prediction of eq. 10: ``X = Phi x_0 + Gamma U`` over i = 1..N.

    Ordered forward in time (the paper stacks x_{k+N} first): X = [x_1; …; x_N], U = [u_0; …; u_{N−1}],
    Phi = [A; A²; …; A^N], Gamma[i, j] = A^{i−j} B for j ≤ i (block lower triangular).
    """
    n, m = b.shape
    phi = np.zeros((horizon * n, n))
    gamma = np.zeros((horizon * n, horizon * m))
    power = np.eye(n)
    powers = []
    for i in range(horizon):
        powers.append(power)          # A^i
        power = a @ power
        phi[i * n:(i + 1) * n] = power  # A^{i+1}
    for i in range(horizon):
        for j in range(i + 1):
            gamma[i * n:(i + 1) * n, j * m:(j + 1) * m] = powers[i - j] @ b
    return phi, gamma


@dataclass(frozen=True)
class ActuatorModel:
    """Discrete actuator model of eq. 7 with its limits.

    ``x_lower``/``x_upper`` are the state limits (positions, then rates ±rate_max); ``u_lower``/``u_upper`` the
    command limits (the position limits).
    """

    a: np.ndarray                 # (2m, 2m) discrete state matrix (eq. 7)
    b: np.ndarray                 # (2m, m) discrete input matrix
    c_act: np.ndarray             # (m, 2m) position output: δ = C_act x
    dt_s: float                   # T_s of the discretisation
    u_lower: np.ndarray           # command (position) limits, rad
    u_upper: np.ndarray
    rate_max_rad_s: np.ndarray    # rate limits, rad/s

    @property
    def m(self) -> int:
        """Number of surfaces."""
        return self.b.shape[1]

    @property
    def x_lower(self) -> np.ndarray:
        return np.concatenate([self.u_lower, -self.rate_max_rad_s])

    @property
    def x_upper(self) -> np.ndarray:
        return np.concatenate([self.u_upper, self.rate_max_rad_s])

    @classmethod
    def from_vehicle(cls, vehicle, dt_s: float = DEFAULT_DT_S) -> "ActuatorModel":
        a_act, b_act, c_act = continuous_model(vehicle.zeta, vehicle.omega_n_rad_s)
        a, b = zoh_discretise(a_act, b_act, dt_s)
        return cls(a=a, b=b, c_act=c_act, dt_s=dt_s, u_lower=vehicle.lower_rad, u_upper=vehicle.upper_rad,
                   rate_max_rad_s=vehicle.rate_max_rad_s)

    def predict(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """One step of eq. 7: x_{k+1} = A x_k + B u_k."""
        return self.a @ x + self.b @ u
