"""The allocator daemon's Zenoh shell around :class:`~mpca.service.monitor.StepMonitor` (DESIGN.md §5-§7).

Subscribes to ``mpca/<id>/demand`` and ``mpca/<id>/failure``; publishes ``mpca/<id>/surfaces`` (one per
answered demand, and one per period while STALE) and ``mpca/<id>/status`` (5 Hz); declares the liveliness
token ``mpca/<id>/alive/allocator`` and the queryable ``mpca/<id>/config`` (the vehicle and settings as
JSON). Zenoh's callbacks only queue the bytes with their arrival time; one step thread parses, allocates and
publishes, so the solvers never run on Zenoh's threads, and the collector runs only while that thread idles.
Bad input of any kind is counted by cause and logged at most once per cause per second; the last good
command stays in force.
"""
from __future__ import annotations

import dataclasses
import gc
import json
import logging
import math
import queue
import threading
import time

import numpy as np

from mpca.schemas import keys, wire

from .monitor import STALE_PERIODS, Method, RejectCause, StatusFlags, StepMonitor

log = logging.getLogger("mpca.allocator")

STATUS_PERIOD_S = 0.2      # allocator status at 5 Hz (DESIGN.md §5)
QUEUE_DEPTH = 64           # demand packets waiting; beyond this the oldest is dropped (and counted)
GC_EVERY_STEPS = 50        # a young-generation collection while idle, every this many steps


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


class PacketServer:
    """Bytes in, outcomes and bytes out: the daemon's per-packet logic without transport, so that the
    in-process wire link of the simulator runs exactly what the daemon runs."""

    def __init__(self, monitor: StepMonitor):
        self.monitor, self.m = monitor, monitor.vehicle.m
        self._log = RateLimitedLog(log)

    def demand(self, data: bytes, arrival_s: float):
        """Parse, check and allocate one demand packet; None when it is rejected (counted and logged)."""
        try:
            packet = wire.decode_demand(wire.parse_packet(data), self.m)
        except wire.WireError as err:
            cause = RejectCause(int(err.cause))
            self.monitor.reject(cause, is_demand=True)
            self._log.warning(f"demand:{cause.name}", f"demand rejected ({cause.name}): {err}")
            return None
        self.last_packet = packet
        previous = self.monitor.last_sequence
        started = time.perf_counter()
        outcome = self.monitor.step(packet.demand, packet.run_id, packet.sequence, arrival_s,
                                    lockstep=packet.lockstep, new_run=packet.new_run, time_usec=packet.time_usec)
        if outcome is not None and outcome.flags & StatusFlags.DEADLINE_MISS:
            self._log.warning("step:DEADLINE_MISS", f"deadline miss at sequence {outcome.sequence}: "
                              f"{outcome.compute_time_s * 1e3:.1f} ms ({(started - arrival_s) * 1e3:.1f} ms queued), "
                              f"answered by {outcome.method.name}")
        if outcome is None:
            self._log.warning("demand:SEQUENCE_BACKWARDS",
                              f"demand rejected (SEQUENCE_BACKWARDS): sequence {packet.sequence} after {previous}")
        return outcome

    def failure(self, data: bytes) -> None:
        """Parse and apply a failure packet (counted and logged when rejected)."""
        try:
            for message in wire.parse_packet(data):
                _, failure = wire.decode_failure(message, self.m)
                self.monitor.set_failure(failure)
                log.warning("failure reported: surface %d (%s) %s", failure.surface,
                            self.monitor.vehicle.surfaces[failure.surface].name, failure.kind.name)
        except wire.WireError as err:
            cause = RejectCause(int(err.cause))
            self.monitor.reject(cause, is_demand=False)
            self._log.warning(f"failure:{cause.name}", f"failure report rejected ({cause.name}): {err}")

    @staticmethod
    def commands_packet(outcome) -> bytes:
        return wire.encode_commands(wire.CommandsReport(
            time_usec=outcome.time_usec, run_id=outcome.run_id, sequence=outcome.sequence,
            command_rad=tuple(outcome.command_rad), unallocated=tuple(outcome.unallocated),
            saturation=tuple(int(x) for x in outcome.saturation), method=int(outcome.method),
            status_flags=int(outcome.flags), iterations=min(outcome.iterations, 0xFFFF),
            compute_time_us=int(outcome.compute_time_s * 1e6)))

    def status_packet(self) -> bytes:
        c, (p50, p99) = self.monitor.counters, self.monitor.compute_percentiles_us()
        return wire.encode_status(wire.StatusReport(
            time_usec=int(time.time() * 1e6), steps=c.steps, received=c.received, answered=c.answered,
            rejected=c.rejected, rejected_by_cause=tuple(c.rejected_by_cause), deadline_misses=c.deadline_misses,
            fallbacks=c.fallbacks, stale_holds=c.stale_holds, compute_p50_us=p50, compute_p99_us=p99,
            failure_mask=self.monitor.failure_mask, method=int(self.monitor.primary_method)))


class AllocatorDaemon:
    """One vehicle's allocator service: one step thread behind any number of transports.

    Transports (:class:`ZenohTransport`, ``mpca.service.mavlink_endpoint.MavlinkEndpoint``) hand demand packets
    to :meth:`submit_demand` with a ``reply(outcome)`` callable, and anything that must touch the allocators
    (a failure report) to :meth:`submit_call`; both only queue and return. The step thread runs the calls
    first, then the demand, and replies on the transport the demand came from. Each transport also gets the
    5 Hz status (``publish_status(packet)``) and the STALE holds (``publish_stale(outcome)``).
    """

    def __init__(self, monitor: StepMonitor, period_s: float = 0.02, telemetry=None):
        self.monitor, self.period_s, self.telemetry = monitor, period_s, telemetry
        self.server = PacketServer(monitor)
        self.transports: list = []
        self._queue: queue.Queue = queue.Queue(maxsize=QUEUE_DEPTH)
        self._calls: queue.SimpleQueue = queue.SimpleQueue()   # never bounded, never dropped
        self._enqueue_lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.last_demand_s: float | None = None
        self.dropped = 0

    # -- what transports call (from their own threads) ----------------------------------------------
    def submit_demand(self, data: bytes, arrival_s: float, reply) -> None:
        self._enqueue(("demand", data, arrival_s, reply))

    def submit_call(self, call) -> None:
        """Run ``call()`` on the step thread before the next demand (failure reports: they are never dropped)."""
        self._calls.put(call)
        try:
            self._queue.put_nowait(("wake", b"", 0.0, None))
        except queue.Full:   # the step thread is busy and runs the calls before its next demand
            pass

    def _enqueue(self, item) -> None:
        with self._enqueue_lock:   # transports call back from several threads
            while True:
                try:
                    self._queue.put_nowait(item)
                    return
                except queue.Full:   # keep the newest: a stale demand is worth less than a fresh one
                    try:
                        dropped = self._queue.get_nowait()
                    except queue.Empty:
                        continue
                    if dropped[0] == "demand":
                        self.monitor.reject(RejectCause.OTHER, is_demand=True)
                        self.dropped += 1
                        self.server._log.warning("demand:DROPPED", f"demand queue full ({QUEUE_DEPTH}): the "
                                                 "oldest demand was dropped, counted as rejected (OTHER)")

    # -- life cycle -----------------------------------------------------------------------------------
    def start(self, transports) -> None:
        """Warm up, start the threads, then the transports (each announces itself when ready)."""
        self.monitor.warm_up()
        for target in (self._step_loop, self._status_loop):
            thread = threading.Thread(target=target, name=target.__name__, daemon=True)
            thread.start()
            self._threads.append(thread)
        for transport in transports:
            transport.start(self)
            self.transports.append(transport)
        log.info("serving: %s, budget %.1f ms, on %s", self.monitor.primary_method.name,
                 self.monitor.budget_s * 1e3, ", ".join(t.describe() for t in self.transports))

    def stop(self) -> None:
        """Stop the step and status threads first, then the transports (nothing publishes on a closed one)."""
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout=2.0)
        for transport in self.transports:
            transport.stop()
        if self.telemetry is not None:
            self.telemetry.close()
        c = self.monitor.counters
        log.info("stopped: %d steps, %d received, %d answered, %d rejected, %d deadline misses, %d fallbacks",
                 c.steps, c.received, c.answered, c.rejected, c.deadline_misses, c.fallbacks)

    # -- the step thread ----------------------------------------------------------------------------
    def _run_calls(self) -> None:
        while not self._calls.empty():
            self._calls.get()()

    def _step_loop(self) -> None:
        gc.disable()   # the step path allocates; collections happen only while idle
        steps_since_gc = 0
        stale_published_at = None
        while not self._stop.is_set():
            self._run_calls()
            try:
                kind, data, arrival, reply = self._queue.get(timeout=self.period_s)
            except queue.Empty:
                gc.collect(0)
                steps_since_gc = 0
                now = time.perf_counter()
                if self.last_demand_s is not None and now - self.last_demand_s > STALE_PERIODS * self.period_s:
                    if stale_published_at is None or now - stale_published_at >= self.period_s:
                        if stale_published_at is None:
                            log.warning("no demand for %d periods: holding the last command (STALE)", STALE_PERIODS)
                        outcome = self.monitor.stale(now)
                        for transport in self.transports:
                            transport.publish_stale(outcome)
                        stale_published_at = now
                continue
            if kind == "demand":
                self._run_calls()   # a failure reported before this demand applies to it
                self.last_demand_s, stale_published_at = arrival, None
                outcome = self.server.demand(data, arrival)
                if outcome is not None:
                    reply(outcome)
                    if self.telemetry is not None:   # after the command is out
                        self._log_step(outcome)
                steps_since_gc += 1
            if steps_since_gc >= GC_EVERY_STEPS and self._queue.empty():
                gc.collect(0)
                steps_since_gc = 0
        gc.enable()

    def _log_step(self, outcome) -> None:
        """Hand the step's demand, preview and MPCA target (y^r one step ahead) to the Rerun telemetry."""
        packet, primary = self.server.last_packet, self.monitor.primary
        demand = packet.demand
        preview_1 = demand.preview[0] if demand.preview is not None and len(demand.preview) else demand.y_des
        target_1, iterations = np.full(3, np.nan), (outcome.iterations, 0)
        target = getattr(primary, "last_target", None)
        configured = getattr(primary, "_configured", None)
        if target is not None and configured is not None and outcome.method == Method.MPCA:
            _, x_ref = primary.target.unpack(target.z)
            target_1 = configured["g"] @ x_ref[0][:self.monitor.vehicle.m]
            tracking = primary.last_tracking
            iterations = (target.iterations, tracking.iterations if tracking is not None else 0)
        self.telemetry.step(outcome.run_id, outcome.time_usec, outcome.sequence, demand.y_des, preview_1, target_1,
                            iterations, outcome.compute_time_s, outcome.method.name)

    def _status_loop(self) -> None:
        while not self._stop.wait(STATUS_PERIOD_S):
            packet = self.server.status_packet()
            for transport in self.transports:
                transport.publish_status(packet)


class ZenohTransport:
    """The daemon on Zenoh: ``mpca/<id>/{demand,failure}`` in, ``mpca/<id>/{surfaces,status}`` out, the
    liveliness token ``mpca/<id>/alive/allocator`` (declared last: ready to serve) and ``mpca/<id>/config``."""

    def __init__(self, session, vehicle_id: str, config_json: dict | None = None):
        self.session, self.vehicle_id = session, keys.validate_vehicle_id(vehicle_id)
        self.config_json = config_json or {}
        self._declared: list = []

    def describe(self) -> str:
        return f"Zenoh mpca/{self.vehicle_id}/*"

    def start(self, daemon: AllocatorDaemon) -> None:
        self.daemon, s, vid = daemon, self.session, self.vehicle_id
        self._surfaces = s.declare_publisher(keys.surfaces(vid))
        self._status = s.declare_publisher(keys.status(vid))
        self._declared += [
            s.declare_subscriber(keys.demand(vid), self._on_demand),
            s.declare_subscriber(keys.failure(vid), self._on_failure),
            s.declare_queryable(keys.config(vid), self._on_config_query),
            self._surfaces, self._status,
        ]
        self._declared.append(s.liveliness().declare_token(keys.alive_allocator(vid)))

    def stop(self) -> None:
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except Exception:   # the session may already be closed: nothing left to undeclare
                pass

    def _on_demand(self, sample) -> None:
        self.daemon.submit_demand(sample.payload.to_bytes(), time.perf_counter(), self.publish_commands)

    def _on_failure(self, sample) -> None:
        data = sample.payload.to_bytes()

        def apply() -> None:
            """Apply, then publish a status at once: its failure mask confirms the reconfiguration (a lockstep
            simulator waits for it, so failures and demands stay in order across the two topics)."""
            self.daemon.server.failure(data)
            self.publish_status(self.daemon.server.status_packet())

        self.daemon.submit_call(apply)

    def _on_config_query(self, query) -> None:
        query.reply(keys.config(self.vehicle_id), json.dumps(self.config_json))

    def publish_commands(self, outcome) -> None:
        self._surfaces.put(self.daemon.server.commands_packet(outcome))

    publish_stale = publish_commands

    def publish_status(self, packet: bytes) -> None:
        self._status.put(packet)


def config_document(vehicle, vehicle_id: str, method: str, budget_s: float, settings) -> dict:
    """What ``mpca/<id>/config`` answers: the loaded vehicle and settings, angles in degrees."""
    return {
        "id": vehicle_id, "method": method, "budget_ms": budget_s * 1e3, "vehicle": vehicle.name,
        "surfaces": [{"name": s.name, "group": s.group, "min_deg": math.degrees(s.min_rad),
                      "max_deg": math.degrees(s.max_rad), "rate_max_deg_s": math.degrees(s.rate_max_rad_s),
                      "zeta": s.zeta, "omega_n_rad_s": s.omega_n_rad_s} for s in vehicle.surfaces],
        "settings": json.loads(json.dumps(dataclasses.asdict(settings), default=str)),
    }
