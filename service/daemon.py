"""The allocator daemon (``docs/design.md`` §5-§7): one step thread around a
:class:`~mpca.service.packets.PacketServer`, behind any number of transports (``zenoh_transport``,
``mavlink_endpoint``).

Transports' callbacks only queue the bytes with their arrival time; the step thread parses, allocates and
replies, so the solvers never run on a transport's threads, and the collector runs only while that thread idles.
A status goes to every transport at 5 Hz; with no demand for 5 periods the last command is held and published
flagged STALE each period.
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

from mpca.schemas.contract import SAMPLE_PERIOD_S, RejectCause

from .monitor import STALE_PERIODS, StepMonitor
from .packets import PacketServer

log = logging.getLogger("mpca.allocator")

STATUS_PERIOD_S = 0.2      # allocator status at 5 Hz
QUEUE_DEPTH = 64           # demand packets waiting; beyond this the oldest is dropped (and counted)
GC_EVERY_STEPS = 50        # a young-generation collection while idle, every this many steps


class AllocatorDaemon:
    """One vehicle's allocator service: one step thread behind any number of transports.

    Transports (:class:`ZenohTransport`, ``mpca.service.mavlink_endpoint.MavlinkEndpoint``) hand demand packets
    to :meth:`submit_demand` with a ``reply(outcome)`` callable, and anything that must touch the allocators
    (a failure report) to :meth:`submit_call`; both only queue and return. The step thread runs the calls
    first, then the demand, and replies on the transport the demand came from. Each transport also gets the
    5 Hz status (``publish_status(packet)``) and the STALE holds (``publish_stale(outcome)``).
    """

    def __init__(self, monitor: StepMonitor, period_s: float = SAMPLE_PERIOD_S, telemetry=None):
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
                        self.server.log.warning("demand:DROPPED", f"demand queue full ({QUEUE_DEPTH}): the "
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
        """Hand the step's demand, preview and the primary's own plan one step ahead to the Rerun telemetry."""
        demand, primary = self.server.last_packet.demand, self.monitor.chain.primary
        preview_1 = demand.preview[0] if demand.preview is not None and len(demand.preview) else demand.y_des
        planned, iterations = primary.diagnostics() if outcome.method == self.monitor.primary_method else (None, None)
        target_1 = np.full(3, np.nan) if planned is None else planned
        iterations = (outcome.iterations, 0) if iterations is None else iterations
        self.telemetry.step(outcome.run_id, outcome.time_usec, outcome.sequence, demand.y_des, preview_1, target_1,
                            iterations, outcome.compute_time_s, outcome.method.name)

    def _status_loop(self) -> None:
        while not self._stop.wait(STATUS_PERIOD_S):
            packet = self.server.status_packet()
            for transport in self.transports:
                transport.publish_status(packet)


def config_document(vehicle, vehicle_id: str, method: str, budget_s: float, settings) -> dict:
    """What ``mpca/<id>/config`` answers: the loaded vehicle and settings, angles in degrees."""
    return {
        "id": vehicle_id, "method": method, "budget_ms": budget_s * 1e3, "vehicle": vehicle.name,
        "surfaces": [{"name": s.name, "group": s.group, "min_deg": math.degrees(s.min_rad),
                      "max_deg": math.degrees(s.max_rad), "rate_max_deg_s": math.degrees(s.rate_max_rad_s),
                      "zeta": s.zeta, "omega_n_rad_s": s.omega_n_rad_s} for s in vehicle.surfaces],
        "settings": json.loads(json.dumps(dataclasses.asdict(settings), default=str)),
    }
