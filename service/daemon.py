"""The allocator daemon (``docs/design.md`` §5-§7): a :class:`~mpca.service.packets.PacketServer` behind any number
of transports (``zenoh_transport``, ``mavlink_endpoint``).

A transport's callback runs the step itself (:meth:`AllocatorDaemon.serve_demand`) under one lock that also
orders failure reports and commands; a watchdog thread publishes the status to every transport at 5 Hz and, when
the active run's demands stop for 5 periods, holds the last command and publishes it flagged STALE each period
(the percentiles of the recent steps it reports are taken outside the step lock). A rehearsal thread
(``rehearsal``) runs each real-time step once more on a shadow chain shortly before the next demand is due.
"""
from __future__ import annotations

import dataclasses
import gc
import json
import logging
import math
import sys
import threading
import time

import numpy as np

from mpca.schemas.contract import SAMPLE_PERIOD_S

from .monitor import STALE_PERIODS, StepMonitor
from .packets import PacketServer
from .rehearsal import REHEARSAL_LEAD_S, MachineLoad, Rehearsal

log = logging.getLogger("mpca.allocator")

STATUS_PERIOD_S = 0.2      # allocator status at 5 Hz
GC_EVERY_STEPS = 50        # a young-generation collection after the answer, every this many steps
GC_OLDER_EVERY = 10        # every this many of those, the next generation too (a full one after 100 young ones)


class StepLock:
    """The step lock (``with`` it), noting who holds it: the thread's name and the function that took it, so that a
    demand that had to wait for it can say what held it up (the slowest steps of the timing query)."""

    def __init__(self):
        self._lock = threading.Lock()
        self.holder: str | None = None

    def __enter__(self):
        self._lock.acquire()
        self.holder = f"{threading.current_thread().name}: {sys._getframe(1).f_code.co_name}"
        return self

    def __exit__(self, *exc):
        self.holder = None
        self._lock.release()


class InTurn:
    """Packets sent in the order they were made, each made under the step lock with a turn (:meth:`turn`) and sent
    after it (:meth:`send`), so that no one holds the step lock while a publication is on its way out."""

    def __init__(self):
        self._changed = threading.Condition()
        self._given = self._sent = 0

    def turn(self) -> int:
        """The next turn (under the step lock: turns follow the order in which the packets were made)."""
        self._given += 1
        return self._given - 1

    def send(self, turn: int, packet: bytes, publishers) -> None:
        """``packet`` to each of ``publishers`` once the packets of every earlier turn are out."""
        with self._changed:
            self._changed.wait_for(lambda: self._sent == turn)
            try:
                for publish in publishers:
                    publish(packet)
            finally:
                self._sent += 1
                self._changed.notify_all()

    def wait_all_sent(self, timeout_s: float) -> bool:
        """Whether every packet given a turn is out, waiting up to ``timeout_s`` for it."""
        with self._changed:
            return self._changed.wait_for(lambda: self._sent == self._given, timeout_s)


class AllocatorDaemon:
    """One vehicle's allocator service behind any number of transports.

    A transport (``ZenohTransport``, ``MavlinkEndpoint``) calls :meth:`serve_demand` from the thread it delivers
    the packet on (zenoh-python's callback thread, the endpoint's receiving thread), with a ``reply(outcome,
    packet)`` callable: the step runs right there and the answer goes back before the call returns, so no thread of
    the daemon's own has to be woken between arrival and answer. A failure report goes through
    :meth:`failure`, anything else that touches the allocators (a command) through :meth:`run`. One lock orders
    them: a failure reported before a demand applies to it. A watchdog thread publishes the 5 Hz status and, with no
    demand for ``STALE_PERIODS`` periods, holds the last command and publishes it flagged STALE once a period; while
    no run is active it also finishes the next run's chain (:meth:`_finish_spare_between_runs`).

    The collector is frozen after the warm-up (what set-up made is never scanned again) and runs only right
    after an answer is out, a young-generation pass every ``GC_EVERY_STEPS`` steps, the middle generation with
    every ``GC_OLDER_EVERY``-th and all of them with every ``GC_OLDER_EVERY``²-th (1 s, 10 s and 100 s at 50 Hz),
    so that garbage in reference cycles that outlived a young pass is still reclaimed.
    """

    def __init__(self, monitor: StepMonitor, period_s: float = SAMPLE_PERIOD_S, telemetry=None,
                 rehearsal_lead_s: float | None = REHEARSAL_LEAD_S):
        """``rehearsal_lead_s``: rehearse each real-time step this long before the next demand is due
        (``rehearsal``); None: never."""
        self.monitor, self.period_s, self.telemetry = monitor, period_s, telemetry
        self.server = PacketServer(monitor)
        self.transports: list = []
        self._lock = StepLock()
        self._statuses = InTurn()   # statuses made under the step lock go out in that order, after it
        self._waiting = False   # a demand waits for the step lock: a rehearsal holding it gives way
        self.load = MachineLoad()   # busy CPUs: no rehearsal
        self.rehearsal = None if rehearsal_lead_s is None else Rehearsal(
            monitor, self._lock, lambda: self._waiting, self.load, rehearsal_lead_s, period_s)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._steps_since_gc = self._collections = 0
        self.last_demand_s: float | None = None
        self._stale_published_s: float | None = None

    # -- what transports call (from their own threads) ----------------------------------------------
    def serve_demand(self, data: bytes, arrival_s: float, reply) -> None:
        """Parse, check, allocate, encode and ``reply(outcome, packet)`` on this thread (nothing when the demand
        is rejected), timing each stage."""
        on_cpu, entered, held_by = time.thread_time(), time.perf_counter(), self._lock.holder
        self._waiting = True
        with self._lock:
            self._waiting = False
            locked = time.perf_counter()
            server = self.server
            outcome = server.demand(data, arrival_s)
            if outcome is not None:   # only the run that owns the vehicle id keeps it from going stale
                self.last_demand_s, self._stale_published_s = arrival_s, None
                answered = time.perf_counter()
                packet = server.commands_packet(outcome)
                encoded = time.perf_counter()
                reply(outcome, packet)
                published = time.perf_counter()
                server.stages.add(arrival_s, server.decoded_s, answered, encoded, published, outcome.run_id,
                                  outcome.sequence, time.thread_time() - on_cpu, locked - entered, held_by)
                if self.rehearsal is not None and not server.last_packet.lockstep:
                    self.rehearsal.noted(data, outcome.run_id, outcome.sequence, arrival_s)
            self._after_step(outcome)

    def run(self, call):
        """``call()`` under the step lock (commands, inputs refused and counted), and its result."""
        with self._lock:
            return call()

    def failure(self, data: bytes, confirm) -> None:
        """A failure packet, applied under the step lock, then ``confirm(status packet)`` at once, the status made
        under the lock and sent after it (in turn with the others): its failure mask confirms the reconfiguration (a
        lockstep simulator waits for it, so failures and demands stay in order across the two topics). Between runs
        the next run's chain is prepared for the report first (:meth:`PacketServer.failure`): a client's first demand
        comes right behind the confirmation."""
        with self._lock:
            self.server.failure(data)
            packet, turn = self.server.status_packet(), self._statuses.turn()
        self._statuses.send(turn, packet, (confirm,))

    def _after_step(self, outcome) -> None:
        """What may wait until the answer is out: the allocators' preparation for the next step (a refresh of
        G), the telemetry row and, now and then, a young collection."""
        if outcome is not None:
            self.monitor.prepare_next()
            if self.telemetry is not None:
                self._log_step(outcome)
        self._steps_since_gc += 1
        if self._steps_since_gc >= GC_EVERY_STEPS:
            self._collections += 1
            older = self._collections % GC_OLDER_EVERY == 0
            gc.collect(2 if older and self._collections % GC_OLDER_EVERY ** 2 == 0 else 1 if older else 0)
            self._steps_since_gc = 0

    def timing(self) -> dict:
        """The recent steps' stage percentiles (µs) and the monitor's compute percentiles: the timing query."""
        p50, p99 = self.monitor.compute_percentiles_us()
        timing = self.server.stages.summary() | {"compute_p50_us": p50, "compute_p99_us": p99}
        if self.rehearsal is not None:
            timing["rehearsals"] = self.rehearsal.counts()
        return timing

    # -- life cycle -----------------------------------------------------------------------------------
    def start(self, transports) -> None:
        """Warm up, freeze the collector, start the watchdog, then the transports (each announces itself)."""
        self.monitor.warm_up()
        self.monitor.make_spare()    # the second run's chain, ready before the first demand
        if self.rehearsal is not None:
            self.rehearsal.start()
        gc.collect()
        gc.freeze()
        gc.disable()
        thread = threading.Thread(target=self._watch, name="watchdog", daemon=True)
        thread.start()
        self._threads.append(thread)
        for transport in transports:
            transport.start(self)
            self.transports.append(transport)
        log.info("serving: %s, budget %.1f ms, on %s", self.monitor.primary_method.name,
                 self.monitor.budget_s * 1e3, ", ".join(t.describe() for t in self.transports))

    def stop(self) -> None:
        """Stop the watchdog, then the transports (nothing publishes on a closed one), under the step lock."""
        self._stop.set()
        if self.rehearsal is not None:
            self.rehearsal.stop()
        for thread in self._threads:
            thread.join(timeout=2.0)
        with self._lock:
            self._statuses.wait_all_sent(2.0)   # no status on its way out
            for transport in self.transports:
                transport.stop()
        gc.enable()
        if self.telemetry is not None:
            self.telemetry.close()
        c = self.monitor.counters
        log.info("stopped: %d steps, %d received, %d answered, %d rejected, %d deadline misses, %d fallbacks",
                 c.steps, c.received, c.answered, c.rejected, c.deadline_misses, c.fallbacks)

    # -- the watchdog ---------------------------------------------------------------------------------
    def _watch(self) -> None:
        next_status = time.perf_counter() + STATUS_PERIOD_S
        while not self._stop.wait(self.period_s):
            self.load.sample()
            if self._demands_stopped(time.perf_counter()):   # while demands come, the lock is not taken
                with self._lock:
                    self._hold_if_stale(time.perf_counter())
            self._finish_spare_between_runs()   # before a status can tell a client the vehicle id is free
            if time.perf_counter() >= next_status:   # the percentiles outside the step lock: no demand waits for them
                next_status += STATUS_PERIOD_S
                self.publish_status(self.server.status_timing())

    def publish_status(self, timing: tuple) -> None:
        """The status, made under the step lock (what it reports is one moment's) and published after it (a
        publication under it, preempted on a busy machine, once held a demand up for 46 ms)."""
        with self._lock:
            packet, turn = self.server.status_packet(timing), self._statuses.turn()
        self._statuses.send(turn, packet, [transport.publish_status for transport in self.transports])

    def _finish_spare_between_runs(self) -> None:
        """While no run is active, the next run's chain, a piece at a time under the step lock: made (a run has
        taken the last one) or prepared again (a failure was reported during the run), before the status that tells
        a client the vehicle id is free. Never while a run is active: a piece takes 4-18 ms here at idle, 10-33 beside
        busy processes, and Python cannot stop it when the next demand comes (run after real-time answers beside 2
        burners, pieces made the 2nd-5th demands of three runs in eight late)."""
        while self.monitor.spare_due and not self._stop.is_set():
            with self._lock:   # asked again under the lock: a run's first answer, just given, makes it active
                if self.monitor.active_run(time.perf_counter()) is not None:
                    return
                self.monitor.advance_spare()

    def _demands_stopped(self, now: float) -> bool:
        """Whether no demand has come for ``STALE_PERIODS`` periods (read without the step lock: the watchdog takes
        it only then, so that beside busy processes it is not preempted holding it while demands come)."""
        return self.last_demand_s is not None and now - self.last_demand_s > STALE_PERIODS * self.period_s

    def _hold_if_stale(self, now: float) -> None:
        """Publish the STALE hold when it is due (the run has gone stale: the monitor's ``active_run``, which does
        not count the time spent refusing other runs' demands)."""
        if not self._demands_stopped(now) or self.monitor.active_run(now) is not None:
            return
        if self._stale_published_s is not None and now - self._stale_published_s < 0.999 * self.period_s:
            return
        if self._stale_published_s is None:
            log.warning("no demand for %d periods: holding the last command (STALE)", STALE_PERIODS)
        outcome = self.monitor.stale(now)
        for transport in self.transports:
            transport.publish_stale(outcome)
        self._stale_published_s = now

    def _log_step(self, outcome) -> None:
        """Hand the step's demand, preview and the primary's own plan one step ahead to the Rerun telemetry."""
        demand, primary = self.server.last_packet.demand, self.monitor.chain.primary
        preview_1 = demand.preview[0] if demand.preview is not None and len(demand.preview) else demand.y_des
        planned, iterations = primary.diagnostics() if outcome.method == self.monitor.primary_method else (None, None)
        target_1 = np.full(3, np.nan) if planned is None else planned
        iterations = (outcome.iterations, 0) if iterations is None else iterations
        self.telemetry.step(outcome.run_id, outcome.time_usec, outcome.sequence, demand.y_des, preview_1, target_1,
                            iterations, outcome.compute_time_s, outcome.method.name)


def config_document(vehicle, vehicle_id: str, method: str, budget_s: float, settings) -> dict:
    """What ``mpca/<id>/config`` answers: the loaded vehicle and settings, angles in degrees."""
    return {
        "id": vehicle_id, "method": method, "budget_ms": budget_s * 1e3, "vehicle": vehicle.name,
        "surfaces": [{"name": s.name, "group": s.group, "min_deg": math.degrees(s.min_rad),
                      "max_deg": math.degrees(s.max_rad), "rate_max_deg_s": math.degrees(s.rate_max_rad_s),
                      "zeta": s.zeta, "omega_n_rad_s": s.omega_n_rad_s} for s in vehicle.surfaces],
        "settings": json.loads(json.dumps(dataclasses.asdict(settings), default=str)),
    }
