"""The deadline-monitored allocation step (``docs/design.md`` §6, §7): a fallback chain, counted and flagged.

A :class:`StepMonitor` runs a short fixed pipeline per demand, like PX4's allocator module:

1. the demand is checked as the public API checks it (``mpca.service.allocator.check_demand``); a demand of
   another run while one run is active (answered within ``STALE_PERIODS`` periods) is rejected as RUN_BUSY, and
   a sequence number that goes backwards within one run as SEQUENCE_BACKWARDS (a new run restarts numbering);
   a demand whose failure mask names a failure not in force is answered FAILURE_UNCONFIRMED, held, not allocated;
2. the stages of the :class:`FallbackChain` run in order, each with its solvers' time limit set inside its
   share of the budget (real time only): the first stage whose answer is usable, finite and ready within its
   share is sent; the last stage's usable answer is sent whenever it comes; when none is, the last command is
   held (method HOLD);
3. flags (FALLBACK, DEADLINE_MISS, SOLVER_INACCURATE, ...) and counters; the time from arrival to the
   command's return is the step's compute time.

The default chain is MPCA (half the budget) → MOIC → hold. In lockstep no stage is abandoned for time (the
simulator waits, and deterministic numbers matter more than the wall clock): overruns are still counted as
deadline misses. The clock is injected so that the monitor itself stays testable; it does no I/O.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Iterator

import numpy as np

from mpca.schemas.contract import (SAMPLE_PERIOD_S, USABLE, AllocationResult, Demand, Failure, FailureKind, Method,
                                   RejectCause, SolveStatus, StatusFlags)

from .allocation.method import AllocationMethod
from .allocator import DemandError, build_method, check_demand

PRIMARY_SHARE = 0.5       # of the budget the first stage may use before the next must answer instead
SOLVER_LIMIT_MARGIN = 0.8  # the solvers' own time limit: this fraction of the stage's share (set-up and checks)
STALE_PERIODS = 5         # no demand for this many periods: hold and flag STALE
_INACCURATE, _SATURATED = int(StatusFlags.SOLVER_INACCURATE), int(StatusFlags.SATURATED)
_FAILURE_ACTIVE, _DEADLINE_MISS = int(StatusFlags.FAILURE_ACTIVE), int(StatusFlags.DEADLINE_MISS)


@dataclass(frozen=True)
class Stage:
    """One link of the fallback chain: a method, and the fraction of the budget (from the demand's arrival)
    by which its answer must be ready to be used. The last stage's answer is used whenever it comes."""

    method: AllocationMethod
    share: float = 1.0

    @property
    def label(self) -> Method:
        return Method.from_name(self.method.method)


@dataclass(frozen=True)
class FallbackChain:
    """The stages in order of preference; HOLD (the last command) follows the last one."""

    stages: tuple[Stage, ...]

    @classmethod
    def default(cls, vehicle, primary: str = "mpca", settings=None, fallback: str | None = "moic",
                fallback_settings=None) -> "FallbackChain":
        """``primary`` with ``PRIMARY_SHARE`` of the budget, then ``fallback`` (None, or the primary's own name:
        none), then hold. ``settings``: the primary's settings (dataclass, mapping or None)."""
        first = build_method(vehicle, primary, settings)
        if fallback is None or fallback == first.method:
            return cls((Stage(first, 1.0),))
        return cls((Stage(first, PRIMARY_SHARE), Stage(build_method(vehicle, fallback, fallback_settings), 1.0)))

    @property
    def primary(self) -> AllocationMethod:
        return self.stages[0].method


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


class RecentSamples:
    """The last ``keep`` rows of ``width`` values (a ring), and their percentiles per column: the status reads them
    five times a second, so they live in one preallocated array (the percentiles of a list or deque of tuples
    cost about 1 ms there, under the step lock)."""

    def __init__(self, width: int, keep: int = 500):
        self._rows = np.zeros((keep, width))
        self._next = self._count = 0

    def add(self, *row: float) -> None:
        self._rows[self._next] = row
        self._next = (self._next + 1) % len(self._rows)
        self._count = min(self._count + 1, len(self._rows))

    def __len__(self) -> int:
        return self._count

    def values(self) -> np.ndarray:
        """The rows kept (oldest not first once the ring has wrapped: order is lost)."""
        return self._rows[:self._count]

    def percentiles(self, q) -> np.ndarray:
        """Each column's percentiles at ``q`` (a list: one row per entry), as ``np.percentile`` computes them
        (linear between the closest ranks), from one sort: a tenth of its time."""
        ordered = np.sort(self.values(), axis=0)
        rank = np.asarray(q, dtype=float) / 100.0 * (len(ordered) - 1)
        below = np.floor(rank).astype(int)
        above = np.minimum(below + 1, len(ordered) - 1)
        share = (rank - below)[:, None]
        return ordered[below] * (1.0 - share) + ordered[above] * share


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
    """A fallback chain for one vehicle, inside a time budget per step."""

    def __init__(self, vehicle, chain: FallbackChain | Callable[[], FallbackChain] | None = None,
                 budget_s: float = SAMPLE_PERIOD_S, clock=time.perf_counter):
        """``chain``: the fallback chain, or a function that makes one (then every run starts on a fresh chain
        made and set up in idle time, :meth:`make_spare`); None: ``FallbackChain.default(vehicle)``'s maker."""
        self.vehicle, self.budget_s, self.clock = vehicle, budget_s, clock
        if chain is None:
            chain = lambda: FallbackChain.default(vehicle)   # noqa: E731
        self._make_chain = chain if callable(chain) else None
        self.chain = chain() if callable(chain) else chain
        self._spare: FallbackChain | None = None      # the next run's chain, made in pieces (advance_spare)
        self._spare_for: dict[int, Failure] = {}       # the failures it was prepared for
        self._spare_pieces: Iterator[None] | None = None
        self._chain_for: dict[int, Failure] = {}       # the failures the present chain was prepared for
        self.failures: dict[int, Failure] = {}   # the failures in force, by surface
        self.counters = Counters()
        self.run_id: int | None = None
        self.last_sequence: int | None = None
        self.last_command = vehicle.preferred_rad.copy()
        self.failure_mask = 0
        self._fresh = False
        self.last_time_usec = 0
        self.compute_times = RecentSamples(1)      # the last 500 steps' (10 s at 50 Hz), for p50/p99 in the status
        self.rejection: tuple[RejectCause, str] | None = None   # why the last refused demand was refused
        self.stale_after_s = STALE_PERIODS * SAMPLE_PERIOD_S    # a run without a demand this long is no longer active
        self.last_answered_s: float | None = None                # arrival of the active run's last answered demand
        self.refusing_s = 0.0   # time spent since then refusing other runs' demands: it does not age the active run

    @property
    def primary_method(self) -> Method:
        return self.chain.stages[0].label

    # -- inputs that are not demands ----------------------------------------------------------------
    def reject(self, cause: RejectCause, is_demand: bool) -> None:
        """Count an input refused before it reached the pipeline (bad frame, wrong dimension, ...)."""
        self.counters.rejected_by_cause[cause] += 1
        if is_demand:
            self.counters.received += 1
            self.counters.rejected += 1

    def active_run(self, now_s: float) -> int | None:
        """The run that owns the vehicle id at ``now_s``: the last one answered, unless it has gone stale, i.e. none
        of its demands came for ``stale_after_s``, not counting the time spent refusing other runs' demands (a
        flood delays the active run's own demands behind it: that must not hand the vehicle id to the flood)."""
        if self.run_id is None or self.last_answered_s is None:
            return None
        return None if now_s - self.last_answered_s - self.refusing_s > self.stale_after_s else self.run_id

    def refuses_run(self, run_id: int, now_s: float) -> bool:
        """Whether an input of ``run_id`` must be refused as RUN_BUSY: another run is active."""
        active = self.active_run(now_s)
        return active is not None and active != run_id

    def report_failure(self, run_id: int, failure: Failure) -> bool:
        """A failure report of run ``run_id``: applied (True), or refused as RUN_BUSY while another run is active
        (counted; False)."""
        if self.refuses_run(run_id, self.clock()):
            self.reject(RejectCause.RUN_BUSY, is_demand=False)
            self.rejection = (RejectCause.RUN_BUSY, f"failure report of run {run_id} while run {self.run_id} is active")
            return False
        self.set_failure(failure)
        return True

    def set_failure(self, failure: Failure) -> None:
        """A failure report (already validated against the vehicle): every stage reconfigures. A report of what is
        already in force changes nothing (a client re-sends its failures whenever it doubts they are in force)."""
        if self.failures.get(failure.surface) == failure or (failure.kind == FailureKind.NONE
                                                             and failure.surface not in self.failures):
            return
        for stage in self.chain.stages:
            stage.method.set_failure(failure)
        if failure.kind == FailureKind.NONE:
            self.failures.pop(failure.surface, None)
        else:
            self.failures[failure.surface] = failure
        bit = 1 << failure.surface
        self.failure_mask = self.failure_mask & ~bit if failure.kind == FailureKind.NONE else self.failure_mask | bit

    # -- the step -----------------------------------------------------------------------------------
    def _new_run(self, run_id: int) -> None:
        """A new run starts on the chain warmed up at start while it is prepared for the failures in force, else on
        the spare; one prepared for other failures is prepared again now, so that every run that starts with the
        same failures starts from the same state whatever was ready in time."""
        self.run_id, self.last_sequence = run_id, None
        if not (self._fresh and self._chain_for == self.failures):
            self.chain, self._chain_for = self._take_spare()
        if self._chain_for != self.failures:
            self._chain_for = self._prepare_for_failures(self.chain, self._chain_for)
        self._fresh = False
        self.last_command = self.vehicle.preferred_rad.copy()

    def _take_spare(self) -> tuple[FallbackChain, dict[int, Failure]]:
        """The chain for a new run and the failures it was prepared for: the spare, finished now if it was not
        yet. Without a chain maker, the present chain restarted."""
        if self._make_chain is None:
            self._restart(self.chain)
            return self.chain, dict(self.failures)
        while self._spare is None:
            self._advance_pieces()
        spare, self._spare = self._spare, None
        return spare, self._spare_for

    @property
    def spare_due(self) -> bool:
        """Whether the next run's chain needs work (:meth:`advance_spare`): none is ready, or the one ready was
        prepared for other failures than those in force."""
        return self._make_chain is not None and (self._spare is None or self._spare_for != self.failures)

    @property
    def has_spare(self) -> bool:
        """Whether the next run's chain is ready for the failures in force (always, without a chain maker)."""
        return not self.spare_due

    def advance_spare(self) -> None:
        """One piece of the next run's chain, each a few milliseconds (the daemon's watchdog runs them between runs,
        each under the step lock, so that a demand that comes meanwhile waits for one piece at most): make it; warm
        it up on the trim demand with the failures in force; restart it, prepared for them. A spare prepared for
        failures that have changed since is prepared again (one piece: the changes reported, a restart)."""
        if not self.spare_due:
            return
        if self._spare is not None:
            self._spare_for = self._prepare_for_failures(self._spare, self._spare_for)
        else:
            self._advance_pieces()

    def _advance_pieces(self) -> None:
        if self._spare_pieces is None:
            self._spare_pieces = self._pieces_of_spare()
        try:
            next(self._spare_pieces)
        except StopIteration:
            self._spare_pieces = None

    def _pieces_of_spare(self) -> Iterator[None]:
        """The spare made, a piece per ``next``; the last one sets it as the spare, with the failures it was
        prepared for."""
        chain = self._make_chain()
        yield
        failures = self._report_changes(chain, {})
        self._warm_step(chain)
        yield
        self._restart(chain)
        self._spare, self._spare_for = chain, failures

    def _report_changes(self, chain: FallbackChain, prepared_for: dict[int, Failure]) -> dict[int, Failure]:
        """The failures in force (returned) that differ from ``prepared_for`` reported to each stage of ``chain``."""
        failures = dict(self.failures)
        for surface in set(prepared_for) | set(failures):
            if prepared_for.get(surface) != failures.get(surface):
                failure = failures.get(surface, Failure(surface, FailureKind.NONE))
                for stage in chain.stages:
                    stage.method.set_failure(failure)
        return failures

    def _prepare_for_failures(self, chain: FallbackChain, prepared_for: dict[int, Failure]) -> dict[int, Failure]:
        """Bring a chain prepared for the failures ``prepared_for`` to the state of one prepared for those in force
        (which it returns): the changed reports, then a restart."""
        failures = self._report_changes(chain, prepared_for)
        self._restart(chain)
        return failures

    def make_spare(self) -> None:
        """Make and set up the next run's chain now, whole (in idle time: before the first demand, or between
        runs), so that the first demand of the next run pays no set-up."""
        while self.spare_due:
            self.advance_spare()

    def new_chain(self) -> FallbackChain:
        """A chain as this monitor makes one for a run (not set up): ValueError without a chain maker."""
        if self._make_chain is None:
            raise ValueError("this monitor has one chain and no chain maker")
        return self._make_chain()

    def step(self, demand: Demand, run_id: int, sequence: int, arrival_s: float, lockstep: bool = False,
             new_run: bool = False, time_usec: int = 0, failure_mask: int = 0,
             checked: bool = False) -> StepOutcome | None:
        """Allocate one demand; None (and counted by cause) when it does not fit the vehicle
        (:class:`~mpca.service.allocator.DemandError`), another run is active, or its sequence number goes
        backwards. ``failure_mask``: the failures the client takes to be in force; one that is not (this allocator
        restarted, say) gets the last command back flagged FAILURE_UNCONFIRMED, and nothing is allocated.
        ``checked``: the demand is the wire decoder's (``wire.decode_demand_packet`` for this vehicle's m), which
        has made every check of ``check_demand`` already (float64, the shapes for m, ≤ 10 preview rows, finite)."""
        if not checked:
            try:
                demand = check_demand(demand, self.vehicle.m)
            except DemandError as err:
                return self._refuse(err.cause, str(err))
        if self.refuses_run(run_id, arrival_s):
            return self._refuse(RejectCause.RUN_BUSY, f"demand of run {run_id} while run {self.run_id} is active")
        if new_run or run_id != self.run_id:
            self._new_run(run_id)
        elif self.last_sequence is not None and sequence <= self.last_sequence:
            return self._refuse(RejectCause.SEQUENCE_BACKWARDS, f"sequence {sequence} after {self.last_sequence}")
        self.counters.received += 1
        self.last_sequence, self.last_answered_s, self.refusing_s = sequence, arrival_s, 0.0
        if failure_mask & ~self.failure_mask:
            result, method, flags = self._hold(demand), Method.HOLD, StatusFlags.FAILURE_UNCONFIRMED
        else:
            result, method, flags = self._run_chain(demand, arrival_s, lockstep)
        flags = int(flags)   # the bits as an int until the outcome: IntFlag's operators cost ~1 µs each
        if result.status == SolveStatus.INACCURATE:
            flags |= _INACCURATE
        if result.saturation.any():
            flags |= _SATURATED
        if self.failure_mask:
            flags |= _FAILURE_ACTIVE
        self.last_command = result.command_rad
        elapsed = self.clock() - arrival_s
        if elapsed > self.budget_s:
            self.counters.deadline_misses += 1
            flags |= _DEADLINE_MISS
        self.counters.steps += 1
        self.counters.answered += 1
        self.compute_times.add(elapsed)
        self.last_time_usec = time_usec
        return StepOutcome(run_id, sequence, time_usec, result.command_rad, result.unallocated, result.saturation,
                           method, StatusFlags(flags), result.iterations, elapsed)

    def _refuse(self, cause: RejectCause, reason: str) -> None:
        self.reject(cause, is_demand=True)
        self.rejection = (cause, reason)

    def _run_chain(self, demand: Demand, arrival_s: float, lockstep: bool):
        """(result, method, flags): the first stage's usable answer in time, else the next's, else HOLD. Every
        stage that did not answer follows the command that is sent."""
        stages, flags = self.chain.stages, StatusFlags.NONE
        answered = None
        for index, stage in enumerate(stages):
            if index:
                self.counters.fallbacks += 1
                flags |= StatusFlags.FALLBACK
            last = index == len(stages) - 1
            share_s = stage.share * self.budget_s
            stage.method.set_time_limit(None if lockstep or last else SOLVER_LIMIT_MARGIN * share_s)
            result = stage.method.step(demand)
            usable = result.status in USABLE and bool(np.isfinite(result.command_rad).all())
            if usable and (last or lockstep or self.clock() - arrival_s <= share_s):
                answered = stage
                break
        if answered is None:
            result, method = self._hold(demand), Method.HOLD
        else:
            method = answered.label
        for stage in stages:
            if stage is not answered:
                stage.method.follow(result.command_rad)
        return result, method, flags

    def warm_up(self) -> None:
        """Warm the chain (:meth:`_warm`) and start with a clean slate: the first real demand finds the code paths,
        caches and libraries warm (the first ever step costs ~5 ms more) and the solvers set up."""
        self._warm(self.chain)
        self._chain_for = dict(self.failures)
        self.run_id, self.last_sequence, self._fresh, self.last_answered_s, self.refusing_s = None, None, True, None, 0.0
        self.counters = Counters()

    def _warm(self, chain: FallbackChain) -> None:
        """:meth:`_warm_step`, then :meth:`_restart`: every run starts from this same state."""
        self._warm_step(chain)
        self._restart(chain)

    def _warm_step(self, chain: FallbackChain) -> None:
        """One step of each stage on the vehicle's own trim demand (the code paths and caches warmed)."""
        g = self.vehicle.effectiveness()
        demand = Demand(y_des=g @ self.vehicle.preferred_rad, effectiveness=g)
        for stage in chain.stages:
            stage.method.step(demand)

    @staticmethod
    def _restart(chain: FallbackChain) -> None:
        """Each stage reset and prepared: the solvers set up, MPCA's matrices written for the vehicle's nominal G
        and the failures in force (a run's first step notes its own G as a refresh, as any later step does)."""
        for stage in chain.stages:
            stage.method.reset()
            stage.method.prepare()

    def prepare_next(self) -> None:
        """What the next step would otherwise pay, done now (once an answer is out): each stage's ``prepare``,
        which for MPCA writes a refresh of G that the last step noted. The numbers do not depend on it."""
        for stage in self.chain.stages:
            stage.method.prepare()

    def _hold(self, demand: Demand) -> AllocationResult:
        g = demand.effectiveness
        return AllocationResult(command_rad=self.last_command.copy(), unallocated=demand.y_des - g @ self.last_command,
                                saturation=np.zeros(self.vehicle.m, dtype=np.uint8), status=SolveStatus.SOLVED,
                                iterations=0, method=Method.HOLD.label)

    def stale(self, now_s: float) -> StepOutcome:
        """No demand for STALE_PERIODS periods: hold the last command, flagged STALE."""
        self.counters.stale_holds += 1
        return StepOutcome(self.run_id or 0, self.last_sequence or 0, self.last_time_usec, self.last_command.copy(),
                           np.zeros(3), np.zeros(self.vehicle.m, dtype=np.uint8), Method.HOLD, StatusFlags.STALE, 0,
                           0.0)

    def compute_percentiles_us(self) -> tuple[int, int]:
        if not len(self.compute_times):
            return 0, 0
        p50, p99 = self.compute_times.percentiles([50, 99])[:, 0]
        return int(p50 * 1e6), int(p99 * 1e6)
