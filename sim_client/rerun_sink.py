"""Where a run's Rerun telemetry goes: the ``--rerun`` modes, parsed and checked, and the sinks they open.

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
"""
from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

DEFAULT_PORT = 9876
DEFAULT_CONNECT_URL = f"rerun+http://127.0.0.1:{DEFAULT_PORT}/proxy"
MODES = ("off", "save=FILE", "connect[=URL]", "serve[=PORT]", "spawn[=PORT]")
_SCHEMES = ("rerun", "rerun+http", "rerun+https")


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



@dataclass
class Sink:
    """An opened sink: what to hand ``RecordingStream.set_sinks``, where it goes (for the summary line) and the
    pid of a viewer it started (None when it started none)."""

    sink: object
    where: str
    viewer_pid: int | None = None


def open_sink(mode: RerunMode) -> Sink:
    """The Rerun sink for an enabled ``mode``, after its checks (a missing directory, no viewer listening, a busy
    port, no display): TelemetryError before anything is started."""
    import rerun as rr
    if mode.kind == "save":
        path = mode.path
        if path.is_dir():
            raise TelemetryError(f"--rerun save={path}: is a directory; give a file name (e.g. run.rrd)")
        if not path.parent.exists():
            raise TelemetryError(f"--rerun save={path}: directory {path.parent} does not exist")
        return Sink(rr.FileSink(str(path)), f"recording saved to {path} (open it with: rerun {path})")
    if mode.kind == "connect":
        parts = urlsplit(mode.url)
        port = parts.port or (443 if parts.scheme == "rerun+https" else DEFAULT_PORT)
        if not _port_accepts(parts.hostname, port, 2.0):
            raise TelemetryError(f"--rerun connect={mode.url}: no Rerun viewer or server answers there "
                                 f"(start one with: rerun --bind 127.0.0.1 --port {port})")
        return Sink(rr.GrpcSink(mode.url), f"streamed to {mode.url}")
    if mode.kind == "serve":
        if not _port_free(mode.port):
            raise TelemetryError(f"--rerun serve={mode.port}: port {mode.port} on 127.0.0.1 is in use")
        url = f"rerun+http://127.0.0.1:{mode.port}/proxy"
        return Sink(rr.GrpcServerSink(bind_ip="127.0.0.1", port=mode.port),
                    f"served on {url} (127.0.0.1 only; view with: rerun {url})")
    if mode.kind == "spawn":
        url, where, pid = spawn_viewer(mode.port)
        return Sink(rr.GrpcSink(url), where, pid)
    raise TelemetryError(f"--rerun {mode}: unknown mode")

def spawn_viewer(port: int) -> tuple[str, str, int | None]:
    """Start the native viewer on 127.0.0.1:``port`` (or reuse one already there), its usage analytics off;
    (its URL, where the run goes, the viewer's pid or None when one was already listening)."""
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise TelemetryError("--rerun spawn needs a display (DISPLAY or WAYLAND_DISPLAY) for the viewer window; "
                             "use --rerun save=FILE.rrd and open it where there is one, or --rerun serve")
    exe = rerun_executable()
    if exe is None:
        raise TelemetryError("--rerun spawn: no 'rerun' viewer binary found (it comes with rerun-sdk)")
    if _port_accepts("127.0.0.1", port, 0.5):
        return url, f"streamed to the viewer already listening on {url}", None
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
    return url, f"streamed to a viewer spawned on {url} (pid {proc.pid}; it stays open)", proc.pid
