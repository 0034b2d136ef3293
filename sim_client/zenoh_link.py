"""The simulator's allocator link over Zenoh: the closed loop of ``loop.run`` with the daemon on the wire.

Each ``step`` sends one demand bundle on ``mpca/<id>/demand`` and takes the command with the same sequence
number from ``mpca/<id>/surfaces``:

- ``lockstep``: waits for that command (the simulation is paced by the allocator: deterministic, faster
  than real time, and numerically identical to the in-process wire link);
- ``realtime``: paces the loop at the sample rate on the wall clock and waits at most one period; a command
  that has not arrived by then is counted late and the last one is held.

The link waits for the allocator's liveliness token before the first step. When the token goes away it holds
the last command (counted, reported once) and resumes as soon as the allocator is back.
"""
from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from schemas import keys, wire
from service.allocation.types import AllocationResult, Demand, Failure, FailureKind, SolveStatus

log = logging.getLogger("mpca.sim")

LOCKSTEP_TIMEOUT_S = 2.0   # lockstep: how long one command may take before the step counts as lost
METHOD_NAMES = {1: "mpca", 2: "moic", 3: "hold"}


@dataclass
class LinkStats:
    """What the link saw: latency from demand sent to command received, and what went wrong."""

    latencies_s: list[float] = field(default_factory=list)
    late: int = 0              # realtime: no command within the period (last one held)
    late_steps: list[int] = field(default_factory=list)
    lost: int = 0              # lockstep: no command within LOCKSTEP_TIMEOUT_S
    held_allocator_away: int = 0
    allocator_losses: int = 0
    fallbacks: int = 0
    deadline_misses: int = 0


class ZenohLink:
    """``step(demand) -> AllocationResult`` and ``set_failure`` over an open Zenoh session."""

    def __init__(self, session, vehicle, vehicle_id: str = "x40a", clock: str = "lockstep", period_s: float = 0.02,
                 run_id: int | None = None):
        if clock not in ("lockstep", "realtime"):
            raise ValueError(f"clock {clock!r}: expected 'lockstep' or 'realtime'")
        self.session, self.vehicle, self.vehicle_id, self.clock, self.period_s = \
            session, vehicle, vehicle_id, clock, period_s
        self.run_id = run_id if run_id is not None else int(time.time() * 1e3) & 0xFFFFFFFF
        self.sequence = -1
        self.stats = LinkStats()
        self.last_command = vehicle.preferred_rad.copy()
        self._expected_mask = 0
        self._reply = threading.Condition()
        self._latest: wire.CommandsReport | None = None
        self._alive = threading.Event()
        self._start_s: float | None = None
        self._publisher = session.declare_publisher(keys.demand(vehicle_id))
        self._failure_publisher = session.declare_publisher(keys.failure(vehicle_id))
        self._subscriber = session.declare_subscriber(keys.surfaces(vehicle_id), self._on_surfaces)
        self._failure_mask = None                     # as the allocator's last status reported it
        self._status_subscriber = session.declare_subscriber(keys.status(vehicle_id), self._on_status)
        self._liveliness = session.liveliness().declare_subscriber(keys.alive_allocator(vehicle_id),
                                                                   self._on_liveliness, history=True)
        self._token = session.liveliness().declare_token(keys.alive_sim(vehicle_id))

    # -- Zenoh callbacks ----------------------------------------------------------------------------
    def _on_surfaces(self, sample) -> None:
        try:
            messages = wire.parse_packet(sample.payload.to_bytes())
            report = wire.decode_commands(messages[0])
        except wire.WireError:
            return
        if report.run_id != self.run_id:
            return
        with self._reply:
            self._latest = (report, time.perf_counter())
            self._reply.notify_all()

    def _on_status(self, sample) -> None:
        try:
            report = wire.decode_status(wire.parse_packet(sample.payload.to_bytes())[0])
        except wire.WireError:
            return
        with self._reply:
            self._failure_mask = report.failure_mask
            self._reply.notify_all()

    def _on_liveliness(self, sample) -> None:
        if str(sample.kind).endswith("PUT"):
            if not self._alive.is_set() and self.sequence >= 0:
                log.warning("allocator %r is back: resuming", self.vehicle_id)
            self._alive.set()
        else:
            self._alive.clear()
            self.stats.allocator_losses += 1
            log.warning("allocator %r lost (liveliness): holding the last command", self.vehicle_id)
        with self._reply:
            self._reply.notify_all()

    # -- the link -----------------------------------------------------------------------------------
    def wait_for_allocator(self, timeout_s: float = 10.0) -> bool:
        return self._alive.wait(timeout_s)

    def allocator_config(self, timeout_s: float = 2.0) -> dict | None:
        """The allocator's ``mpca/<id>/config`` document (vehicle, actuators, settings), or None."""
        import json
        for reply in self.session.get(keys.config(self.vehicle_id), timeout=timeout_s):
            try:
                return json.loads(reply.ok.payload.to_bytes())
            except (AttributeError, ValueError):
                continue
        return None

    def model_mismatch(self, timeout_s: float = 2.0) -> str | None:
        """Why the allocator's actuator model differs from this simulator's vehicle, or None when it matches
        (the paper's allocator knows the actuators: a mismatch would make the comparison meaningless)."""
        config = self.allocator_config(timeout_s)
        if config is None:
            return f"allocator {self.vehicle_id!r} did not answer its config query"
        theirs = config.get("surfaces", [])
        if len(theirs) != self.vehicle.m:
            return f"allocator {self.vehicle_id!r} has {len(theirs)} surfaces, this vehicle {self.vehicle.m}"
        for mine, other in zip(self.vehicle.surfaces, theirs):
            if abs(mine.zeta - other["zeta"]) > 1e-9 or abs(mine.omega_n_rad_s - other["omega_n_rad_s"]) > 1e-9:
                return (f"allocator {self.vehicle_id!r} models {other['name']} with zeta {other['zeta']:g}, "
                        f"omega_n {other['omega_n_rad_s']:g} rad/s; this run needs {mine.zeta:g}, "
                        f"{mine.omega_n_rad_s:g}")
        return None

    def set_failure(self, failure: Failure) -> None:
        """Report a failure. In lockstep, wait until the allocator's status shows it in force: the failure
        and demand topics are not ordered with respect to each other, and the next demand must see it."""
        bit = 1 << failure.surface
        self._expected_mask = (self._expected_mask & ~bit) if failure.kind == FailureKind.NONE \
            else (self._expected_mask | bit)
        with self._reply:
            self._failure_publisher.put(wire.encode_failure(failure, run_id=self.run_id,
                                                            time_usec=int(time.time() * 1e6)))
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
            wake = self._start_s + self.sequence * self.period_s
            delay = wake - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        if not self._alive.is_set():
            self.stats.held_allocator_away += 1
            if self.clock == "lockstep":   # wait a little for a restarted allocator before holding
                self._alive.wait(LOCKSTEP_TIMEOUT_S)
            if not self._alive.is_set():
                return self._hold("allocator_away")
        packet = wire.encode_demand(demand, run_id=self.run_id, sequence=self.sequence,
                                    time_usec=int(self.sequence * self.period_s * 1e6),
                                    new_run=self.sequence == 0, lockstep=self.clock == "lockstep")
        sent = time.perf_counter()
        deadline = sent + (LOCKSTEP_TIMEOUT_S if self.clock == "lockstep" else self.period_s)
        with self._reply:
            self._publisher.put(packet)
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
        self.stats.latencies_s.append(received - sent)
        self.stats.fallbacks += bool(report.status_flags & 1)
        self.stats.deadline_misses += bool(report.status_flags & 2)
        self.last_command = np.asarray(report.command_rad[:self.vehicle.m], dtype=float)
        return AllocationResult(command_rad=self.last_command.copy(),
                                unallocated=np.asarray(report.unallocated, dtype=float),
                                saturation=np.asarray(report.saturation[:self.vehicle.m], dtype=np.uint8),
                                status=SolveStatus.SOLVED, iterations=report.iterations,
                                method=METHOD_NAMES.get(report.method, "unknown"),
                                compute_time_s=report.compute_time_us * 1e-6)

    def close(self) -> None:
        for entity in (self._token, self._liveliness, self._subscriber, self._status_subscriber, self._publisher,
                       self._failure_publisher):
            try:
                entity.undeclare()
            except Exception:   # already gone with the session
                pass
