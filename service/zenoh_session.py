"""Zenoh sessions as this project opens them: explicit endpoints, no scouting (docs/design.md §8).

Zenoh's defaults listen on every interface and scout by multicast; here multicast and gossip scouting are
always off and every endpoint is given explicitly (loopback by default), for the daemon, the simulator,
the tests and the demo alike.
"""
from __future__ import annotations

import json
import time

import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
RETRY_INTERVAL_S = 0.05   # between attempts to reach a router that is not listening yet
MODES = ("peer", "client", "router")


def session_config(mode: str = "peer", listen: list[str] | tuple = (), connect: list[str] | tuple = ()) -> zenoh.Config:
    """A Zenoh config with scouting off and only the given endpoints (e.g. ``tcp/127.0.0.1:7447``)."""
    if mode not in MODES:
        raise ValueError(f"unknown Zenoh mode {mode!r}; expected one of {MODES}")
    for endpoint in (*listen, *connect):
        if not isinstance(endpoint, str) or "/" not in endpoint:
            raise ValueError(f"Zenoh endpoint {endpoint!r}: expected e.g. {DEFAULT_ENDPOINT!r}")
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return config


def open_session(mode: str = "peer", listen=(), connect=(), retry_s: float = 0.0) -> zenoh.Session:
    """Open a session with :func:`session_config`. A client fails at once when its router is not up yet:
    ``retry_s`` > 0 keeps trying (every 50 ms) until then, and raises the last error after."""
    deadline = time.monotonic() + retry_s
    while True:
        try:
            return zenoh.open(session_config(mode, listen, connect))
        except zenoh.ZError:
            if time.monotonic() >= deadline:
                raise
            time.sleep(RETRY_INTERVAL_S)


# Quality of service of the step path's streams, on both sides: not batched (express), at the highest priority,
# and dropped rather than queued when a link backs up: a late demand or command is worth nothing, and a blocked
# publisher would stall the step. Failure reports must arrive: they wait (BLOCK) at the same priority, so they
# stay in order with the demands.
STEP_STREAM = {"express": True, "priority": zenoh.Priority.REAL_TIME, "congestion_control": zenoh.CongestionControl.DROP}
MUST_ARRIVE = {"express": True, "priority": zenoh.Priority.REAL_TIME, "congestion_control": zenoh.CongestionControl.BLOCK}
STATUS_STREAM = {"express": True, "priority": zenoh.Priority.INTERACTIVE_HIGH,
                 "congestion_control": zenoh.CongestionControl.DROP}
