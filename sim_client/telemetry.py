"""Live telemetry of a closed-loop run in the Rerun viewer (``docs/design.md`` §1, §8): ``mpca-sim --rerun MODE``.

Where it goes (``--rerun off|save=FILE|connect[=URL]|serve[=PORT]|spawn[=PORT]``): :mod:`mpca.sim_client.rerun_sink`.

How it is fed: :func:`mpca.sim_client.loop.run` calls :meth:`Telemetry.step` once per step and
:meth:`Telemetry.failure` at each failure (its ``observer``). ``step`` only copies a dozen small vectors into
preallocated buffers and compares the method and status with the previous step's (a few microseconds, measured
in :attr:`Telemetry.stats` and by ``tools/bench_telemetry.py``). Full buffers go to a background thread that
turns them into columns and sends them with ``send_columns`` (one chunk per entity and batch, not one message
per value). A batch is handed over at ``max_batch_steps`` rows, or at ``min_batch_steps`` rows once
``flush_interval_s`` of wall time has passed, so a viewer watching a real-time run lags by about 0.2 s while a
fast in-process run sends a few large batches. The attitude for the 3D view is integrated there from the body
rates (quaternion, rate held over each step) starting at pitch = α₀; it is a picture, not a navigation state.

Timelines: ``sim_time`` (duration, s, t_k = k·T_s) and ``step`` (sequence k). Entity paths and the layout:
:mod:`mpca.sim_client.telemetry_scene`.
"""
from __future__ import annotations

import math
import queue
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from mpca.service.allocation.effectiveness import FailureSet, apply_failures
from mpca.schemas.contract import SAMPLE_PERIOD_S, AllocationResult, Failure, FailureKind, SolveStatus
from mpca.sim_client.chatter import chatter_line, chatter_metrics
from mpca.sim_client.rerun_sink import (DEFAULT_CONNECT_URL, DEFAULT_PORT, MODES, RerunMode, TelemetryError,
                                        open_sink, parse_rerun_mode, rerun_executable)
from mpca.sim_client.telemetry_scene import (AXES, FAILED_RGB, HEALTHY_RGB, blueprint, log_static,
                                        surface_mounts)

__all__ = ["RerunMode", "TelemetryError", "Telemetry", "TelemetryStats", "parse_rerun_mode", "DEFAULT_PORT",
           "DEFAULT_CONNECT_URL", "MODES", "rerun_executable", "integrate_attitude"]

APPLICATION_ID = "mpca_sim"
_DEG = 180.0 / math.pi


def _nanoseconds(t_s: np.ndarray) -> np.ndarray:
    """Seconds as timedelta64[ns], rounded (rerun's own float conversion truncates: 4.1 s → 4.099999999 s)."""
    return np.rint(np.asarray(t_s) * 1e9).astype(np.int64).astype("timedelta64[ns]")


def integrate_attitude(q0_xyzw, omega: np.ndarray, ts: float) -> tuple[np.ndarray, list[float]]:
    """Attitude quaternions (n, 4), xyzw, body to world, at each row of body rates ``omega`` (n, 3) rad/s.

    Row i is q(t_i); then q ← q ⊗ exp(ω_i T_s / 2), exact for a rate held over the step, renormalised.
    Returns the quaternions and q(t_n) to continue from.
    """
    out = np.empty((len(omega), 4))
    x, y, z, w = (float(v) for v in q0_xyzw)
    for i, (p, q, r) in enumerate(np.asarray(omega, dtype=float).tolist()):
        out[i] = x, y, z, w
        rate = math.sqrt(p * p + q * q + r * r)
        half = 0.5 * rate * ts
        s = math.sin(half) / rate if rate > 1e-12 else 0.5 * ts
        bx, by, bz, bw = p * s, q * s, r * s, math.cos(half)
        x, y, z, w = (w * bx + x * bw + y * bz - z * by, w * by - x * bz + y * bw + z * bx,
                      w * bz + x * by - y * bx + z * bw, w * bw - x * bx - y * by - z * bz)
        norm = math.sqrt(x * x + y * y + z * z + w * w)
        x, y, z, w = x / norm, y / norm, z / norm, w / norm
    return out, [x, y, z, w]


def _status_name(status) -> str:
    try:
        return SolveStatus(status).name
    except ValueError:
        return str(status)


@dataclass
class TelemetryStats:
    """What logging cost: the ``step`` calls on the loop's thread, and the sending on the background thread."""

    steps: int = 0
    step_time_s: list[float] = field(default_factory=list)   # wall time of each ``step`` call
    batches: int = 0
    send_time_s: float = 0.0                                  # background thread, all batches
    events: int = 0

    def step_percentiles_us(self) -> tuple[float, float, float]:
        """(p50, p99, max) of the per-step cost in microseconds."""
        if not self.step_time_s:
            return (math.nan, math.nan, math.nan)
        us = np.asarray(self.step_time_s) * 1e6
        return float(np.percentile(us, 50)), float(np.percentile(us, 99)), float(us.max())


class _Batch:
    """Preallocated rows for up to ``cap`` steps, plus the rare events that happened during them."""

    def __init__(self, cap: int, m: int):
        self.n = 0
        self.k = np.zeros(cap, dtype=np.int64)
        self.t = np.zeros(cap)
        self.omega_cmd, self.omega_m, self.omega = (np.zeros((cap, 3)) for _ in range(3))
        self.y_des, self.achieved, self.unallocated = (np.zeros((cap, 3)) for _ in range(3))
        self.command, self.deflection, self.lower, self.upper = (np.zeros((cap, m)) for _ in range(4))
        self.timing = np.zeros((cap, 2))
        self.events: list[tuple[int, float, str, str]] = []        # (k, t, level, text)
        self.methods: list[tuple[int, float, str]] = []            # (k, t, method) at each change
        self.colours: list[tuple[int, float, int, tuple]] = []     # (k, t, surface, rgb)


class Telemetry:
    """The Rerun sink of one run: ``step``/``failure`` from the loop, ``close`` at the end.

    ``vehicle`` is the run's vehicle (``scenario_vehicle(scenario, base)``): surface names, limits, span, α₀.
    ``budget_s`` is drawn as the budget line. ``mode`` must be enabled (not ``off``). Opening the sink may
    raise :class:`TelemetryError` (the mode's own checks); nothing is started in that case.
    """

    def __init__(self, mode: RerunMode, vehicle, *, scenario_id: str = "", allocator: str = "",
                 budget_s: float = SAMPLE_PERIOD_S, min_batch_steps: int = 10, max_batch_steps: int = 500,
                 flush_interval_s: float = 0.2, ts: float = SAMPLE_PERIOD_S, recording_id: str | None = None):
        import rerun as rr
        if not mode.enabled:
            raise TelemetryError("--rerun off: no telemetry to open")
        self.rr, self.mode, self.ts, self.budget_ms = rr, mode, ts, budget_s * 1e3
        self.names = [s.name for s in vehicle.surfaces]
        self.m = len(self.names)
        self.base_lower = np.array([s.min_rad for s in vehicle.surfaces])
        self.base_upper = np.array([s.max_rad for s in vehicle.surfaces])
        self.lower, self.upper = self.base_lower.copy(), self.base_upper.copy()
        self.failures = FailureSet()
        self._no_effectiveness = np.zeros((3, self.m))
        self._floating = np.zeros(self.m, dtype=bool)
        self._signs = [mount.sign for mount in surface_mounts(self.names, float(vehicle.span_m))]
        self.min_rows, self.max_rows, self.interval_s = min_batch_steps, max_batch_steps, flush_interval_s
        self.stats = TelemetryStats()
        self._alpha0 = float(vehicle.alpha_rad)
        self._quat = [0.0, math.sin(self._alpha0 / 2), 0.0, math.cos(self._alpha0 / 2)]   # xyzw, pitch = α₀
        self._last_method: str | None = None
        self._last_status: int | None = None
        self._primary = allocator if allocator in ("mpca", "moic") else None
        self._closed = False
        self._error: BaseException | None = None

        opened = open_sink(mode)   # checks first: raises before anything is started
        self.where, self.viewer_pid = opened.where, opened.viewer_pid
        # over a transport the id is the run's, as the daemon's --rerun uses it: one recording, both processes
        self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
        self.rec.set_sinks(opened.sink, default_blueprint=blueprint(self.names))
        self.rec.send_recording_name(f"{scenario_id} {allocator}".strip() or "mpca-sim run")
        log_static(self.rec, self.names, float(vehicle.span_m))

        self._batch = _Batch(self.max_rows, self.m)
        self._batch.events.append((0, 0.0, "INFO", f"run {scenario_id or '?'} with allocator {allocator or '?'}; "
                                   f"surfaces {', '.join(self.names)}; budget {self.budget_ms:g} ms"))
        self._batch.colours += [(0, 0.0, j, HEALTHY_RGB) for j in range(self.m)]
        self._last_flush = time.perf_counter()
        self._queue: queue.Queue = queue.Queue()
        self._worker = threading.Thread(target=self._work, name="rerun-telemetry", daemon=True)
        self._worker.start()

    # -- the loop's observer ------------------------------------------------------------------------------------
    def failure(self, t_s: float, failure: Failure) -> None:
        """A failure reported to the allocator at ``t_s``: an event, new limits, the surface drawn red."""
        b, k, j = self._batch, int(round(t_s / self.ts)), failure.surface
        self.failures = self.failures.with_failure(failure)
        self.lower, self.upper = self._limits_in_force((self.lower + self.upper) / 2)
        self._floating[j] = failure.kind == FailureKind.FLOATING
        what = {FailureKind.LOCKED: f"locked at {failure.position_rad * _DEG:.3g} deg",
                FailureKind.LOSS: f"loses {100 * failure.loss_fraction:g}% of its effectiveness",
                FailureKind.FLOATING: "floats (no longer follows commands)",
                FailureKind.NONE: "restored"}[failure.kind]
        level = "INFO" if failure.kind == FailureKind.NONE else "WARN"
        b.events.append((k, t_s, level, f"t = {t_s:.2f} s: FAILURE {self.names[j]} {what}"))
        b.colours.append((k, t_s, j, HEALTHY_RGB if failure.kind == FailureKind.NONE else FAILED_RGB))

    def step(self, k: int, t_s: float, omega_cmd, omega_m, omega, y_des, intercept, control_accel, command,
             deflection, result: AllocationResult, call_time_s: float) -> None:
        """Record step k (SI, rad); sends nothing itself, except handing a full batch to the sender thread."""
        c0 = time.perf_counter()
        b = self._batch
        i = b.n
        b.k[i], b.t[i] = k, t_s
        b.omega_cmd[i], b.omega_m[i], b.omega[i] = omega_cmd, omega_m, omega
        b.y_des[i], b.unallocated[i] = y_des, result.unallocated
        np.subtract(control_accel, intercept, out=b.achieved[i])
        b.command[i], b.deflection[i] = command, deflection
        if self._floating.any():   # the allocator holds a floating surface where it is now
            b.lower[i], b.upper[i] = self._limits_in_force(deflection)
        else:
            b.lower[i], b.upper[i] = self.lower, self.upper
        b.timing[i, 0], b.timing[i, 1] = result.compute_time_s, call_time_s
        method, status = result.method, int(result.status)
        if method != self._last_method or status != self._last_status:
            self._status_event(b, k, t_s, method, status)
        b.n = i + 1
        now = time.perf_counter()
        if b.n >= self.max_rows or (b.n >= self.min_rows and now - self._last_flush >= self.interval_s):
            self._hand_over()
            now = time.perf_counter()
        self.stats.steps += 1
        self.stats.step_time_s.append(now - c0)

    def _limits_in_force(self, position_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The position limits the allocator uses under the failures reported, as it derives them itself."""
        _, lower, upper = apply_failures(self._no_effectiveness, self.base_lower, self.base_upper, self.failures,
                                         position_rad)
        return lower, upper

    def _status_event(self, b: _Batch, k: int, t_s: float, method: str, status: int) -> None:
        name = _status_name(status)
        if method != self._last_method:
            b.methods.append((k, t_s, method))
            fallback = self._primary is not None and method != self._primary
            label = {"moic": "MOIC fallback" if self._primary == "mpca" else "MOIC", "hold": "HOLD last command",
                     "mpca": "MPCA"}.get(method, method)
            level = "WARN" if fallback else "INFO"
            text = (f"t = {t_s:.2f} s: allocator method {label}" if self._last_method is None else
                    f"t = {t_s:.2f} s: allocator method {self._last_method} -> {label}")
            b.events.append((k, t_s, level, text + f" (status {name})"))
        else:
            level = "INFO" if status in (SolveStatus.SOLVED, SolveStatus.INACCURATE) else "WARN"
            old = _status_name(self._last_status)
            b.events.append((k, t_s, level, f"t = {t_s:.2f} s: allocator status {old} -> {name} ({method})"))
        self._last_method, self._last_status = method, status

    def _hand_over(self) -> None:
        full, self._batch = self._batch, _Batch(self.max_rows, self.m)
        self._last_flush = time.perf_counter()
        self._queue.put(full)

    # -- the sender thread --------------------------------------------------------------------------------------
    def _work(self) -> None:
        while True:
            batch = self._queue.get()
            if batch is None:
                return
            if self._error is not None:
                continue
            s0 = time.perf_counter()
            try:
                self._send(batch)
            except Exception as err:   # kept for close(): a logging failure must not stop the run
                self._error = err
            self.stats.send_time_s += time.perf_counter() - s0
            self.stats.batches += 1

    def _send(self, b: _Batch) -> None:
        rr, rec, n = self.rr, self.rec, b.n
        send = rec.send_columns
        if n:
            index = [rr.TimeColumn("sim_time", duration=_nanoseconds(b.t[:n])),
                     rr.TimeColumn("step", sequence=b.k[:n])]
            for a, ax in enumerate(AXES):
                rates = np.stack([b.omega_cmd[:n, a], b.omega_m[:n, a], b.omega[:n, a]], axis=1) * _DEG
                send(f"rates/{ax}", index, rr.Scalars.columns(scalars=rates))
                send(f"errors/{ax}", index, rr.Scalars.columns(scalars=(rates[:, 1] - rates[:, 2])[:, None]))
                accel = np.stack([b.y_des[:n, a], b.achieved[:n, a]], axis=1) * _DEG
                send(f"accel/{ax}", index, rr.Scalars.columns(scalars=accel))
            send("accel/unallocated", index, rr.Scalars.columns(scalars=b.unallocated[:n] * _DEG))
            send("timing/compute", index, rr.Scalars.columns(scalars=b.timing[:n] * 1e3))
            send("timing/budget", index, rr.Scalars.columns(scalars=np.full((n, 1), self.budget_ms)))
            quats, self._quat = integrate_attitude(self._quat, b.omega[:n], self.ts)
            send("world/vehicle", index, rr.Transform3D.columns(quaternion=quats))
            mid, half = (b.upper[:n] + b.lower[:n]) / 2 * _DEG, (b.upper[:n] - b.lower[:n]) / 2 * _DEG
            for j, name in enumerate(self.names):
                both = np.stack([b.command[:n, j], b.deflection[:n, j]], axis=1) * _DEG
                send(f"surfaces/{name}", index, rr.Scalars.columns(scalars=both))
                send(f"surfaces/{name}/limits", index,
                     rr.Measurements.columns(values=mid[:, j:j + 1], variances=half[:, j:j + 1] ** 2))
                angle = b.deflection[:n, j] * self._signs[j] / 2
                quat = np.zeros((n, 4))
                quat[:, 1], quat[:, 3] = np.sin(angle), np.cos(angle)
                send(f"world/vehicle/surfaces/{name}/plate", index, rr.Transform3D.columns(quaternion=quat))
        for k, t, j, rgb in b.colours:
            send(f"world/vehicle/surfaces/{self.names[j]}/plate/shape", self._index1(k, t),
                 rr.Boxes3D.columns(colors=[rgb]))
        for k, t, method in b.methods:
            send("timing/method", self._index1(k, t), rr.StateChange.columns(state=[method]))
        for k, t, level, text in b.events:
            send("events", self._index1(k, t), rr.TextLog.columns(text=[text], level=[level]))
        self.stats.events += len(b.events)

    def _index1(self, k: int, t: float) -> list:
        rr = self.rr
        return [rr.TimeColumn("sim_time", duration=_nanoseconds(np.array([t]))),
                rr.TimeColumn("step", sequence=[k])]

    # -- the end ------------------------------------------------------------------------------------------------
    def close(self, result=None, timeout_s: float = 10.0) -> None:
        """Send what is buffered (and, given the run's ``RunResult``, its end: instability, metrics), wait for
        the sender, flush the sink and close it (a file gets its footer). For ``serve`` the server stays up
        until :meth:`shutdown`. Raises TelemetryError if sending failed."""
        if self._closed:
            return
        self._closed = True
        if result is not None:
            self._end_events(result)
        self._queue.put(self._batch)
        self._queue.put(None)
        self._worker.join()
        try:
            self.rec.flush(timeout_sec=timeout_s)
        except RuntimeError as err:   # e.g. the viewer went away: the run's results stand, the telemetry did not
            self._error = self._error or err
        if self.mode.kind != "serve":
            self.rec.disconnect()
        if self._error is not None:
            raise TelemetryError(f"Rerun telemetry ({self.mode}) failed: {self._error}")

    def shutdown(self) -> None:
        """Stop serving (``serve``); for other modes the sink is already closed by :meth:`close`."""
        self.rec.disconnect()

    def _end_events(self, result) -> None:
        m, b = result.metrics, self._batch
        k = max(m.steps - 1, 0)
        t = k * self.ts
        if m.unstable:
            b.events.append((k, t, "ERROR", f"t = {m.unstable_time_s:.2f} s: UNSTABLE: a body rate left ±3 rad/s; "
                                            f"the run stops after {m.steps} steps"))
        smooth = ""
        if m.steps:   # how smooth the commands were (mpca.sim_client.chatter)
            overall = chatter_metrics(result.command, result.deflection, list(self.names), self.ts)["overall"]
            smooth = "; commands: " + chatter_line(overall)
        b.events.append((k, t, "INFO", f"end after {m.steps} steps: pitch-rate MSE {m.pitch_mse:.3e} (rad/s)², "
                                       f"max error {m.pitch_max_error * _DEG:.3g} deg/s; roll max "
                                       f"{m.roll_max_error * _DEG:.3g}, yaw max {m.yaw_max_error * _DEG:.3g} deg/s"
                                       + smooth))

    def summary(self) -> str:
        """One line for the CLI: where the data went and what logging cost per step."""
        p50, p99, mx = self.stats.step_percentiles_us()
        return (f"{self.where}; {self.stats.steps} steps, {self.stats.events} events; logging per step p50 "
                f"{p50:.1f} us, p99 {p99:.1f} us, max {mx / 1e3:.2f} ms; {self.stats.batches} batch(es) sent in the "
                f"background ({self.stats.send_time_s * 1e3:.0f} ms)")
