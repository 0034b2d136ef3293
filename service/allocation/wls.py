"""Weighted least-squares allocation by the active-set method (Härkegård 2002; QCAT's wls_alloc, Paparazzi's
wls_alloc.c): a static peer of MOIC.

Per step, over the rate-limited box of paper §II (``static.rate_limited_box``), with δ_p the preferred deflections
(as MOIC's):

.. math::

    \\min_δ \\; \\|W_v(Gδ − y_{des})\\|^2 + γ\\|W_u(δ − δ_p)\\|^2
    = \\|Aδ − b\\|^2,\\quad A = \\begin{pmatrix} W_v G \\\\ \\sqrt{γ} W_u \\end{pmatrix},
    \\; b = \\begin{pmatrix} W_v y_{des} \\\\ \\sqrt{γ} W_u δ_p \\end{pmatrix}

the least-squares form of eq. 5 (2-norms for MOIC's 1-norms, γ for its λ). Strictly convex (γ > 0, W_u > 0),
so the minimiser is unique.

Active-set iteration (primal, feasible throughout): the working set W holds the surfaces fixed at a bound
(−1 lower, +1 upper); each iteration solves the least-squares problem in the free surfaces, p = argmin
‖A_F p_F − (b − Aδ)‖. If δ + p is inside the box it is taken and the multipliers λ_j = −W_j (Aᵀ(Aδ − b))_j of the
fixed surfaces are checked: all ≥ 0 is optimal, else the most negative is freed. Otherwise the largest step
α < 1 along p that stays feasible is taken and the surface that blocks it joins W. Capped at ``max_iterations``
(status MAX_ITER, the feasible iterate is the command). Warm start (``WLSSettings.warm_start``): the previous
step's working set, its fixed surfaces put on their (new) bounds and the free ones at the previous command,
clipped into the new box: consecutive steps usually share their active set, and then one iteration suffices.
"""
from __future__ import annotations

import numpy as np

from .pinv import WeightedStatic
from .settings import WLSSettings
from mpca.schemas.contract import SAMPLE_PERIOD_S, SolveStatus


def wls_active_set(A: np.ndarray, b: np.ndarray, lower: np.ndarray, upper: np.ndarray, start: np.ndarray,
                   working: np.ndarray, max_iterations: int, tolerance: float = 1e-10
                   ) -> tuple[np.ndarray, np.ndarray, int, bool]:
    """``min ‖Aδ − b‖² s.t. lower ≤ δ ≤ upper`` from the feasible ``start`` and ``working`` set (int, −1/0/+1;
    entries ≠ 0 put δ on that bound). Returns (δ, working set, iterations, optimal)."""
    working = np.asarray(working, dtype=int).copy()
    delta = np.clip(np.asarray(start, dtype=float), lower, upper)
    delta = np.where(working < 0, lower, np.where(working > 0, upper, delta))
    working[lower == upper] = np.where(working[lower == upper] == 0, -1, working[lower == upper])
    for iteration in range(1, max_iterations + 1):
        free = working == 0
        p = np.zeros_like(delta)
        if free.any():
            p[free] = np.linalg.lstsq(A[:, free], b - A @ delta, rcond=None)[0]
        target = delta + p
        if np.all(target[free] >= lower[free] - tolerance) and np.all(target[free] <= upper[free] + tolerance):
            delta = np.clip(target, lower, upper)
            gradient = A.T @ (A @ delta - b)
            fixed = (working != 0) & (lower < upper)            # a zero-width box never frees its surface
            multipliers = np.where(fixed, -working * gradient, np.inf)
            j = int(np.argmin(multipliers))
            if multipliers[j] >= -tolerance * max(1.0, np.abs(gradient).max()):
                return delta, working, iteration, True
            working[j] = 0
            continue
        # the largest feasible step along p; the first surface to reach its bound joins the working set
        with np.errstate(divide="ignore", invalid="ignore"):
            to_bound = np.where(p > 0, (upper - delta) / p, np.where(p < 0, (lower - delta) / p, np.inf))
        to_bound[~free] = np.inf
        j = int(np.argmin(to_bound))
        alpha = min(max(to_bound[j], 0.0), 1.0)
        delta = np.clip(delta + alpha * p, lower, upper)
        working[j] = 1 if p[j] > 0 else -1
        delta[j] = upper[j] if p[j] > 0 else lower[j]
    return delta, working, max_iterations, False


class WLS(WeightedStatic):
    """Active-set weighted least squares (module docstring), warm-started from the previous working set."""

    method = "wls"

    def __init__(self, vehicle, settings: WLSSettings = WLSSettings(), dt_s: float = SAMPLE_PERIOD_S):
        super().__init__(vehicle, settings, dt_s)
        if not settings.gamma > 0:
            raise ValueError(f"gamma {settings.gamma}: must be > 0 (the problem must stay strictly convex)")
        if settings.max_iterations < 1:
            raise ValueError(f"max_iterations {settings.max_iterations}: must be ≥ 1")
        self.working = np.zeros(vehicle.m, dtype=int)

    def reset(self, command: np.ndarray | None = None) -> None:
        """Forget the past, the working set included."""
        super().reset(command)
        self.working = np.zeros(self.vehicle.m, dtype=int)

    def _allocate(self, g, y, preferred, box_lower, box_upper):
        s, root = self.settings, np.sqrt(self.settings.gamma)
        A = np.vstack([self.w_v[:, None] * g, root * np.diag(self.w_u)])
        b = np.concatenate([self.w_v * y, root * self.w_u * preferred])
        if s.warm_start:
            start, working = self.previous_command, self.working
        else:
            start, working = preferred, np.zeros(self.vehicle.m, dtype=int)
        delta, self.working, iterations, optimal = wls_active_set(A, b, box_lower, box_upper, start, working,
                                                                  s.max_iterations, s.tolerance)
        return delta, SolveStatus.SOLVED if optimal else SolveStatus.MAX_ITER, iterations
