"""Weighted pseudo-inverse allocation, PX4-style, with clipping and redistribution: a static peer of MOIC.

Per step, with δ_p the preferred deflections (as MOIC's) and the rate-limited box of paper §II
(``static.rate_limited_box``):

.. math::

    δ = δ_p + W_u^{-1} (W_v G W_u^{-1})^+ W_v (y_{des} − G δ_p)

the minimiser of ‖W_u(δ − δ_p)‖ among the minimisers of ‖W_v(Gδ − y_des)‖ (for G of full row rank: the
weighted least-norm δ with Gδ = y_des exactly, and W_v has no effect), then clipped into the box. This is the
allocation of eq. 3 with the linear effectiveness of eq. 4 and no optimisation over the limits: what PX4's
``ControlAllocationPseudoInverse`` does about its trim.

Redistribution (``PinvSettings.redistribute``, the redistributed pseudo-inverse of the allocation literature):
a surface the solution drives out of its box is fixed at the limit it crossed, and the rest are re-solved for
what remains of the demand, y_des − G_fixed δ_fixed; repeated while surfaces leave their boxes, up to
``redistribution_passes`` times, then clipped. One surface is fixed per pass, the one furthest out relative to
its box's half-width: fixing every surface that the first solution left saturated (the textbook variant) also
fixes surfaces that were out only because a locked one had not yet been given up, and we measured that to make
the command chatter between two states step after step with the right tail locked (the rate box moves with the
command). Each pass fixes one more surface, so m − 1 passes always end it.

:class:`StaticAllocator` is the shell both static peers (this module and ``wls.py``) share with MOIC's
interface: failures through ``effectiveness.apply_failures``, the rate-limited box from the previous command,
the saturation flags.
"""
from __future__ import annotations

import numpy as np

from .limits import AT_LIMIT_RAD
from .static import StaticAllocator
from .settings import PinvSettings
from mpca.schemas.contract import SAMPLE_PERIOD_S, SolveStatus


def diagonal_weights(values, size: int, name: str) -> np.ndarray:
    """A weight tuple as a vector of ``size`` (``()`` = ones); ValueError for a wrong length or a weight ≤ 0."""
    w = np.ones(size) if len(values) == 0 else np.asarray(values, dtype=float)
    if w.shape != (size,) or not np.all(np.isfinite(w)) or np.any(w <= 0):
        raise ValueError(f"{name}: expected {size} positive weights (or none), got {values!r}")
    return w


def weighted_pinv(g: np.ndarray, y: np.ndarray, preferred: np.ndarray, w_v: np.ndarray,
                  w_u: np.ndarray) -> np.ndarray:
    """δ = δ_p + W_u⁻¹(W_v G W_u⁻¹)⁺W_v(y − Gδ_p), W_v and W_u given by their diagonals."""
    scaled = (w_v[:, None] * g) / w_u[None, :]
    return preferred + np.linalg.pinv(scaled) @ (w_v * (y - g @ preferred)) / w_u


def redistributed_pinv(g: np.ndarray, y: np.ndarray, preferred: np.ndarray, lower: np.ndarray,
                       upper: np.ndarray, w_v: np.ndarray, w_u: np.ndarray, passes: int) -> tuple[np.ndarray, int]:
    """(δ in [lower, upper], number of pseudo-inverse solves): solve, fix the surface furthest out of its box at
    that limit, re-solve the rest (at most ``passes`` times), clip."""
    delta = np.clip(preferred, lower, upper)
    free = np.ones(g.shape[1], dtype=bool)
    half_width = np.maximum(0.5 * (upper - lower), AT_LIMIT_RAD)
    solves = 0
    while True:
        rest = y - g[:, ~free] @ delta[~free]
        raw = np.clip(preferred, lower, upper)
        raw[free] = weighted_pinv(g[:, free], rest, preferred[free], w_v, w_u[free])
        solves += 1
        excess = np.where(free, np.maximum(raw - upper, lower - raw), 0.0) / half_width
        worst = int(np.argmax(excess))
        if excess[worst] <= AT_LIMIT_RAD / half_width[worst] or solves > passes or free.sum() == 1:
            delta[free] = np.clip(raw[free], lower[free], upper[free])
            return delta, solves
        delta[worst] = upper[worst] if raw[worst] > upper[worst] else lower[worst]
        free[worst] = False


class WeightedStatic(StaticAllocator):
    """A static allocator with diagonal output and input weights W_v, W_u from its settings (pinv, WLS)."""

    def __init__(self, vehicle, settings, dt_s: float = SAMPLE_PERIOD_S):
        super().__init__(vehicle, dt_s)
        self.settings = settings
        self.w_v = diagonal_weights(settings.output_weights, 3, "output_weights")
        self.w_u = diagonal_weights(settings.input_weights, vehicle.m, "input_weights")


class PseudoInverse(WeightedStatic):
    """Weighted pseudo-inverse with clipping, and by default redistribution (module docstring)."""

    method = "pinv"

    def __init__(self, vehicle, settings: PinvSettings = PinvSettings(), dt_s: float = SAMPLE_PERIOD_S):
        super().__init__(vehicle, settings, dt_s)
        if settings.redistribution_passes < 0:
            raise ValueError(f"redistribution_passes {settings.redistribution_passes}: must be ≥ 0")

    def _allocate(self, g, y, preferred, box_lower, box_upper):
        passes = self.settings.redistribution_passes if self.settings.redistribute else 0
        delta, solves = redistributed_pinv(g, y, preferred, box_lower, box_upper, self.w_v, self.w_u, passes)
        return delta, SolveStatus.SOLVED, solves
