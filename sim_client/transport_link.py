"""What every transport link of the simulator shares: sequence numbers, lockstep and real-time pacing, the
wait for the command with the demand's sequence number, holding when the allocator is away, statistics.

A transport (``zenoh_link``, ``mavlink_link``) sends bytes and calls :meth:`TransportLink.deliver_commands`,
:meth:`deliver_status` and :meth:`set_alive` from its receiving thread.

- ``lockstep``: waits for each command (the simulation is paced by the allocator: deterministic, faster than
  real time, and numerically identical to the in-process wire link); a failure report waits until the
  allocator's status shows it in force, so that failures and demands stay in order.
- ``realtime``: paces the loop at the sample rate on the wall clock and waits at most one period; a command
  that has not arrived by then is counted late and the last one is held.

The failures in force are never lost silently (docs/design.md §7). Every demand carries the failure mask this link
has reported; an allocator that does not have one of them in force (restarted, say) answers FAILURE_UNCONFIRMED,
and the link holds instead of using that command. The link re-sends its failures before the next demand whenever
it doubts the allocator has them: such an answer, a status whose mask lacks one, or the allocator coming back
after a loss. Re-sending what is in force changes nothing in the allocator.

One run owns a vehicle id (docs/design.md §7): while the allocator's status names another active run, the link
sends nothing and holds (``run_busy``); in lockstep, and before its first demand, it first waits a little for the
vehicle id to become free.
"""
from __future__ import annotations

import gc
import logging
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from mpca.schemas import wire
from mpca.schemas.contract import SAMPLE_PERIOD_S, AllocationResult, Demand, Failure, FailureKind, SolveStatus

log = logging.getLogger("mpca.sim")

LOCKSTEP_TIMEOUT_S = 2.0   # lockstep: how long one command may take before the step counts as lost
FAILURE_SETTLE_S = 0.5     # a status this soon after a failure report may predate it: no reason to send it again
CLOCKS = ("lockstep", "realtime")


@dataclass
class Outage:
    """One loss of the allocator, in wall-clock time (Unix s): when it went, when it was seen again, and when the
    first command after it was used."""

    lost_unix_s: float
    back_unix_s: float | None = None
    resumed_unix_s: float | None = None


@dataclass
class LinkStats:
    """What the link saw: latency from demand sent to command received, and what went wrong."""

    latencies_s: list[float] = field(default_factory=list)
    sent_s: list[float] = field(default_factory=list)       # when each of them was sent (time.perf_counter)
    sequences: list[int] = field(default_factory=list)      # and its demand's sequence number (the loop's step)
    encode_s: list[float] = field(default_factory=list)     # the demand bundle's encoding, before it is sent
    wake_s: list[float] = field(default_factory=list)       # command received -> the loop running again
    late: int = 0              # realtime: no command within the period (last one held)
    late_steps: list[int] = field(default_factory=list)
    lost: int = 0              # lockstep: no command within LOCKSTEP_TIMEOUT_S
    held_allocator_away: int = 0
    allocator_losses: int = 0
    fallbacks: int = 0
    deadline_misses: int = 0
    unconfirmed: int = 0       # answers flagged FAILURE_UNCONFIRMED (held instead)
    failure_resends: int = 0   # times the failures in force were sent again
    locked_out: int = 0        # steps held because another run owned the vehicle id
    outages: list[Outage] = field(default_factory=list)

    def counts(self) -> dict:
        """The link's counts and latency percentiles (ms) for a run's JSON: what went wrong on the way."""
        latencies = np.asarray(self.latencies_s) * 1e3
        spread = {f"latency_{name}_ms": float(np.percentile(latencies, q)) if latencies.size else None
                  for name, q in (("p50", 50), ("p99", 99), ("p999", 99.9), ("max", 100))}
        resumed = [o.resumed_unix_s - o.back_unix_s for o in self.outages if o.resumed_unix_s and o.back_unix_s]
        return {"late": self.late, "lost": self.lost, "fallbacks": self.fallbacks,
                "deadline_misses": self.deadline_misses, "held_allocator_away": self.held_allocator_away,
                "allocator_losses": self.allocator_losses, "answered": int(latencies.size),
                "unconfirmed": self.unconfirmed, "failure_resends": self.failure_resends,
                "locked_out": self.locked_out, "resumed_after_back_ms": [round(s * 1e3, 1) for s in resumed]} | spread


@contextmanager
def collector_paused():
    """The cyclic garbage collector off for the block (and back on after it if it was on)."""
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


class TransportLink:
    """``step(demand) -> AllocationResult`` and ``set_failure`` over some transport (see the subclasses)."""

    name = "transport"

    def __init__(self, vehicle, clock: str = "lockstep", period_s: float = SAMPLE_PERIOD_S, run_id: int | None = None):
        if clock not in CLOCKS:
            raise ValueError(f"clock {clock!r}: expected one of {CLOCKS}")
        self.vehicle, self.clock, self.period_s = vehicle, clock, period_s
        # never 0: the allocator's status says active_run_id 0 for "no run"
        self.run_id = run_id if run_id is not None else (int(time.time() * 1e3) & 0xFFFFFFFF) or 1
        self.sequence = -1
        self.stats = LinkStats()
        self.last_command = vehicle.preferred_rad.copy()
        self._failures: dict[int, Failure] = {}       # the failures this link has reported and takes to be in force
        self._expected_mask = 0                       # their bits
        self._reported_bits = 0                       # every surface this link has reported on (failed or cleared)
        self._failure_mask = None                     # as the allocator's last status reported it
        self._active_run = None                       # the run the allocator's last status said owns the vehicle id
        self._resend = False                          # the allocator may lack a failure in force: send them again
        self._foreign_mask = 0                        # failures in force that this link did not report (logged)
        self._reported_s = -float("inf")              # when the failures were last sent (perf_counter)
        self._reply = threading.Condition()
        self._latest = None
        self._alive = threading.Event()
        self._start_s: float | None = None

    # -- what the transport provides ------------------------------------------------------------------
    def send_demand(self, packet: bytes) -> None:
        raise NotImplementedError

    def send_failure(self, packet: bytes) -> None:
        raise NotImplementedError

    # -- what the transport calls from its receiving thread --------------------------------------------
    def deliver_commands(self, report: "wire.CommandsReport") -> None:
        if report.run_id != self.run_id or report.status_flags & wire.StatusFlags.STALE:
            return   # another run's, or the allocator's STALE hold (it echoes the last answered sequence): no answer
        with self._reply:
            self._latest = (report, time.perf_counter())
            self._reply.notify_all()

    def deliver_status(self, report: "wire.StatusReport") -> None:
        with self._reply:
            self._failure_mask, self._active_run = report.failure_mask, report.active_run_id
            settled = time.perf_counter() - self._reported_s > FAILURE_SETTLE_S
            if settled and self._expected_mask & ~report.failure_mask:
                self._resend = True
            self._reply.notify_all()
        foreign = report.failure_mask & ~self._reported_bits
        if foreign != self._foreign_mask:
            self._foreign_mask = foreign
            if foreign:
                log.warning("the allocator has failures in force that this run did not report (mask 0x%02x): "
                            "injected by another client, say", foreign)

    def set_alive(self, alive: bool) -> None:
        if alive:
            if not self._alive.is_set() and self.stats.outages and self.stats.outages[-1].back_unix_s is None:
                self.stats.outages[-1].back_unix_s = time.time()
                self._resend = bool(self._failures)   # a restarted allocator knows no failure
                log.warning("allocator is back (%s): resuming", self.name)
            self._alive.set()
        elif self._alive.is_set():
            self._alive.clear()
            self.stats.allocator_losses += 1
            self.stats.outages.append(Outage(time.time()))
            log.warning("allocator lost (%s): holding the last command", self.name)
        with self._reply:
            self._reply.notify_all()

    # -- the link -------------------------------------------------------------------------------------
    def wait_for_allocator(self, timeout_s: float = 10.0) -> bool:
        return self._alive.wait(timeout_s)

    def busy_with(self) -> int | None:
        """The run that owns the vehicle id, when the allocator's last status names another than this link's."""
        run = self._active_run
        return None if run in (None, 0, self.run_id) else run

    def wait_until_free(self, timeout_s: float = LOCKSTEP_TIMEOUT_S) -> bool:
        """Wait for a status of the allocator that names no other active run; False if none has come after
        ``timeout_s`` (``busy_with`` then says which run owns the vehicle id, or None when no status came)."""
        with self._reply:
            return self._reply.wait_for(lambda: self._active_run is not None and self.busy_with() is None, timeout_s)

    def set_failure(self, failure: Failure) -> None:
        """Report a failure. In lockstep, wait until the allocator's status shows it in force: failure
        reports and demands are not ordered with respect to each other, and the next demand must see it."""
        bit = 1 << failure.surface
        self._reported_bits |= bit
        if failure.kind == FailureKind.NONE:
            self._failures.pop(failure.surface, None)
            self._expected_mask &= ~bit
        else:
            self._failures[failure.surface] = failure
            self._expected_mask |= bit
            if failure.kind == FailureKind.LOCKED:   # a command held before any answer keeps it where it is stuck
                self.last_command[failure.surface] = failure.position_rad
        with self._reply:
            self._send_failures([failure])
            if self.clock == "lockstep":
                self._await_confirmation(LOCKSTEP_TIMEOUT_S)

    def _send_failures(self, failures) -> None:
        self._reported_s = time.perf_counter()
        for failure in failures:
            self.send_failure(wire.encode_failure(failure, run_id=self.run_id, time_usec=int(time.time() * 1e6)))

    def _confirmed(self) -> bool:
        """Whether the last status shows this link's reports in force (failures it did not report may be too)."""
        return self._failure_mask is not None and self._failure_mask & self._reported_bits == self._expected_mask

    def _await_confirmation(self, timeout_s: float) -> None:
        if not self._reply.wait_for(self._confirmed, timeout_s) and self.clock == "lockstep":
            log.warning("allocator did not confirm the failures in force (mask 0x%02x) within %.1f s",
                        self._expected_mask, timeout_s)

    def _reestablish(self) -> None:
        """Send the failures in force again and wait for the status to confirm them (in real time at most half a
        period: the demand's own failure mask guards the rest)."""
        with self._reply:
            self._resend = False
            self.stats.failure_resends += 1
            log.warning("sending the failures in force again (mask 0x%02x)", self._expected_mask)
            self._send_failures(self._failures.values())
            self._await_confirmation(LOCKSTEP_TIMEOUT_S if self.clock == "lockstep" else 0.5 * self.period_s)

    def _hold(self, reason: str) -> AllocationResult:
        return AllocationResult(command_rad=self.last_command.copy(), unallocated=np.zeros(3),
                                saturation=np.zeros(self.vehicle.m, dtype=np.uint8), status=SolveStatus.FAILED,
                                iterations=0, method=reason, compute_time_s=0.0)

    def _pace(self) -> None:
        """Before the first demand, a moment for another run to free the vehicle id; in real time, the wall clock."""
        if self.sequence == 0 and self.busy_with() is not None:
            self.wait_until_free()
        if self.clock == "realtime":
            if self._start_s is None:
                self._start_s = time.perf_counter()
            delay = self._start_s + self.sequence * self.period_s - time.perf_counter()
            if delay > 0:
                time.sleep(delay)

    def _why_not_send(self) -> str | None:
        """Why this step cannot be sent: the allocator is away, or another run owns the vehicle id (lockstep waits a
        little for either to pass first)."""
        if not self._alive.is_set():
            self.stats.held_allocator_away += 1
            if self.clock == "lockstep":   # wait a little for a restarted allocator before holding
                self._alive.wait(LOCKSTEP_TIMEOUT_S)
            if not self._alive.is_set():
                return "allocator_away"
        if self.busy_with() is not None and not (self.clock == "lockstep" and self.wait_until_free()):
            self.stats.locked_out += 1
            return "run_busy"
        return None

    def step(self, demand: Demand) -> AllocationResult:
        self.sequence += 1
        self._pace()
        reason = self._why_not_send()
        if reason is not None:
            return self._hold(reason)
        if self._resend and self._failures:
            self._reestablish()
        encoding = time.perf_counter()
        packet = wire.encode_demand(demand, run_id=self.run_id, sequence=self.sequence,
                                    time_usec=int(self.sequence * self.period_s * 1e6),
                                    new_run=self.sequence == 0, lockstep=self.clock == "lockstep",
                                    failure_mask=self._expected_mask)
        sent = time.perf_counter()
        self.stats.encode_s.append(sent - encoding)
        latest = self._await_command(packet, sent + (LOCKSTEP_TIMEOUT_S if self.clock == "lockstep" else self.period_s))
        if isinstance(latest, str):
            return self._hold(latest)
        report, received = latest
        self.stats.wake_s.append(time.perf_counter() - received)
        self.stats.latencies_s.append(received - sent)
        self.stats.sent_s.append(sent)
        self.stats.sequences.append(self.sequence)
        if report.status_flags & wire.StatusFlags.FAILURE_UNCONFIRMED:
            self.stats.unconfirmed += 1
            self._resend = True
            return self._hold("failure_unconfirmed")
        self.stats.fallbacks += bool(report.status_flags & wire.StatusFlags.FALLBACK)
        self.stats.deadline_misses += bool(report.status_flags & wire.StatusFlags.DEADLINE_MISS)
        result = report.to_result(self.vehicle.m)
        self.last_command = result.command_rad.copy()
        outage = self.stats.outages[-1] if self.stats.outages else None
        if outage is not None and outage.back_unix_s is not None and outage.resumed_unix_s is None:
            outage.resumed_unix_s = time.time()   # the first command used since the allocator came back
        return result

    def _await_command(self, packet: bytes, deadline: float):
        """Send the demand and wait for its command: (report, received time), or why the last command is held.
        The garbage collector is off meanwhile (:func:`collector_paused`): a collection started by the receiving
        thread's few allocations would otherwise hold the command back (a full one takes milliseconds in a
        process this size), and the simulator's own work runs it right after instead."""
        with collector_paused(), self._reply:
            self.send_demand(packet)
            while True:
                latest = self._latest
                if latest is not None and latest[0].sequence == self.sequence:
                    return latest
                remaining = deadline - time.perf_counter()
                if self.busy_with() is not None:
                    self.stats.locked_out += 1
                    return "run_busy"
                if remaining <= 0 or not self._alive.is_set():
                    if self.clock == "lockstep":
                        self.stats.lost += 1
                    else:
                        self.stats.late += 1
                        self.stats.late_steps.append(self.sequence)
                    return "late"
                self._reply.wait(remaining)
