"""Rehearsing the step before a real-time demand arrives (``docs/design.md`` §6).

A real-time client sends a demand every period; between two, the allocator sleeps for ~18 ms, and on a shared
machine (a virtual CPU that halts while idle, another tenant on the same core) the code and data of the step are
evicted from the caches meanwhile: the first step after the pause runs 2-3× slower than the same step back to back.
The daemon therefore runs the whole per-packet path once more shortly before the next demand is due: the last
demand's bytes through a shadow :class:`~mpca.service.packets.PacketServer` (a :class:`ShadowMonitor`: its own
chain, the live failures), decoded, allocated and encoded, its answer thrown away. The live chain is never touched,
so commands do not depend on rehearsals; a lockstep run is never rehearsed (its demands come back to back, the
caches stay warm).

:class:`ArrivalForecast` (pure) says when the next demand is due: a real-time client sends sequence k at
t0 + k·period on its own clock, and the transit only ever adds delay, so the earliest recent arrival less its
sequence's share gives t0. :class:`Rehearsal` is the thread that sleeps until ``lead_s`` before that time and
rehearses under the step lock, giving way at once to a demand that is waiting for the lock; when the live failures
have changed since the shadow's last rehearsal it rehearses at once, right after the answer, since the shadow then
reconfigures (milliseconds: just before the next demand, that held the demand up by 2.7-11 ms), and a rehearsal
due just before a demand that finds new failures is dropped. It does not rehearse while the machine is busy
(:class:`MachineLoad`, which the daemon's watchdog samples from /proc/stat): on CPUs that other processes keep busy,
the step's caches are not the bottleneck, and a rehearsal preempted while it holds the step lock would hold the
demand up.
"""
from __future__ import annotations

import logging
import threading
import time
from collections import deque

from mpca.schemas.contract import SAMPLE_PERIOD_S, Failure, FailureKind

from .monitor import StepMonitor
from .packets import PacketServer, RateLimitedLog

REHEARSAL_LEAD_S = 0.002   # how long before the next demand is due the rehearsal starts (measured best, §6)
FORECAST_KEEP = 50         # arrivals (1 s at 50 Hz) whose earliest gives the client's clock
LATE_SLACK_S = 0.0005      # a rehearsal woken this much after its time is dropped (it would meet the demand)
IDLE_SHARE_MIN = 0.25      # rehearse only while the CPUs were idle at least this share of the last second
CPU_SAMPLE_S = 1.0
PROC_STAT = "/proc/stat"


def cpu_fields(stat_text: str) -> list[int]:
    """All CPUs' user, nice, system, idle, iowait, irq, softirq and steal jiffies from the text of /proc/stat (its
    first line; guest time is counted in user already)."""
    return [int(v) for v in stat_text.split("\n", 1)[0].split()[1:9]]


def cpu_times(stat_text: str) -> tuple[int, int]:
    """(idle, total) jiffies of all CPUs (:func:`cpu_fields`); idle includes iowait."""
    fields = cpu_fields(stat_text)
    return fields[3] + fields[4], sum(fields)


def idle_share(before: tuple[int, int], after: tuple[int, int]) -> float:
    """The share of the CPUs' time spent idle between two :func:`cpu_times` samples (1.0 when no time passed)."""
    total = after[1] - before[1]
    return 1.0 if total <= 0 else (after[0] - before[0]) / total


class MachineLoad:
    """Whether the machine is busy: its CPUs idle less than :data:`IDLE_SHARE_MIN` of the last second (/proc/stat,
    read at most once a second by :meth:`sample`, which the daemon's watchdog calls). On busy CPUs, a rehearsal
    between two demands does more harm than good: preempted while it holds the step lock and the interpreter lock,
    it holds up the next demand until the scheduler runs it again (up to a tick, 4 ms here); beside 2 burners on 2
    CPUs the real-time p99 with rehearsals was worse by 1.3 ms on average over six pairs of flights. Until a second
    has been measured it counts as busy; where /proc/stat cannot be read, as idle."""

    def __init__(self):
        self.busy = True
        self._last: tuple[float, tuple[int, int]] | None = None   # (perf_counter, cpu_times) of the last sample

    def sample(self) -> None:
        now = time.perf_counter()
        last = self._last
        if last is not None and now - last[0] < CPU_SAMPLE_S:
            return
        try:
            with open(PROC_STAT) as stat:
                sample = cpu_times(stat.read())
        except (OSError, ValueError, IndexError):
            self.busy = False
            return
        if last is not None:
            self.busy = idle_share(last[1], sample) < IDLE_SHARE_MIN
        self._last = (now, sample)


class ArrivalForecast:
    """When the next demand of one real-time run is due, from its recent (sequence, arrival) pairs."""

    def __init__(self, period_s: float = SAMPLE_PERIOD_S, keep: int = FORECAST_KEEP):
        self.period_s = period_s
        self._offsets: deque[float] = deque(maxlen=keep)   # arrival - sequence · period, one per demand
        self.run_id: int | None = None
        self.sequence: int | None = None

    def add(self, run_id: int, sequence: int, arrival_s: float) -> None:
        """A demand of ``run_id`` with ``sequence`` arrived at ``arrival_s``; another run, or a sequence that does
        not go forward (a restarted client), starts the forecast afresh."""
        if run_id != self.run_id or self.sequence is None or sequence <= self.sequence:
            self._offsets.clear()
            self.run_id = run_id
        self.sequence = sequence
        self._offsets.append(arrival_s - sequence * self.period_s)

    def next_s(self) -> float | None:
        """The earliest time the next sequence can arrive (the earliest recent offset: the client's clock plus
        the least transit seen); None before any demand."""
        if not self._offsets:
            return None
        return min(self._offsets) + (self.sequence + 1) * self.period_s


class ShadowMonitor(StepMonitor):
    """The monitor rehearsals run on: one chain for good, and no run refused. A new run keeps the chain as it is
    (what a rehearsal computes is thrown away, and a fresh chain would be set up, milliseconds of work that holds
    the interpreter lock, just before a demand)."""

    def _new_run(self, run_id: int) -> None:
        self.run_id, self.last_sequence, self._fresh = run_id, None, False
        self.last_command = self.vehicle.preferred_rad.copy()

    def refuses_run(self, run_id: int, now_s: float) -> bool:
        return False


class Rehearsal:
    """The rehearsal thread of one daemon: :meth:`noted` after each answered real-time demand (under the step
    lock), :meth:`start` / :meth:`stop` with the daemon."""

    def __init__(self, monitor: StepMonitor, lock: threading.Lock, waiting, load: MachineLoad,
                 lead_s: float = REHEARSAL_LEAD_S, period_s: float = SAMPLE_PERIOD_S):
        """``monitor``: the live one (its failures are mirrored); ``lock``: the step lock; ``waiting()``: whether
        a demand is waiting for that lock (a rehearsal gives way between its stages); ``load``: the machine's, as
        the daemon's watchdog samples it (no rehearsal while it is busy)."""
        self.live, self.lock, self.waiting, self.load, self.lead_s = monitor, lock, waiting, load, lead_s
        self.shadow = PacketServer(ShadowMonitor(monitor.vehicle, monitor.new_chain(), monitor.budget_s))
        self.shadow.log = RateLimitedLog(_SILENT)   # its rejections are the live server's, already logged
        self.forecast = ArrivalForecast(period_s)
        self.rehearsed = self.dropped = self.busy_skips = 0
        self._last: bytes | None = None
        self._noted = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def counts(self) -> dict:
        """The rehearsals run, those dropped (the demand came first, or too little time was left) and those
        skipped because the machine was busy, and the lead (the daemon's timing query)."""
        return {"rehearsed": self.rehearsed, "dropped": self.dropped, "skipped_busy": self.busy_skips,
                "lead_ms": self.lead_s * 1e3}

    def noted(self, data: bytes, run_id: int, sequence: int, arrival_s: float) -> None:
        """A real-time demand was answered: forecast the next one and rehearse this one before it."""
        self.forecast.add(run_id, sequence, arrival_s)
        self._last = data
        self._noted.set()

    def start(self) -> None:
        self.shadow.monitor.warm_up()
        self._thread = threading.Thread(target=self._run, name="rehearsal", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._noted.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def _run(self) -> None:
        while not self._stop.is_set():
            self._noted.wait()
            self._noted.clear()
            with self.lock:   # what the forecast and the last demand are now, read together
                due, data, sequence = self.forecast.next_s(), self._last, self.forecast.sequence
                new_failures = self.live.failures != self.shadow.monitor.failures
            if due is None or data is None:
                continue
            if self.load.busy:
                self.busy_skips += 1
                continue
            if new_failures:
                # the shadow reconfigures for them in this rehearsal (milliseconds): now, right after the answer,
                # with the period ahead of it, not just before the next demand
                self._rehearse(data, reconfigure=True)
                continue
            delay = due - self.lead_s - time.perf_counter()
            if delay <= 0:   # already too close to the next demand
                self.dropped += 1
                continue
            time.sleep(delay)
            if self._stop.is_set():
                return
            if self.forecast.sequence != sequence or time.perf_counter() > due - self.lead_s + LATE_SLACK_S:
                self.dropped += 1   # the next demand came first, or this thread woke too late to finish before it
                continue
            self._rehearse(data, reconfigure=False)

    def _rehearse(self, data: bytes, reconfigure: bool) -> None:
        """``data`` through the shadow server (decode, allocate, encode, the next step's preparation), with the
        live failures; it stops between stages as soon as a demand waits for the lock. Failures reported since the
        shadow's last rehearsal are taken on only with ``reconfigure`` (right after an answer): just before a demand
        (a client reports a failure right before its next demand) the rehearsal is dropped instead, and the one
        after the next answer takes them on."""
        with self.lock:
            if self.live.failures != self.shadow.monitor.failures:
                if not reconfigure:
                    self.dropped += 1
                    return
                self._mirror_failures()
            if self.waiting():
                self.dropped += 1
                return
            outcome = self.shadow.demand(data, time.perf_counter())
            if outcome is not None and not self.waiting():
                self.shadow.commands_packet(outcome)
                if not self.waiting():
                    self.shadow.monitor.prepare_next()
            self.rehearsed += 1

    def _mirror_failures(self) -> None:
        """The live failures onto the shadow (``set_failure`` leaves a surface alone when nothing changed)."""
        live, shadow = self.live.failures, self.shadow.monitor
        for surface in set(live) | set(shadow.failures):
            shadow.set_failure(live.get(surface, Failure(surface, FailureKind.NONE)))


_SILENT = logging.getLogger("mpca.allocator.rehearsal")
_SILENT.propagate = False
_SILENT.addHandler(logging.NullHandler())
