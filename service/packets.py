"""The daemon's per-packet logic without a transport (``docs/design.md`` §5, §7): bytes in, outcomes and bytes out.

:class:`PacketServer` parses a demand packet with the one wire parser, hands the demand to the
:class:`~mpca.service.monitor.StepMonitor` and encodes the answer; failure packets reconfigure the monitor. Bad
input of any kind is counted by cause and logged at most once per cause per second (:class:`RateLimitedLog`); the
last good command stays in force. The simulator's in-process wire link runs exactly this, so a lockstep run over
a transport and one through the wire link give the same commands.
"""
from __future__ import annotations

import heapq
import logging
import math
import time


from mpca.schemas import wire
from mpca.schemas.contract import RejectCause, StatusFlags

from .monitor import RecentSamples, StepMonitor

log = logging.getLogger("mpca.allocator")
_FAILURE_UNCONFIRMED, _DEADLINE_MISS = int(StatusFlags.FAILURE_UNCONFIRMED), int(StatusFlags.DEADLINE_MISS)


class RateLimitedLog:
    """One log line per cause per second at most; the rest are counted and summarised."""

    def __init__(self, logger: logging.Logger, interval_s: float = 1.0, clock=time.monotonic):
        self.logger, self.interval_s, self.clock = logger, interval_s, clock
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def warning(self, cause: str, message: str) -> None:
        now = self.clock()
        if now - self._last.get(cause, -math.inf) >= self.interval_s:
            extra = self._suppressed.pop(cause, 0)
            self.logger.warning("%s%s", message, f" ({extra} more like it since the last report)" if extra else "")
            self._last[cause] = now
        else:
            self._suppressed[cause] = self._suppressed.get(cause, 0) + 1


class StageTimes:
    """How long each stage of the recent steps took (``wire.STAGES``: decode, allocate, encode, publish), over the
    last 500 steps (10 s at 50 Hz), and the slowest steps of the current run, each with its stages, the time its
    thread was on a CPU (the rest it waited: for the step lock, for a CPU, or, on a virtual machine, for the host), its
    wait for the step lock and who held that lock."""

    def __init__(self, keep: int = 500, slowest_kept: int = 5):
        self.samples = RecentSamples(len(wire.STAGES), keep)
        self.slowest_kept, self.run_id = slowest_kept, None
        self._slowest: list[tuple] = []   # a min-heap of (total s, sequence, stages s, on CPU s, lock wait s, holder)

    def add(self, arrival_s: float, decoded_s: float, answered_s: float, encoded_s: float, published_s: float,
            run_id: int | None = None, sequence: int = 0, on_cpu_s: float = math.nan, lock_wait_s: float = math.nan,
            held_by: str | None = None):
        stages = (decoded_s - arrival_s, answered_s - decoded_s, encoded_s - answered_s, published_s - encoded_s)
        self.samples.add(*stages)
        if run_id != self.run_id:
            self.run_id, self._slowest = run_id, []
        entry = (published_s - arrival_s, sequence, stages, on_cpu_s, lock_wait_s, held_by)
        if len(self._slowest) < self.slowest_kept:
            heapq.heappush(self._slowest, entry)
        elif entry[0] > self._slowest[0][0]:
            heapq.heapreplace(self._slowest, entry)

    def slowest(self) -> list[dict]:
        """The current run's slowest steps, slowest first: sequence, total and each stage (µs), the time on a CPU, the
        wait for the step lock (µs, part of decode) and who held the lock when the demand came (None: no one)."""
        return [{"sequence": sequence, "total_us": round(total * 1e6, 1), "on_cpu_us": round(on_cpu * 1e6, 1),
                 "lock_wait_us": round(lock_wait * 1e6, 1), "lock_held_by": held_by}
                | {name: round(value * 1e6, 1) for name, value in zip(wire.STAGES, stages)}
                for total, sequence, stages, on_cpu, lock_wait, held_by in sorted(self._slowest, reverse=True)]

    def percentiles_us(self, qs) -> list[tuple[int, ...]]:
        """Per percentile in ``qs``, the stages' values in µs (zeros before the first step)."""
        if not len(self.samples):
            return [(0,) * len(wire.STAGES) for _ in qs]
        return [tuple(int(v * 1e6) for v in row) for row in self.samples.percentiles(list(qs))]

    def summary(self) -> dict:
        """Per stage: p50, p99, p99.9 and max over the window, in µs, and the run's slowest steps (the daemon's
        timing query)."""
        if not len(self.samples):
            return {"steps": 0}
        p50, p99, p999, most = self.samples.percentiles([50, 99, 99.9, 100]) * 1e6
        stages = {name: {"p50_us": float(p50[i]), "p99_us": float(p99[i]), "p999_us": float(p999[i]),
                         "max_us": float(most[i])} for i, name in enumerate(wire.STAGES)}
        return {"steps": len(self.samples), "stages": stages, "slowest": self.slowest()}


class PacketServer:
    """Bytes in, outcomes and bytes out: the daemon's per-packet logic without transport, so that the
    in-process wire link of the simulator runs exactly what the daemon runs."""

    def __init__(self, monitor: StepMonitor):
        self.monitor, self.m = monitor, monitor.vehicle.m
        self.log = RateLimitedLog(log)
        self.stages = StageTimes()
        self.decoded_s = 0.0
        self.last_packet = None
        # where the surfaces were last measured, by any transport: a failure reported as "stuck where it is"
        # (MAVLink's servo STUCK) locks the surface there
        self.last_position = monitor.vehicle.preferred_rad.copy()

    def demand(self, data: bytes, arrival_s: float):
        """Parse, check and allocate one demand packet; None when it is rejected (counted and logged)."""
        entered = time.perf_counter()
        try:
            packet = wire.decode_demand_packet(data, self.m)
        except wire.WireError as err:
            cause = RejectCause(int(err.cause))
            self.monitor.reject(cause, is_demand=True)
            self.log.warning(f"demand:{cause.name}", f"demand rejected ({cause.name}): {err}")
            return None
        self.last_packet = packet
        self.decoded_s = started = time.perf_counter()
        outcome = self.monitor.step(packet.demand, packet.run_id, packet.sequence, arrival_s,
                                    lockstep=packet.lockstep, new_run=packet.new_run, time_usec=packet.time_usec,
                                    failure_mask=packet.failure_mask, checked=True)
        if outcome is None:
            cause, reason = self.monitor.rejection
            self.log.warning(f"demand:{cause.name}", f"demand rejected ({cause.name}): {reason}")
            if cause == RejectCause.RUN_BUSY:
                self.monitor.refusing_s += time.perf_counter() - entered
            return None
        if packet.demand.actuator_state is not None:   # measured by the run that owns the vehicle id
            self.last_position = packet.demand.actuator_state[:self.m].copy()
        flags = int(outcome.flags)   # plain int bit tests: an IntFlag's & makes a flag object (~1 µs each)
        if flags & _FAILURE_UNCONFIRMED:
            self.log.warning("step:FAILURE_UNCONFIRMED", f"run {packet.run_id} reports failures "
                             f"0x{packet.failure_mask:02x}, in force 0x{self.monitor.failure_mask:02x}: "
                             "answered FAILURE_UNCONFIRMED until the client re-sends them")
        elif flags & _DEADLINE_MISS:
            self.log.warning("step:DEADLINE_MISS", f"deadline miss at sequence {outcome.sequence}: "
                             f"{outcome.compute_time_s * 1e3:.1f} ms ({(started - arrival_s) * 1e3:.1f} ms queued), "
                             f"answered by {outcome.method.name}")
        return outcome

    def failure(self, data: bytes) -> None:
        """Parse and apply a failure packet (counted and logged when rejected); between runs, the next run's chain
        is prepared for it at once (:meth:`StepMonitor.make_spare`), so the first demand does not pay for that."""
        try:
            for message in wire.parse_packet(data):
                run_id, failure = wire.decode_failure(message, self.m)
                if not self.monitor.report_failure(run_id, failure):
                    self.log.warning("failure:RUN_BUSY", f"failure report rejected (RUN_BUSY): "
                                                         f"{self.monitor.rejection[1]}")
                    continue
                log.warning("failure reported: surface %d (%s) %s", failure.surface,
                            self.monitor.vehicle.surfaces[failure.surface].name, failure.kind.name)
        except wire.WireError as err:
            cause = RejectCause(int(err.cause))
            self.monitor.reject(cause, is_demand=False)
            self.log.warning(f"failure:{cause.name}", f"failure report rejected ({cause.name}): {err}")
        if self.monitor.active_run(self.monitor.clock()) is None:
            self.monitor.make_spare()

    @staticmethod
    def commands_packet(outcome) -> bytes:
        """The MPCA_SURFACE_COMMANDS frame of ``outcome``, encoded from its fields (no report object made)."""
        return wire.encode_commands_fields(outcome.time_usec, outcome.run_id, outcome.sequence, outcome.command_rad,
                                           outcome.unallocated, outcome.saturation, outcome.method, outcome.flags,
                                           min(outcome.iterations, 0xFFFF), int(outcome.compute_time_s * 1e6))

    def status_timing(self) -> tuple:
        """The recent steps' compute and stage percentiles (µs) the status reports: its costly part, which the
        daemon reads outside its step lock."""
        return self.monitor.compute_percentiles_us(), self.stages.percentiles_us((50, 99))

    def status_packet(self, timing: tuple | None = None) -> bytes:
        """The status message: the counters and failures in force now, with ``timing`` (:meth:`status_timing`,
        read now without it)."""
        c = self.monitor.counters
        (p50, p99), (stage_p50, stage_p99) = self.status_timing() if timing is None else timing
        return wire.encode_status(wire.StatusReport(
            time_usec=int(time.time() * 1e6), steps=c.steps, received=c.received, answered=c.answered,
            rejected=c.rejected, rejected_by_cause=tuple(c.rejected_by_cause), deadline_misses=c.deadline_misses,
            fallbacks=c.fallbacks, stale_holds=c.stale_holds, compute_p50_us=p50, compute_p99_us=p99,
            stage_p50_us=stage_p50, stage_p99_us=stage_p99,
            failure_mask=self.monitor.failure_mask, method=int(self.monitor.primary_method),
            active_run_id=self.monitor.active_run(self.monitor.clock()) or 0))
