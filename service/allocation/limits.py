"""Saturation flags of a command against its position and rate limits."""
from __future__ import annotations

import numpy as np

from mpca.schemas.contract import Saturation

AT_LIMIT_RAD = 1e-6  # a value within this of a bound counts as on it (far below any limit's width)


_BITS = np.array([Saturation.POSITION_UPPER, Saturation.POSITION_LOWER, Saturation.RATE_UPPER, Saturation.RATE_LOWER],
                 dtype=np.uint8)


def saturation_flags(command: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                     rate: np.ndarray | None = None, rate_lower: np.ndarray | None = None,
                     rate_upper: np.ndarray | None = None) -> np.ndarray:
    """Per-surface flags: ``command`` on its position limits; ``rate`` (a rate-limited quantity: the command
    against its rate-limited box for static allocators, the predicted surface rate for MPCA) on its bounds.
    Returns a uint8 array of :class:`Saturation` bits, one per surface. (Every step of every allocator calls
    this: the checks are stacked into one comparison and one weighted sum.)"""
    margins = (command - upper, lower - command) if rate is None else \
        (command - upper, lower - command, rate - rate_upper, rate_lower - rate)
    hits = np.concatenate(margins) >= -AT_LIMIT_RAD
    return (_BITS[:len(margins)] @ hits.reshape(len(margins), -1)).astype(np.uint8)
