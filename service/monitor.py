"""The deadline-monitored allocation step (DESIGN.md §6, §7): MPCA → MOIC → hold, counted and flagged.

A :class:`StepMonitor` owns the primary allocator (MPCA) and the fallback (MOIC) for one vehicle and runs a
short fixed pipeline per demand, like PX4's allocator module:

1. sequence check: a number that goes backwards within one run is rejected (a new run restarts numbering);
2. primary, with OSQP's time limit set inside its share of the budget (real time only);
3. fallback when the primary fails or overruns its share; hold the last command when both fail;
4. flags (FALLBACK, DEADLINE_MISS, INPUT_REJECTED, ...) and counters; the time from arrival to the
   command's return is the step's compute time.

In lockstep the primary is never abandoned for time (the simulator waits, and deterministic numbers matter
more than the wall clock): overruns are still counted as deadline misses. The clock is injected so that the
monitor itself stays testable; it does no I/O.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from mpca.schemas.contract import Method, RejectCause, StatusFlags

from .allocation.moic import MOIC
from .allocation.mpca import MPCA
from .allocation.settings import MOICSettings, MPCASettings
from mpca.schemas.contract import USABLE, AllocationResult, Demand, Failure, FailureKind, SolveStatus

PRIMARY_SHARE = 0.5       # of the budget the primary may use before the fallback must answer instead
OSQP_LIMIT_MARGIN = 0.8   # OSQP's own time limit: this fraction of the primary's share (its setup and checks)
STALE_PERIODS = 5         # no demand for this many periods: hold and flag STALE (DESIGN.md §6)


@dataclass
class Counters:
    """Everything the status message reports; ``received == answered + rejected`` always holds for demands."""

    steps: int = 0
    received: int = 0
    answered: int = 0
    rejected: int = 0
    rejected_by_cause: list[int] = field(default_factory=lambda: [0] * len(RejectCause))
    deadline_misses: int = 0
    fallbacks: int = 0
    stale_holds: int = 0
    failures_received: int = 0


@dataclass(frozen=True)
class StepOutcome:
    """The answer to one demand (or a stale tick): what to publish."""

    run_id: int
    sequence: int
    time_usec: int        # the demand's own time stamp, echoed
    command_rad: np.ndarray
    unallocated: np.ndarray
    saturation: np.ndarray
    method: Method
    flags: StatusFlags
    iterations: int
    compute_time_s: float


class StepMonitor:
    """MPCA with MOIC and hold behind it, for one vehicle, inside a time budget per step."""

    def __init__(self, vehicle, budget_s: float = 0.02, method: str = "mpca",
                 mpca_settings: MPCASettings = MPCASettings(), moic_settings: MOICSettings = MOICSettings(),
                 clock=time.perf_counter, primary=None):
        self.vehicle, self.budget_s, self.clock = vehicle, budget_s, clock
        self.primary_method = Method.MPCA if method == "mpca" else Method.MOIC
        self.fallback = MOIC(vehicle, moic_settings, dt_s=mpca_settings.dt_s)
        if primary is not None:
            self.primary = primary
        else:
            self.primary = MPCA(vehicle, mpca_settings) if method == "mpca" else self.fallback
        self.counters = Counters()
        self.run_id: int | None = None
        self.last_sequence: int | None = None
        self.last_command = vehicle.preferred_rad.copy()
        self.failure_mask = 0
        self._fresh = False
        self.last_time_usec = 0
        self.compute_times_s: list[float] = []   # recent steps, for p50/p99 in the status

    # -- inputs that are not demands ----------------------------------------------------------------
    def reject(self, cause: RejectCause, is_demand: bool) -> None:
        """Count an input refused before it reached the pipeline (bad frame, wrong dimension, ...)."""
        self.counters.rejected_by_cause[cause] += 1
        if is_demand:
            self.counters.received += 1
            self.counters.rejected += 1

    def set_failure(self, failure: Failure) -> None:
        """A failure report (already validated against the vehicle): both allocators reconfigure."""
        self.counters.failures_received += 1
        self.primary.set_failure(failure)
        if self.fallback is not self.primary:
            self.fallback.set_failure(failure)
        bit = 1 << failure.surface
        self.failure_mask = self.failure_mask & ~bit if failure.kind == FailureKind.NONE else self.failure_mask | bit

    # -- the step -----------------------------------------------------------------------------------
    def _new_run(self, run_id: int) -> None:
        self.run_id, self.last_sequence = run_id, None
        if not self._fresh:   # allocators just reset and prepared (warm_up) need no second reset
            self.primary.reset()
            if self.fallback is not self.primary:
                self.fallback.reset()
        self._fresh = False
        self.last_command = self.vehicle.preferred_rad.copy()

    def step(self, demand: Demand, run_id: int, sequence: int, arrival_s: float, lockstep: bool = False,
             new_run: bool = False, time_usec: int = 0) -> StepOutcome | None:
        """Allocate one checked demand; None (and counted) when its sequence number goes backwards."""
        c = self.counters
        c.received += 1
        if new_run or run_id != self.run_id:
            self._new_run(run_id)
        elif self.last_sequence is not None and sequence <= self.last_sequence:
            c.received -= 1
            self.reject(RejectCause.SEQUENCE_BACKWARDS, is_demand=True)
            return None
        self.last_sequence = sequence

        flags, method = StatusFlags.NONE, self.primary_method
        share_s = PRIMARY_SHARE * self.budget_s
        if isinstance(self.primary, MPCA):   # each of its two QPs gets half of the share, less a margin
            self.primary.set_time_limit(None if lockstep else 0.5 * OSQP_LIMIT_MARGIN * share_s)
        result = self.primary.step(demand)
        overran = not lockstep and self.clock() - arrival_s > share_s
        if result.status not in USABLE or overran:
            if self.primary is not self.fallback:
                c.fallbacks += 1
                flags |= StatusFlags.FALLBACK
                self.fallback.reset(self.last_command)
                result, method = self.fallback.step(demand), Method.MOIC
            if result.status not in USABLE:
                result = self._hold(demand)
                method = Method.HOLD
        elif self.primary is not self.fallback:
            self.fallback.reset(result.command_rad)   # the fallback's rate box starts from what was sent
        if result.status == SolveStatus.INACCURATE:
            flags |= StatusFlags.SOLVER_INACCURATE
        if np.any(result.saturation):
            flags |= StatusFlags.SATURATED
        if self.failure_mask:
            flags |= StatusFlags.FAILURE_ACTIVE
        self.last_command = result.command_rad
        elapsed = self.clock() - arrival_s
        if elapsed > self.budget_s:
            c.deadline_misses += 1
            flags |= StatusFlags.DEADLINE_MISS
        c.steps += 1
        c.answered += 1
        self._remember(elapsed)
        self.last_time_usec = time_usec
        return StepOutcome(run_id, sequence, time_usec, result.command_rad, result.unallocated, result.saturation,
                           method, flags, result.iterations, elapsed)

    def warm_up(self) -> None:
        """One step of each allocator on the vehicle's own trim demand, then a clean slate: the first real
        demand then finds the code paths, caches and libraries warm (the first ever step costs ~5 ms more)."""
        g = self.vehicle.effectiveness()
        demand = Demand(y_des=g @ self.vehicle.preferred_rad, effectiveness=g)
        self.primary.step(demand)
        if self.fallback is not self.primary:
            self.fallback.step(demand)
        self._new_run(0)
        if hasattr(self.primary, "prepare"):
            self.primary.prepare()
        self.run_id, self._fresh = None, True
        self.counters = Counters()

    def _hold(self, demand: Demand) -> AllocationResult:
        g = demand.effectiveness
        return AllocationResult(command_rad=self.last_command.copy(), unallocated=demand.y_des - g @ self.last_command,
                                saturation=np.zeros(self.vehicle.m, dtype=np.uint8), status=SolveStatus.SOLVED,
                                iterations=0, method="hold")

    def stale(self, now_s: float) -> StepOutcome:
        """No demand for STALE_PERIODS periods: hold the last command, flagged STALE."""
        self.counters.stale_holds += 1
        return StepOutcome(self.run_id or 0, self.last_sequence or 0, self.last_time_usec, self.last_command.copy(),
                           np.zeros(3),
                           np.zeros(self.vehicle.m, dtype=np.uint8), Method.HOLD, StatusFlags.STALE, 0, 0.0)

    def _remember(self, elapsed_s: float) -> None:
        self.compute_times_s.append(elapsed_s)
        if len(self.compute_times_s) > 500:   # the status's percentiles cover the last 10 s at 50 Hz
            del self.compute_times_s[:250]

    def compute_percentiles_us(self) -> tuple[int, int]:
        if not self.compute_times_s:
            return 0, 0
        p50, p99 = np.percentile(self.compute_times_s, [50, 99])
        return int(p50 * 1e6), int(p99 * 1e6)
