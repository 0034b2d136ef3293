"""Rigid-body rotational dynamics and flow-angle kinematics, fixed-step RK4 (paper eq. 1, §IV; docs/design.md §3).

State s = [p, q, r, α, β] (rad/s, rad). With g = I⁻¹ G_δ(δ) the control acceleration from the truth aero::

    ω̇ = I⁻¹ (G_wb(ω, α, β) − ω × Iω) + g                         (eq. 1: f(ω, θ) + g(δ, θ))
    α̇ = q − β (p cos α + r sin α) − Z_α (α − α_0)                  Z_α = q̄ S CL_α / (m V)
    β̇ = p sin α − r cos α + Y_β β                                  Y_β = q̄ S CY_β / (m V)

Small-angle kinematics (tan β ≈ β, cos β ≈ 1) at constant V and q̄ (the flight condition). Lift at trim balances
gravity, so only the perturbation lift CL_α (α − α_0) enters; gravity's lateral component is left out (wings-level
segment) and the surfaces make moments only, no forces. The derivative is written with plain floats (the step path
calls it 4 times per RK4 substep); it uses the same coefficients as :meth:`TruthAero.f`, checked by a test.
"""
from __future__ import annotations

import math

import numpy as np

from mpca.sim_client.aero import TruthAero


class RigidBody:
    """Eq. 1 plus α, β kinematics for one vehicle; pure (no state kept)."""

    def __init__(self, aero: TruthAero):
        self.inertia = aero.inertia.tolist()
        self.inertia_inv = aero.inertia_inv.tolist()
        self.base = aero.base_derivatives.tolist()
        self.trim = aero.trim_moment.tolist()
        self.alpha0 = aero.alpha0
        self.z_alpha = aero.z_alpha
        self.y_beta = aero.y_beta

    def derivative(self, s, g) -> tuple[float, float, float, float, float]:
        """ds/dt at state s (5 floats) with control acceleration g (3 floats, rad/s²)."""
        p, q, r, a, b = s
        da = a - self.alpha0
        (i00, i01, i02), (i10, i11, i12), (i20, i21, i22) = self.inertia
        hx, hy, hz = i00 * p + i01 * q + i02 * r, i10 * p + i11 * q + i12 * r, i20 * p + i21 * q + i22 * r
        mom = []
        for row, trim, gyro in zip(self.base, self.trim, (q * hz - r * hy, r * hx - p * hz, p * hy - q * hx)):
            mom.append(row[0] * p + row[1] * q + row[2] * r + row[3] * da + row[4] * b + trim - gyro)
        (j00, j01, j02), (j10, j11, j12), (j20, j21, j22) = self.inertia_inv
        L, M, N = mom
        sa, ca = math.sin(a), math.cos(a)
        return (j00 * L + j01 * M + j02 * N + g[0],
                j10 * L + j11 * M + j12 * N + g[1],
                j20 * L + j21 * M + j22 * N + g[2],
                q - b * (p * ca + r * sa) - self.z_alpha * da,
                p * sa - r * ca + self.y_beta * b)

    def rk4(self, s, h: float, g0, g_half, g1) -> tuple[float, ...]:
        """One classical RK4 step of length h; g at t, t + h/2 and t + h (the actuator trajectory's samples)."""
        d = self.derivative
        k1 = d(s, g0)
        k2 = d([x + 0.5 * h * k for x, k in zip(s, k1)], g_half)
        k3 = d([x + 0.5 * h * k for x, k in zip(s, k2)], g_half)
        k4 = d([x + h * k for x, k in zip(s, k3)], g1)
        return tuple(x + h / 6.0 * (a + 2.0 * b + 2.0 * c + e) for x, a, b, c, e in zip(s, k1, k2, k3, k4))

    def step(self, s, dt: float, g_samples: np.ndarray) -> tuple[float, ...]:
        """Advance dt with n RK4 substeps; ``g_samples`` (2n + 1, 3) holds g at t + j·dt/(2n), j = 0..2n."""
        n = (len(g_samples) - 1) // 2
        h = dt / n
        gs = g_samples.tolist() if isinstance(g_samples, np.ndarray) else g_samples
        s = tuple(float(x) for x in s)
        for j in range(n):
            s = self.rk4(s, h, gs[2 * j], gs[2 * j + 1], gs[2 * j + 2])
        return s
