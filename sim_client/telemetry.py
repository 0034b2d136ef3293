"""Live telemetry of a closed-loop run in the Rerun viewer (DESIGN.md §1, §8): ``mpca-sim --rerun MODE``.

Modes (:func:`parse_rerun_mode`), as ``--rerun`` takes them:

- ``off`` (the CLI's default): nothing is logged.
- ``save=FILE``: write a ``.rrd`` recording (open it later with ``rerun FILE``); what tests and the demo use.
- ``connect`` or ``connect=URL``: stream to a running viewer or server; the URL is Rerun 0.41's form
  ``rerun+http://HOST:PORT/proxy`` (also ``rerun://``, ``rerun+https://``), default
  ``rerun+http://127.0.0.1:9876/proxy``. The address is tried first, so a missing viewer is a clear error.
- ``serve`` or ``serve=PORT``: host a gRPC server on 127.0.0.1 only (default port 9876) that buffers the whole
  recording; connect a viewer with ``rerun rerun+http://127.0.0.1:PORT/proxy`` (from another machine: through
  an SSH tunnel). The CLI keeps serving after the run until Ctrl-C.
- ``spawn`` or ``spawn=PORT``: start the native viewer (the ``rerun`` binary that comes with rerun-sdk) bound to
  127.0.0.1 and stream to it. It needs that binary and a display (``DISPLAY`` or ``WAYLAND_DISPLAY`` on Linux);
  without one it is refused with an error rather than started. The viewer's usage analytics are switched off
  (``rerun analytics disable``) before it starts. The viewer outlives the run.

How it is fed: :func:`sim_client.loop.run` calls :meth:`Telemetry.step` once per step and
:meth:`Telemetry.failure` at each failure (its ``observer``). ``step`` only copies a dozen small vectors into
preallocated buffers and compares the method and status with the previous step's (a few microseconds, measured
in :attr:`Telemetry.stats` and by ``tools/bench_telemetry.py``). Full buffers go to a background thread that
turns them into columns and sends them with ``send_columns`` (one chunk per entity and batch, not one message
per value). A batch is handed over at ``max_batch_steps`` rows, or at ``min_batch_steps`` rows once
``flush_interval_s`` of wall time has passed, so a viewer watching a real-time run lags by about 0.2 s while a
fast in-process run sends a few large batches. The attitude for the 3D view is integrated there from the body
rates (quaternion, rate held over each step) starting at pitch = α₀; it is a picture, not a navigation state.

Timelines: ``sim_time`` (duration, s, t_k = k·T_s) and ``step`` (sequence k). Entity paths and the layout:
:mod:`sim_client.telemetry_scene`.
"""
from __future__ import annotations

import math
import os
import queue
import shutil
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np

from service.allocation.effectiveness import FailureSet, apply_failures
from service.allocation.types import AllocationResult, Failure, FailureKind, SolveStatus
from sim_client.chatter import chatter_line, chatter_metrics
from sim_client.controller import TS
from sim_client.telemetry_scene import (AXES, FAILED_RGB, HEALTHY_RGB, blueprint, log_static, per_step_paths,
                                        surface_mounts)

__all__ = ["RerunMode", "TelemetryError", "Telemetry", "TelemetryStats", "parse_rerun_mode", "DEFAULT_PORT",
           "DEFAULT_CONNECT_URL", "MODES", "rerun_executable", "integrate_attitude"]

DEFAULT_PORT = 9876
DEFAULT_CONNECT_URL = f"rerun+http://127.0.0.1:{DEFAULT_PORT}/proxy"
MODES = ("off", "save=FILE", "connect[=URL]", "serve[=PORT]", "spawn[=PORT]")
APPLICATION_ID = "mpca_sim"
_SCHEMES = ("rerun", "rerun+http", "rerun+https")
_DEG = 180.0 / math.pi


class TelemetryError(ValueError):
    """A ``--rerun`` mode that cannot be used (bad syntax, a missing directory or viewer, no display)."""


@dataclass(frozen=True)
class RerunMode:
    """A parsed ``--rerun`` value: ``kind`` is off, save, connect, serve or spawn."""

    kind: str
    path: Path | None = None      # save
    url: str | None = None        # connect
    port: int | None = None       # serve, spawn

    @property
    def enabled(self) -> bool:
        return self.kind != "off"

    def __str__(self) -> str:
        arg = {"save": self.path, "connect": self.url, "serve": self.port, "spawn": self.port}.get(self.kind)
        return self.kind if arg is None else f"{self.kind}={arg}"


def _port(text: str, mode: str) -> int:
    if not text.isdigit() or not 1 <= int(text) <= 65535:
        raise TelemetryError(f"--rerun {mode}={text}: the port must be a number in 1..65535")
    return int(text)


def parse_rerun_mode(text: str) -> RerunMode:
    """Parse ``off | save=FILE | connect[=URL] | serve[=PORT] | spawn[=PORT]``; raise TelemetryError."""
    kind, sep, arg = text.partition("=")
    if kind == "off" and not sep:
        return RerunMode("off")
    if kind == "save":
        if not arg:
            raise TelemetryError("--rerun save needs a file: save=FILE.rrd")
        return RerunMode("save", path=Path(arg))
    if kind == "connect":
        url = arg or DEFAULT_CONNECT_URL
        parts = urlsplit(url)
        if parts.scheme not in _SCHEMES or not parts.hostname or parts.path != "/proxy":
            raise TelemetryError(f"--rerun connect={url}: expected rerun+http://HOST:PORT/proxy "
                                 f"(scheme rerun, rerun+http or rerun+https; path /proxy)")
        try:
            parts.port
        except ValueError:
            raise TelemetryError(f"--rerun connect={url}: bad port") from None
        return RerunMode("connect", url=url)
    if kind in ("serve", "spawn"):
        if sep and not arg:
            raise TelemetryError(f"--rerun {kind}=: give a port or leave out '='")
        return RerunMode(kind, port=_port(arg, kind) if arg else DEFAULT_PORT)
    raise TelemetryError(f"--rerun {text}: expected one of {', '.join(MODES)}")


def rerun_executable() -> str | None:
    """The ``rerun`` binary installed with rerun-sdk (inside the ``rerun_cli`` package, so a spawned viewer's
    pid is the viewer's own, not a launcher's); else the ``rerun`` beside this Python, or on PATH."""
    try:
        import rerun_cli
        packaged = Path(rerun_cli.__file__).with_name("rerun")
        if packaged.is_file() and os.access(packaged, os.X_OK):
            return str(packaged)
    except ImportError:
        pass
    beside = Path(sys.executable).with_name("rerun")
    if beside.is_file() and os.access(beside, os.X_OK):
        return str(beside)
    return shutil.which("rerun")


def _nanoseconds(t_s: np.ndarray) -> np.ndarray:
    """Seconds as timedelta64[ns], rounded (rerun's own float conversion truncates: 4.1 s → 4.099999999 s)."""
    return np.rint(np.asarray(t_s) * 1e9).astype(np.int64).astype("timedelta64[ns]")


def _port_accepts(host: str, port: int, timeout_s: float) -> bool:
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


def _port_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
            return True
        except OSError:
            return False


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
                 budget_s: float = TS, min_batch_steps: int = 10, max_batch_steps: int = 500,
                 flush_interval_s: float = 0.2, ts: float = TS, recording_id: str | None = None):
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
        self._floating = np.zeros(self.m, dtype=bool)
        self._signs = [mount.sign for mount in surface_mounts(self.names, float(vehicle.span_m))]
        self.min_rows, self.max_rows, self.interval_s = min_batch_steps, max_batch_steps, flush_interval_s
        self.stats = TelemetryStats()
        self.viewer_pid: int | None = None
        self.where = ""
        self._alpha0 = float(vehicle.alpha_rad)
        self._quat = [0.0, math.sin(self._alpha0 / 2), 0.0, math.cos(self._alpha0 / 2)]   # xyzw, pitch = α₀
        self._last_method: str | None = None
        self._last_status: int | None = None
        self._primary = allocator if allocator in ("mpca", "moic") else None
        self._closed = False
        self._error: BaseException | None = None

        sink = self._open_sink(mode)   # checks first: raises before anything is started
        # over a transport the id is the run's, as the daemon's --rerun uses it: one recording, both processes
        self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
        self.rec.set_sinks(sink, default_blueprint=blueprint(self.names))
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

    # -- opening ------------------------------------------------------------------------------------------------
    def _open_sink(self, mode: RerunMode):
        rr = self.rr
        if mode.kind == "save":
            path = mode.path
            if path.is_dir():
                raise TelemetryError(f"--rerun save={path}: is a directory; give a file name (e.g. run.rrd)")
            if not path.parent.exists():
                raise TelemetryError(f"--rerun save={path}: directory {path.parent} does not exist")
            self.where = f"recording saved to {path} (open it with: rerun {path})"
            return rr.FileSink(str(path))
        if mode.kind == "connect":
            parts = urlsplit(mode.url)
            port = parts.port or (443 if parts.scheme == "rerun+https" else DEFAULT_PORT)
            if not _port_accepts(parts.hostname, port, 2.0):
                raise TelemetryError(f"--rerun connect={mode.url}: no Rerun viewer or server answers there "
                                     f"(start one with: rerun --bind 127.0.0.1 --port {port})")
            self.where = f"streamed to {mode.url}"
            return rr.GrpcSink(mode.url)
        if mode.kind == "serve":
            if not _port_free(mode.port):
                raise TelemetryError(f"--rerun serve={mode.port}: port {mode.port} on 127.0.0.1 is in use")
            url = f"rerun+http://127.0.0.1:{mode.port}/proxy"
            self.where = f"served on {url} (127.0.0.1 only; view with: rerun {url})"
            return rr.GrpcServerSink(bind_ip="127.0.0.1", port=mode.port)
        if mode.kind == "spawn":
            return rr.GrpcSink(self._spawn_viewer(mode.port))
        raise TelemetryError(f"--rerun {mode}: unknown mode")

    def _spawn_viewer(self, port: int) -> str:
        """Start the native viewer on 127.0.0.1:``port`` (or reuse one already there); return its URL."""
        url = f"rerun+http://127.0.0.1:{port}/proxy"
        if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            raise TelemetryError("--rerun spawn needs a display (DISPLAY or WAYLAND_DISPLAY) for the viewer window; "
                                 "use --rerun save=FILE.rrd and open it where there is one, or --rerun serve")
        exe = rerun_executable()
        if exe is None:
            raise TelemetryError("--rerun spawn: no 'rerun' viewer binary found (it comes with rerun-sdk)")
        if _port_accepts("127.0.0.1", port, 0.5):
            self.where = f"streamed to the viewer already listening on {url}"
            return url
        subprocess.run([exe, "analytics", "disable"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                       timeout=30, check=False)
        proc = subprocess.Popen([exe, "--bind", "127.0.0.1", "--port", str(port), "--expect-data-soon"],
                                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                start_new_session=True, env={**os.environ, "RERUN_APP_ONLY": "true"})
        deadline = time.monotonic() + 15.0
        while not _port_accepts("127.0.0.1", port, 0.2):
            if proc.poll() is not None:
                raise TelemetryError(f"--rerun spawn: the viewer ({exe}) exited with code {proc.returncode} "
                                     f"before listening (no usable display or GPU?)")
            if time.monotonic() > deadline:
                proc.terminate()
                raise TelemetryError(f"--rerun spawn: the viewer did not listen on 127.0.0.1:{port} within 15 s")
            time.sleep(0.05)
        self.viewer_pid = proc.pid
        self.where = f"streamed to a viewer spawned on {url} (pid {proc.pid}; it stays open)"
        return url

    # -- the loop's observer ------------------------------------------------------------------------------------
    def failure(self, t_s: float, failure: Failure) -> None:
        """A failure reported to the allocator at ``t_s``: an event, new limits, the surface drawn red."""
        b, k, j = self._batch, int(round(t_s / self.ts)), failure.surface
        self.failures = self.failures.with_failure(failure)
        _, self.lower, self.upper = apply_failures(np.zeros((3, self.m)), self.base_lower, self.base_upper,
                                                   self.failures, (self.lower + self.upper) / 2)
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
            f = self._floating
            b.lower[i], b.upper[i] = self.lower, self.upper
            b.lower[i, f] = np.maximum(deflection[f] - math.radians(0.05), self.base_lower[f])
            b.upper[i, f] = np.minimum(deflection[f] + math.radians(0.05), self.base_upper[f])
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

    def _status_event(self, b: _Batch, k: int, t_s: float, method: str, status: int) -> None:
        name = SolveStatus(status).name if status in SolveStatus._value2member_map_ else str(status)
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
            old = SolveStatus(self._last_status).name if self._last_status in SolveStatus._value2member_map_ \
                else str(self._last_status)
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
    def entity_paths(self) -> list[str]:
        """The entities that get one row per step."""
        return per_step_paths(self.names)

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
        if m.steps:   # how smooth the commands were (sim_client.chatter)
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
