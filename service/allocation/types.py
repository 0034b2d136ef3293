"""What goes into an allocator and what comes out: demands, failures, results.

Every allocator (MOIC, MPCA, the static peers) takes a :class:`Demand` per step and returns an
:class:`AllocationResult`. Units: rad, rad/s, rad/s² throughout.
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum, IntFlag

import numpy as np


class FailureKind(IntEnum):
    """Surface failures of DESIGN.md §3 (paper §I, §IV.B)."""

    NONE = 0
    LOCKED = 1    # stuck at a position; modelled as limits shrunk to ±0.05 deg about it (paper §IV.B)
    LOSS = 2      # moves, but its column of G scales by (1 − fraction)
    FLOATING = 3  # no longer follows commands; its moment is a known disturbance


@dataclass(frozen=True)
class Failure:
    """A failure report for one surface (index in the vehicle's order)."""

    surface: int
    kind: FailureKind
    position_rad: float = 0.0      # LOCKED: where it is stuck
    loss_fraction: float = 0.0     # LOSS: 0 = healthy, 1 = no effectiveness left


class Saturation(IntFlag):
    """Per-surface saturation flags of a command."""

    NONE = 0
    POSITION_UPPER = 1
    POSITION_LOWER = 2
    RATE_UPPER = 4
    RATE_LOWER = 8


class SolveStatus(IntEnum):
    """Outcome of one allocation step."""

    SOLVED = 0
    INACCURATE = 1   # solver stopped at reduced accuracy; the command is usable
    MAX_ITER = 2     # iteration cap reached; the command is the last iterate, projected onto the limits
    TIME_LIMIT = 3   # time cap reached; as MAX_ITER
    FAILED = 4       # no usable solution; the previous command is held


USABLE = (SolveStatus.SOLVED, SolveStatus.INACCURATE)


@dataclass(frozen=True)
class Demand:
    """One step's request (DESIGN.md §5 demand bundle).

    ``y_des`` is the intercept-corrected angular-acceleration demand at step k (paper eq. 4), rad/s².
    ``effectiveness`` is G(θ_k) of the healthy vehicle (3, m), rad/s² per rad: failures reach the allocator
    separately, through :meth:`set_failure`, and it applies them itself.
    ``preview`` holds y_des(k+1) … y_des(k+n), n ≤ N (n, 3); without it the allocator holds the last demand.
    ``actuator_state`` is the measured [δ; δ̇] (2m,); without it the allocator uses its own model's prediction.
    """

    y_des: np.ndarray
    effectiveness: np.ndarray
    preview: np.ndarray | None = None
    actuator_state: np.ndarray | None = None
    sequence: int = 0


@dataclass(frozen=True)
class AllocationResult:
    """One step's answer.

    ``unallocated`` is y_des − G·δ̂ (rad/s²), with δ̂ the deflection the allocator expects its command to
    produce: the command itself for static allocators, the model's next position for MPCA (compared with
    the demand that position must meet, y_des(k+1)).
    """

    command_rad: np.ndarray
    unallocated: np.ndarray
    saturation: np.ndarray  # uint8 per surface, Saturation bits
    status: SolveStatus
    iterations: int
    method: str
    compute_time_s: float = 0.0
