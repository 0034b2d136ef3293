"""Control effectiveness and position limits with failures applied (docs/design.md §3, paper §IV.B).

The demand carries G(θ_k) of the healthy vehicle (eq. 3); the allocator applies what it knows of failures:

- LOCKED at δ_L: the paper's own model, limits shrunk to δ_L ± 0.05 deg. The column of G stays: the stuck
  surface still makes moment G_j δ_L, and since δ_j is held there the allocator counts it in.
- LOSS by a fraction f: the column of G scales by (1 − f); the surface moves as before.
- FLOATING: the surface no longer follows commands. It is treated as locked where it is now (its measured or
  estimated position, re-read every step), so its moment G_j δ_j enters as a known disturbance.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mpca.schemas.contract import LOCK_HALF_BAND_RAD, Failure, FailureKind


@dataclass(frozen=True)
class FailureSet:
    """The failures in force, one per surface at most; immutable so it can be compared and cached."""

    failures: tuple[Failure, ...] = ()

    def with_failure(self, failure: Failure) -> "FailureSet":
        """Replace the surface's entry; ``FailureKind.NONE`` clears it."""
        kept = tuple(f for f in self.failures if f.surface != failure.surface)
        if failure.kind == FailureKind.NONE:
            return FailureSet(kept)
        return FailureSet(tuple(sorted(kept + (failure,), key=lambda f: f.surface)))

    @property
    def mask(self) -> int:
        """Bit j set when surface j has failed."""
        return sum(1 << f.surface for f in self.failures)


def apply_failures(effectiveness: np.ndarray, lower_rad: np.ndarray, upper_rad: np.ndarray,
                   failures: FailureSet, position_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(G, lower, upper) as the allocator must use them under ``failures``.

    ``position_rad`` is the present deflection (measured or estimated), used for FLOATING surfaces.
    Returns new arrays; the inputs are not modified.
    """
    g = np.array(effectiveness, dtype=float)
    lower = np.array(lower_rad, dtype=float)
    upper = np.array(upper_rad, dtype=float)
    for f in failures.failures:
        j = f.surface
        if f.kind == FailureKind.LOSS:
            g[:, j] *= 1.0 - f.loss_fraction
            continue
        centre = f.position_rad if f.kind == FailureKind.LOCKED else float(position_rad[j])
        centre = min(max(centre, lower_rad[j]), upper_rad[j])
        lower[j] = max(centre - LOCK_HALF_BAND_RAD, lower_rad[j])   # a band at a limit stays inside it
        upper[j] = min(centre + LOCK_HALF_BAND_RAD, upper_rad[j])
    return g, lower, upper


def validate_failure(failure: Failure, m: int) -> None:
    """Raise ValueError for a failure that names no surface of this vehicle or carries impossible values."""
    if not 0 <= failure.surface < m:
        raise ValueError(f"failure for surface {failure.surface}: the vehicle has surfaces 0..{m - 1}")
    if not math.isfinite(failure.position_rad):
        raise ValueError(f"failure position {failure.position_rad!r} rad is not finite")
    if not (math.isfinite(failure.loss_fraction) and 0.0 <= failure.loss_fraction <= 1.0):
        raise ValueError(f"loss fraction {failure.loss_fraction!r} outside [0, 1]")


MIN_AXIS_AUTHORITY = 1e-6  # rad/s² per rad: an axis with less authority than this is left unscaled


def axis_scale(effectiveness: np.ndarray) -> np.ndarray:
    """1/‖G_i‖ per axis i (rad per rad/s²): divides an acceleration by the axis's control authority.

    The QPs weigh output errors after this scaling, so a weight is "per radian of coordinated deflection",
    the same on every axis and at every dynamic pressure, and the problems stay well conditioned (roll
    authority is about four times pitch authority here: unscaled, the weights' ratio grows by its square)."""
    norms = np.linalg.norm(effectiveness, axis=1)
    return np.where(norms > MIN_AXIS_AUTHORITY, 1.0 / np.maximum(norms, MIN_AXIS_AUTHORITY), 1.0)
