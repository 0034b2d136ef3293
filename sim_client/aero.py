"""Truth aerodynamics and the on-line identification stand-in (paper eq. 1-4, §II; docs/design.md §3).

Moments about the body axes, N·m, at the vehicle's flight condition (q̄, V held; S, b, c̄ from the vehicle):

Base (wing-body) moment G_wb (eq. 1), linear in the state, about trim::

    L = q̄Sb (Cl_β β + Cl_p p b/2V + Cl_r r b/2V)                 + L_0
    M = q̄Sc̄ (Cm_α (α − α_0) + Cm_q q c̄/2V)                        + M_0
    N = q̄Sb (Cn_β β + Cn_p p b/2V + Cn_r r b/2V)                 + N_0

α_0 is the flight condition's α. The trim moment [L_0 M_0 N_0] = −G_δ(δ_p) (healthy) makes the vehicle trimmed
(zero moment) at ω = 0, α = α_0, β = 0 with every surface at its preferred deflection δ_p; manoeuvres and failures
are then trimmed by whatever the allocator finds.

Surface moment G_δ (eq. 1), nonlinear in the truth (what the linear model misses), per surface i::

    [L M N]_δ = q̄S Σ_i s_i ( [b Cl_δi; c̄ Cm_δi; b Cn_δi] · δ_f tanh(δ_i/δ_f) + [0; c̄ Cm_δδi δ_i²; 0] )

δ_f = ``[truth] deflection_falloff_deg``, Cm_δδ = ``cm_quadratic_per_rad2``, s_i = 1 − loss fraction (LOSS
failures; 1 when healthy). At δ = 0 its Jacobian is exactly the vehicle's linear ``effectiveness()``.

Identification (eq. 3-4): at θ_k and the measured δ_k the simulator hands the allocator the HEALTHY Jacobian
G = I⁻¹ ∂G_δ/∂δ |_(δ_k, s=1) (failures reach the allocator separately and it applies them itself) and the intercept
ε = g_true(δ_k) − G_true δ_k, with G_true the Jacobian with failures applied (LOSS columns scaled by s_i;
LOCKED and FLOATING columns unchanged: those surfaces still make moment). Then G_true δ + ε is the true control
acceleration to first order about δ_k, and exactly at δ_k.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpca.schemas.contract import Failure, FailureKind
from mpca.schemas.vehicle import Vehicle


@dataclass(frozen=True)
class Identification:
    """What the on-line identification reports at one step (eq. 3): rad/s² per rad and rad/s²."""

    effectiveness: np.ndarray  # G (3, m), healthy
    intercept: np.ndarray      # ε (3,), with failures
    control_accel: np.ndarray  # g_true(δ_k) = I⁻¹ G_δ(δ_k) (3,), with failures


def effectiveness_scale(failures: dict[int, Failure] | list[Failure], m: int) -> np.ndarray:
    """Per-surface moment scale s (m,): 1 − loss_fraction for LOSS failures, 1 otherwise."""
    scale = np.ones(m)
    for f in (failures.values() if isinstance(failures, dict) else failures):
        if f.kind == FailureKind.LOSS:
            scale[f.surface] = 1.0 - float(f.loss_fraction)
    return scale


class TruthAero:
    """The simulator's aerodynamic database for one vehicle at its flight condition (pure, deterministic)."""

    def __init__(self, vehicle: Vehicle):
        v, a = vehicle, vehicle.aero
        self.m = v.m
        self.inertia = np.array(v.inertia_kg_m2, dtype=float)
        self.inertia_inv = np.linalg.inv(self.inertia)
        self.alpha0 = float(v.alpha_rad)
        qs = v.dynamic_pressure_pa * v.area_m2
        b, c, V = v.span_m, v.chord_m, v.speed_m_s
        bv, cv = b / (2.0 * V), c / (2.0 * V)
        # Base moment derivatives (3, 5) over s = [p, q, r, α − α_0, β], N·m per unit.
        self.base_derivatives = np.array([
            [qs * b * a["cl_p"] * bv, 0.0, qs * b * a["cl_r"] * bv, 0.0, qs * b * a["cl_beta"]],
            [0.0, qs * c * a["cm_q"] * cv, 0.0, qs * c * a["cm_alpha"], 0.0],
            [qs * b * a["cn_p"] * bv, 0.0, qs * b * a["cn_r"] * bv, 0.0, qs * b * a["cn_beta"]],
        ])
        self.falloff = float(v.deflection_falloff_rad)
        self.moment_derivatives = v.moment_derivatives()  # (3, m) q̄S[b Cl; c̄ Cm; b Cn]
        self.pitch_quadratic = qs * c * np.array([s.cm_quadratic_per_rad2 for s in v.surfaces])  # (m,)
        # Same maps in acceleration units (I⁻¹ applied), for the step path.
        self._accel_lin = self.inertia_inv @ self.moment_derivatives          # (3, m)
        self._accel_pitch_col = self.inertia_inv[:, 1].copy()                 # I⁻¹ e_M
        self.preferred = v.preferred_rad
        self.trim_moment = -self.truth_moment(self.preferred)                  # [L0 M0 N0]
        # Flow-angle kinematics (perturbation lift and side force over m V, 1/s).
        self.z_alpha = qs * a["cl_alpha_lift"] / (v.mass_kg * V)
        self.y_beta = qs * a["cy_beta"] / (v.mass_kg * V)

    # ---- surfaces (G_δ) ------------------------------------------------------------------------------------
    def _deflection_terms(self, delta, scale: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """(the saturating linear term f·tanh(δ/f), the pitch-quadratic term), each scaled by LOSS factors."""
        delta = np.asarray(delta, dtype=float)
        lin = self.falloff * np.tanh(delta / self.falloff)
        quad = self.pitch_quadratic * delta * delta
        if scale is not None:
            lin, quad = lin * scale, quad * scale
        return lin, quad

    def truth_moment(self, delta: np.ndarray, scale: np.ndarray | None = None) -> np.ndarray:
        """G_δ(δ) in N·m, (..., 3) for δ of shape (..., m); ``scale`` = per-surface LOSS factor s (m,)."""
        lin, quad = self._deflection_terms(delta, scale)
        out = lin @ self.moment_derivatives.T
        out[..., 1] += quad.sum(axis=-1)
        return out

    def truth_moment_jacobian(self, delta: np.ndarray, scale: np.ndarray | None = None) -> np.ndarray:
        """∂G_δ/∂δ at δ (m,), N·m per rad, (3, m)."""
        delta = np.asarray(delta, dtype=float)
        sech2 = 1.0 / np.cosh(delta / self.falloff) ** 2
        jac = self.moment_derivatives * sech2
        jac[1] += 2.0 * self.pitch_quadratic * delta
        return jac if scale is None else jac * scale

    def control_accel(self, delta: np.ndarray, scale: np.ndarray | None = None) -> np.ndarray:
        """g(δ) = I⁻¹ G_δ(δ) in rad/s² (eq. 1), (..., 3) for δ of shape (..., m)."""
        lin, quad = self._deflection_terms(delta, scale)
        return lin @ self._accel_lin.T + quad.sum(axis=-1)[..., None] * self._accel_pitch_col

    def control_accel_jacobian(self, delta: np.ndarray, scale: np.ndarray | None = None) -> np.ndarray:
        """∂g/∂δ = I⁻¹ ∂G_δ/∂δ at δ (m,), rad/s² per rad, (3, m)."""
        delta = np.asarray(delta, dtype=float)
        sech2 = 1.0 / np.cosh(delta / self.falloff) ** 2
        jac = self._accel_lin * sech2 + np.outer(self._accel_pitch_col, 2.0 * self.pitch_quadratic * delta)
        return jac if scale is None else jac * scale

    def identify(self, delta: np.ndarray, scale: np.ndarray | None = None) -> Identification:
        """On-line identification at δ_k (eq. 3): healthy G, and ε = g_true(δ_k) − G_true δ_k with failures."""
        delta = np.asarray(delta, dtype=float)
        g_healthy = self.control_accel_jacobian(delta)
        g_true = g_healthy if scale is None else g_healthy * scale
        accel = self.control_accel(delta, scale)
        return Identification(effectiveness=g_healthy, intercept=accel - g_true @ delta, control_accel=accel)

    # ---- base aerodynamics and rotational dynamics (f) ---------------------------------------------------------
    def base_moment(self, omega: np.ndarray, alpha: float | np.ndarray, beta: float | np.ndarray) -> np.ndarray:
        """G_wb(ω, θ) in N·m (eq. 1), (..., 3) for ω of shape (..., 3) and α, β broadcastable to (...)."""
        omega = np.asarray(omega, dtype=float)
        da = np.asarray(alpha, dtype=float)[..., None] - self.alpha0
        beta = np.asarray(beta, dtype=float)[..., None]
        d = self.base_derivatives
        return omega @ d[:, :3].T + da * d[:, 3] + beta * d[:, 4] + self.trim_moment

    def f(self, omega: np.ndarray, alpha: float | np.ndarray, beta: float | np.ndarray) -> np.ndarray:
        """f(ω, θ) = I⁻¹ [G_wb(ω, θ) − ω × Iω] in rad/s² (eq. 1), (..., 3) for ω of shape (..., 3)."""
        omega = np.asarray(omega, dtype=float)
        h = omega @ self.inertia.T
        p, q, r = omega[..., 0], omega[..., 1], omega[..., 2]
        gyro = np.stack([q * h[..., 2] - r * h[..., 1], r * h[..., 0] - p * h[..., 2], p * h[..., 1] - q * h[..., 0]],
                        axis=-1)  # ω × Iω (np.cross is slow on tiny arrays)
        return (self.base_moment(omega, alpha, beta) - gyro) @ self.inertia_inv.T
