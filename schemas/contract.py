"""The contract at the bottom of the project: what an allocator takes and returns, and the wire's fixed sizes.

Every other layer imports this module and nothing here imports the project (``docs/design.md`` §2 lists the
layers; ``tests/test_layers.py`` checks them). It holds:

- the timing and sizes fixed by the paper and the wire: :data:`SAMPLE_PERIOD_S` (T_s), :data:`HORIZON_STEPS` (N),
  :data:`MAX_SURFACES`, :data:`MAX_PREVIEW_STEPS`, :data:`AXES`, :data:`LOCK_HALF_BAND_RAD`;
- the domain types: :class:`Demand`, :class:`Failure`, :class:`AllocationResult` and their enums and flags;
- the enums the wire carries (:class:`Method`, :class:`RejectCause`, :class:`StatusFlags`), mirrored by the
  MAVLink dialect ``schemas/mpca.xml`` (``tests/test_wire_schema.py`` checks they agree).

Units: rad, rad/s, rad/s², s throughout.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum, IntFlag

import numpy as np

SAMPLE_PERIOD_S = 0.02    # T_s of the paper (§IV): one allocation step, and the step's time budget
HORIZON_STEPS = 10        # N of the paper (§IV): MPCA's horizon and the longest preview a demand carries
MAX_SURFACES = 8          # the wire's arrays hold at most 8 surfaces
MAX_PREVIEW_STEPS = 10    # the demand message carries y_des(k+1..k+10) at most
AXES = 3                  # roll, pitch, yaw
LOCK_HALF_BAND_RAD = math.radians(0.05)  # paper §IV.B: a locked surface's limits shrink to ±0.05 deg about it


class FailureKind(IntEnum):
    """Surface failures (paper §I, §IV.B; ``docs/design.md`` §3); mirrors MPCA_FAILURE_KIND."""

    NONE = 0
    LOCKED = 1    # stuck at a position; modelled as limits shrunk to ±LOCK_HALF_BAND_RAD about it (paper §IV.B)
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


class Method(IntEnum):
    """What produced a command; mirrors MPCA_METHOD. ``AllocationResult.method`` is its lower-case name."""

    MPCA = 1
    MOIC = 2
    HOLD = 3
    PINV = 4
    WLS = 5

    @classmethod
    def from_name(cls, name: str) -> "Method":
        """``"mpca"``, ``"moic"``, ``"hold"``, ``"pinv"`` or ``"wls"`` to the enum; ValueError otherwise."""
        try:
            return cls[name.upper()]
        except KeyError:
            raise ValueError(f"unknown method {name!r}; expected one of {[m.name.lower() for m in cls]}") from None

    @property
    def label(self) -> str:
        """The lower-case name used in results, JSON and the command line."""
        return self.name.lower()


class RejectCause(IntEnum):
    """Why an input is rejected (index of the status's rejected_by_cause); mirrors MPCA_REJECT_CAUSE."""

    BAD_CRC = 0
    UNKNOWN_ID = 1
    NOT_FINITE = 2
    BAD_DIMENSION = 3
    SEQUENCE_BACKWARDS = 4
    UNKNOWN_SURFACE = 5
    INCOMPLETE = 6
    OTHER = 7
    RUN_BUSY = 8   # another run's demand or failure report while one run is active on the vehicle id


WIRE_REJECT_CAUSES = 12   # slots on the wire: rejected_by_cause[8] and its extension rejected_more_causes[4]


class StatusFlags(IntFlag):
    """Flags of a surface-commands message; mirrors MPCA_STATUS_FLAGS."""

    NONE = 0
    FALLBACK = 1
    DEADLINE_MISS = 2
    STALE = 4
    SOLVER_INACCURATE = 8
    SATURATED = 16
    INPUT_REJECTED = 32
    FAILURE_ACTIVE = 64
    FAILURE_UNCONFIRMED = 128   # the demand reports a failure not in force: not allocated, not to be used


@dataclass(frozen=True)
class Demand:
    """One step's request (the demand bundle of ``docs/design.md`` §5).

    ``y_des`` is the intercept-corrected angular-acceleration demand at step k (paper eq. 4), rad/s².
    ``effectiveness`` is G(θ_k) of the healthy vehicle (3, m), rad/s² per rad: failures reach the allocator
    separately, through ``set_failure``, and it applies them itself.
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
    the demand that position must meet, y_des(k+1)). ``method`` is a :class:`Method` label.
    """

    command_rad: np.ndarray
    unallocated: np.ndarray
    saturation: np.ndarray  # uint8 per surface, Saturation bits
    status: SolveStatus
    iterations: int
    method: str
    compute_time_s: float = 0.0
