"""The daemon's own side in Rerun (``mpca-allocator --rerun connect=URL|save=FILE``).

Per answered demand, after its command is out: the demand y_des(k) and the preview step it must meet,
r_{k+1}, against the target's output one step ahead y^r_1 = G·δ^r_1 (MPCA's target calculation, eq. 11-13),
the target and tracking iterations, the compute time and the method. Entities live under ``allocator/`` and the
timelines are the simulator's (``sim_time`` from the demand's time stamp, ``step`` its sequence number), in a
recording whose id is the run's (``mpca-run-<run id>``): the simulator's ``--rerun`` uses the same id over a
transport, so one viewer (``connect``) shows both processes in one recording.

The step thread only copies a few numbers into a list; a background thread sends them in batches.
"""
from __future__ import annotations

import math
import queue
import threading
import time

import numpy as np

from mpca.schemas.keys import recording_id

APPLICATION_ID = "mpca_sim"          # the simulator's: one application, so the viewer merges both
FLUSH_PERIOD_S = 0.2
AXES = ("p", "q", "r")
_DEG = 180.0 / math.pi


class DaemonTelemetry:
    """Batches of per-step rows sent to Rerun from a background thread; one recording per simulator run."""

    def __init__(self, mode: str):
        import rerun as rr   # only with --rerun: the daemon does not load Rerun otherwise
        self.rr = rr
        kind, _, arg = mode.partition("=")
        if kind not in ("connect", "save") or (kind == "save" and not arg):
            raise ValueError(f"--rerun {mode!r}: expected connect[=URL] or save=FILE")
        self.kind, self.arg = kind, arg
        self._rows: list = []
        self._run_id: int | None = None
        self._queue: queue.Queue = queue.Queue()
        self._last_flush = time.perf_counter()
        self._worker = threading.Thread(target=self._work, name="rerun-daemon", daemon=True)
        self._worker.start()
        self.rec = None
        self.steps_logged = 0

    def _sink(self):
        rr = self.rr
        if self.kind == "save":
            return rr.FileSink(self.arg)
        return rr.GrpcSink(self.arg) if self.arg else rr.GrpcSink()

    # -- the step thread: copy and return -------------------------------------------------------------
    def step(self, run_id: int, time_usec: int, sequence: int, y_des, preview_1, target_1, iterations: tuple,
             compute_time_s: float, method: str) -> None:
        if run_id != self._run_id and self._rows:
            self._flush()
        self._run_id = run_id
        self._rows.append((run_id, time_usec, sequence, np.array(y_des, dtype=float),
                           np.array(preview_1, dtype=float), np.array(target_1, dtype=float), iterations,
                           compute_time_s, method))
        if time.perf_counter() - self._last_flush >= FLUSH_PERIOD_S:
            self._flush()

    def _flush(self) -> None:
        rows, self._rows = self._rows, []
        self._last_flush = time.perf_counter()
        if rows:
            self._queue.put(rows)

    # -- the sender ------------------------------------------------------------------------------------
    def _stream(self, run_id: int):
        if self.rec is None or self.rec_run != run_id:
            if self.rec is not None:
                self.rec.flush()
            self.rec = self.rr.RecordingStream(APPLICATION_ID, recording_id=recording_id(run_id))
            self.rec.set_sinks(self._sink())
            self.rec_run = run_id
        return self.rec

    def _work(self) -> None:
        while True:
            rows = self._queue.get()
            if rows is None:
                return
            try:
                self._send(rows)
            except Exception:   # telemetry must never take the allocator down
                pass

    def _send(self, rows: list) -> None:
        rr = self.rr
        rec = self._stream(rows[0][0])
        t_ns = np.array([r[1] * 1000 for r in rows], dtype=np.int64).astype("timedelta64[ns]")   # exact
        index = [rr.TimeColumn("sim_time", duration=t_ns), rr.TimeColumn("step", sequence=[r[2] for r in rows])]
        y = np.array([r[3] for r in rows]) * _DEG
        preview = np.array([r[4] for r in rows]) * _DEG
        target = np.array([r[5] for r in rows]) * _DEG
        for a, ax in enumerate(AXES):
            rec.send_columns(f"allocator/target/{ax}", index,
                             rr.Scalars.columns(scalars=np.stack([y[:, a], preview[:, a], target[:, a]], axis=1)))
        iterations = np.array([r[6] for r in rows], dtype=float)
        rec.send_columns("allocator/iterations", index, rr.Scalars.columns(scalars=iterations))
        rec.send_columns("allocator/compute", index,
                         rr.Scalars.columns(scalars=np.array([[r[7] * 1e3] for r in rows])))
        rec.send_columns("allocator/method", index, rr.TextLog.columns(text=[r[8] for r in rows]))
        self.steps_logged += len(rows)

    def close(self) -> None:
        self._flush()
        self._queue.put(None)
        self._worker.join(timeout=10.0)
        if self.rec is not None:
            self.rec.flush()
            self.rec.disconnect()
