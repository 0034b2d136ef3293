"""What every transport link of the simulator shares: sequence numbers, lockstep and real-time pacing, the
wait for the command with the demand's sequence number, holding when the allocator is away, statistics.

A transport (``zenoh_link``, ``mavlink_link``) sends bytes and calls :meth:`TransportLink.deliver_commands`,
:meth:`deliver_status` and :meth:`set_alive` from its receiving thread.

- ``lockstep``: waits for each command (the simulation is paced by the allocator: deterministic, faster than
  real time, and numerically identical to the in-process wire link); a failure report waits until the
  allocator's status shows it in force, so that failures and demands stay in order.
- ``realtime``: paces the loop at the sample rate on the wall clock and waits at most one period; a command
  that has not arrived by then is counted late and the last one is held.
"""
from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from mpca.schemas import wire
from mpca.schemas.contract import SAMPLE_PERIOD_S, AllocationResult, Demand, Failure, FailureKind, SolveStatus

log = logging.getLogger("mpca.sim")

LOCKSTEP_TIMEOUT_S = 2.0   # lockstep: how long one command may take before the step counts as lost
CLOCKS = ("lockstep", "realtime")
LINK_HOLDS = ("late", "allocator_away")   # AllocationResult.method of a step the link held the last command


@dataclass
class LinkStats:
    """What the link saw: latency from demand sent to command received, and what went wrong."""

    latencies_s: list[float] = field(default_factory=list)
    encode_s: list[float] = field(default_factory=list)     # the demand bundle's encoding, before it is sent
    wake_s: list[float] = field(default_factory=list)       # command received -> the loop running again
    late: int = 0              # realtime: no command within the period (last one held)
    late_steps: list[int] = field(default_factory=list)
    lost: int = 0              # lockstep: no command within LOCKSTEP_TIMEOUT_S
    held_allocator_away: int = 0
    allocator_losses: int = 0
    fallbacks: int = 0
    deadline_misses: int = 0


def link_counts(stats: "LinkStats") -> dict:
    """The link's counts and latency percentiles (ms) for a run's JSON: what went wrong on the way."""
    latencies = np.asarray(stats.latencies_s) * 1e3
    spread = {f"latency_{name}_ms": float(np.percentile(latencies, q)) if latencies.size else None
              for name, q in (("p50", 50), ("p99", 99), ("p999", 99.9), ("max", 100))}
    return {"late": stats.late, "lost": stats.lost, "fallbacks": stats.fallbacks,
            "deadline_misses": stats.deadline_misses, "held_allocator_away": stats.held_allocator_away,
            "allocator_losses": stats.allocator_losses, "answered": int(latencies.size)} | spread


class TransportLink:
    """``step(demand) -> AllocationResult`` and ``set_failure`` over some transport (see the subclasses)."""

    name = "transport"

    def __init__(self, vehicle, clock: str = "lockstep", period_s: float = SAMPLE_PERIOD_S, run_id: int | None = None):
        if clock not in CLOCKS:
            raise ValueError(f"clock {clock!r}: expected one of {CLOCKS}")
        self.vehicle, self.clock, self.period_s = vehicle, clock, period_s
        self.run_id = run_id if run_id is not None else int(time.time() * 1e3) & 0xFFFFFFFF
        self.sequence = -1
        self.stats = LinkStats()
        self.last_command = vehicle.preferred_rad.copy()
        self._expected_mask = 0
        self._failure_mask = None                     # as the allocator's last status reported it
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
            self._failure_mask = report.failure_mask
            self._reply.notify_all()

    def set_alive(self, alive: bool) -> None:
        if alive:
            if not self._alive.is_set() and self.sequence >= 0:
                log.warning("allocator is back (%s): resuming", self.name)
            self._alive.set()
        elif self._alive.is_set():
            self._alive.clear()
            self.stats.allocator_losses += 1
            log.warning("allocator lost (%s): holding the last command", self.name)
        with self._reply:
            self._reply.notify_all()

    # -- the link -------------------------------------------------------------------------------------
    def wait_for_allocator(self, timeout_s: float = 10.0) -> bool:
        return self._alive.wait(timeout_s)

    def set_failure(self, failure: Failure) -> None:
        """Report a failure. In lockstep, wait until the allocator's status shows it in force: failure
        reports and demands are not ordered with respect to each other, and the next demand must see it."""
        bit = 1 << failure.surface
        self._expected_mask = (self._expected_mask & ~bit) if failure.kind == FailureKind.NONE \
            else (self._expected_mask | bit)
        with self._reply:
            self.send_failure(wire.encode_failure(failure, run_id=self.run_id, time_usec=int(time.time() * 1e6)))
            if self.clock == "lockstep":
                confirmed = self._reply.wait_for(lambda: self._failure_mask == self._expected_mask,
                                                 LOCKSTEP_TIMEOUT_S)
                if not confirmed:
                    log.warning("allocator did not confirm the failure of surface %d within %.1f s",
                                failure.surface, LOCKSTEP_TIMEOUT_S)

    def _hold(self, reason: str) -> AllocationResult:
        return AllocationResult(command_rad=self.last_command.copy(), unallocated=np.zeros(3),
                                saturation=np.zeros(self.vehicle.m, dtype=np.uint8), status=SolveStatus.FAILED,
                                iterations=0, method=reason, compute_time_s=0.0)

    def step(self, demand: Demand) -> AllocationResult:
        self.sequence += 1
        if self.clock == "realtime":
            if self._start_s is None:
                self._start_s = time.perf_counter()
            delay = self._start_s + self.sequence * self.period_s - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        if not self._alive.is_set():
            self.stats.held_allocator_away += 1
            if self.clock == "lockstep":   # wait a little for a restarted allocator before holding
                self._alive.wait(LOCKSTEP_TIMEOUT_S)
            if not self._alive.is_set():
                return self._hold("allocator_away")
        encoding = time.perf_counter()
        packet = wire.encode_demand(demand, run_id=self.run_id, sequence=self.sequence,
                                    time_usec=int(self.sequence * self.period_s * 1e6),
                                    new_run=self.sequence == 0, lockstep=self.clock == "lockstep")
        sent = time.perf_counter()
        self.stats.encode_s.append(sent - encoding)
        deadline = sent + (LOCKSTEP_TIMEOUT_S if self.clock == "lockstep" else self.period_s)
        with self._reply:
            self.send_demand(packet)
            while True:
                latest = self._latest
                if latest is not None and latest[0].sequence == self.sequence:
                    break
                remaining = deadline - time.perf_counter()
                if remaining <= 0 or not self._alive.is_set():
                    if self.clock == "lockstep":
                        self.stats.lost += 1
                    else:
                        self.stats.late += 1
                        self.stats.late_steps.append(self.sequence)
                    return self._hold("late")
                self._reply.wait(remaining)
        report, received = latest
        self.stats.wake_s.append(time.perf_counter() - received)
        self.stats.latencies_s.append(received - sent)
        self.stats.fallbacks += bool(report.status_flags & wire.StatusFlags.FALLBACK)
        self.stats.deadline_misses += bool(report.status_flags & wire.StatusFlags.DEADLINE_MISS)
        result = report.to_result(self.vehicle.m)
        self.last_command = result.command_rad.copy()
        return result
