"""Zenoh sessions as this project opens them: explicit endpoints, no scouting (docs/design.md §8).

Zenoh's defaults listen on every interface and scout by multicast; here multicast and gossip scouting are
always off and every endpoint is given explicitly (loopback by default), for the daemon, the simulator,
the tests and the demo alike.

A Zenoh configuration file (``--zenoh-config FILE``, JSON5, Zenoh's own format: authentication, TLS, access
control, ...) is the base of a session's configuration. Precedence, highest first:

1. always: multicast and gossip scouting off;
2. the command line: the mode and the endpoints (a file's ``listen``/``connect`` endpoints are replaced: every
   endpoint is explicit on the command line, ``tcp/127.0.0.1:7447`` by default; ``tls/...`` endpoints go there);
3. the file;
4. this project's defaults, :data:`PROJECT_DEFAULTS` (where the file leaves Zenoh's default): reconnect
   within 50-250 ms of a peer coming back, so that a restarted allocator is seen within a step or so of serving
   (Zenoh's own back-off, 1 s doubling to 4 s, made a 4 s outage a 7 s hold), and a 3 s link lease, as long as
   a MAVLink client waits for heartbeats; and :data:`LOW_LATENCY` (unless the file sets ``lowlatency`` itself);
5. Zenoh's defaults.

**Low-latency transport** (:data:`LOW_LATENCY`): Zenoh writes each message to the link on the thread that puts
it, instead of handing it to a transmission task, so every hop of a step wakes one thread fewer (measured with
``tools/bench_loop.py``: idle lockstep p50 1.23-1.55 → 0.83-1.16 ms). It carries no per-message priority (QoS
off) and no fragmentation: a sample must fit one batch, and a larger one is dropped without an error (48 000 bytes
arrived between two low-latency peers here, 50 000 did not; this project's largest, the config reply, is under
2 KiB). A peer on Zenoh's standard transport still connects: the two agree on the standard one. A file
that sets ``transport: { unicast: { lowlatency: false } }`` keeps the standard transport (priorities,
fragmentation).
"""
from __future__ import annotations

import json
import os
import re
import time
from pathlib import Path

import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
RETRY_INTERVAL_S = 0.05   # between attempts to reach a router that is not listening yet
MODES = ("peer", "client", "router")
RECONNECT = {"period_init_ms": 50, "period_max_ms": 250, "period_increase_factor": 1.5}
PROJECT_DEFAULTS = {
    "connect/retry": RECONNECT,        # how soon a lost peer (a restarted allocator, a router) is tried again
    "transport/link/tx/lease": 3000,   # ms without traffic before a silent peer is given up (keep-alives at 1/4)
}
LOW_LATENCY = {"transport/unicast/lowlatency": True, "transport/unicast/qos/enabled": False}   # set together
# Zenoh's runtimes (tokio; RON, read once, when the first session starts): a link's reading task runs on the
# runtime whose thread the socket wakes, instead of that thread waking one of the RX runtime's (one thread fewer
# woken per sample received). An explicit ZENOH_RUNTIME in the environment wins.
RUNTIMES = "(rx: (handover: net), acc: (handover: net))"
os.environ.setdefault("ZENOH_RUNTIME", RUNTIMES)


def _base_config(config_file: str | Path | None) -> zenoh.Config:
    """The file's configuration (Zenoh's defaults without one), with :data:`PROJECT_DEFAULTS` where it keeps
    Zenoh's default; ValueError naming the file when Zenoh cannot read it."""
    file_sets_transport = False
    if config_file is None:
        config = zenoh.Config()
    else:
        try:
            config = zenoh.Config.from_file(str(config_file))
            # an explicit `lowlatency: false` reads back as Zenoh's default: the file's text tells
            file_sets_transport = re.search(r"\blowlatency\b", Path(config_file).read_text()) is not None
        except Exception as err:   # zenoh raises its own error type for a missing or malformed file
            raise ValueError(f"Zenoh config {config_file}: {err}") from None
    pristine = zenoh.Config()
    defaults = PROJECT_DEFAULTS if file_sets_transport else PROJECT_DEFAULTS | LOW_LATENCY
    for key, value in defaults.items():
        if config.get_json(key) == pristine.get_json(key):
            config.insert_json5(key, json.dumps(value))
    return config


def session_config(mode: str = "peer", listen: list[str] | tuple = (), connect: list[str] | tuple = (),
                   config_file: str | Path | None = None) -> zenoh.Config:
    """A Zenoh config with scouting off and only the given endpoints (e.g. ``tcp/127.0.0.1:7447``), on top of
    ``config_file`` (see the module docstring for the precedence)."""
    if mode not in MODES:
        raise ValueError(f"unknown Zenoh mode {mode!r}; expected one of {MODES}")
    for endpoint in (*listen, *connect):
        if not isinstance(endpoint, str) or "/" not in endpoint:
            raise ValueError(f"Zenoh endpoint {endpoint!r}: expected e.g. {DEFAULT_ENDPOINT!r}")
    config = _base_config(config_file)
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return config


def open_session(mode: str = "peer", listen=(), connect=(), retry_s: float = 0.0,
                 config_file: str | Path | None = None) -> zenoh.Session:
    """Open a session with :func:`session_config`. A client fails at once when its router is not up yet:
    ``retry_s`` > 0 keeps trying (every 50 ms) until then, and raises the last error after."""
    session_config(mode, listen, connect, config_file)   # a bad setting or file fails here, at once
    deadline = time.monotonic() + retry_s
    while True:
        try:
            return zenoh.open(session_config(mode, listen, connect, config_file))
        except zenoh.ZError:
            if time.monotonic() >= deadline:
                raise
            time.sleep(RETRY_INTERVAL_S)


# Quality of service of the step path's streams, on both sides: not batched (express), at the highest priority,
# and dropped rather than queued when a link backs up: a late demand or command is worth nothing, and a blocked
# publisher would stall the step. Failure reports must arrive: they wait (BLOCK) at the same priority, so they
# stay in order with the demands. (The priorities act on links of Zenoh's standard transport; the low-latency one,
# this project's default, sends every message at once on the putting thread.)
STEP_STREAM = {"express": True, "priority": zenoh.Priority.REAL_TIME, "congestion_control": zenoh.CongestionControl.DROP}
MUST_ARRIVE = {"express": True, "priority": zenoh.Priority.REAL_TIME, "congestion_control": zenoh.CongestionControl.BLOCK}
STATUS_STREAM = {"express": True, "priority": zenoh.Priority.INTERACTIVE_HIGH,
                 "congestion_control": zenoh.CongestionControl.DROP}
