"""Saturation flags of a command against its position and rate limits."""
from __future__ import annotations

import numpy as np

from mpca.schemas.contract import Saturation

AT_LIMIT_RAD = 1e-6  # a value within this of a bound counts as on it (far below any limit's width)


def saturation_flags(command: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                     rate: np.ndarray | None = None, rate_lower: np.ndarray | None = None,
                     rate_upper: np.ndarray | None = None) -> np.ndarray:
    """Per-surface flags: ``command`` on its position limits; ``rate`` (a rate-limited quantity: the command
    against its rate-limited box for static allocators, the predicted surface rate for MPCA) on its bounds.
    Returns a uint8 array of :class:`Saturation` bits, one per surface."""
    flags = (command >= upper - AT_LIMIT_RAD) * np.uint8(Saturation.POSITION_UPPER)
    flags |= (command <= lower + AT_LIMIT_RAD) * np.uint8(Saturation.POSITION_LOWER)
    if rate is not None:
        flags |= (rate >= rate_upper - AT_LIMIT_RAD) * np.uint8(Saturation.RATE_UPPER)
        flags |= (rate <= rate_lower + AT_LIMIT_RAD) * np.uint8(Saturation.RATE_LOWER)
    return flags.astype(np.uint8)
