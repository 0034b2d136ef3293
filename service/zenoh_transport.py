"""The daemon on Zenoh (``docs/design.md`` §5): ``mpca/<id>/{demand,failure}`` in, ``mpca/<id>/{surfaces,status}``
out, the liveliness token ``mpca/<id>/alive/allocator`` (declared last: ready to serve) and the queryable
``mpca/<id>/config`` (the loaded vehicle and settings as JSON, and ``serving_since_unix_s``, the wall-clock time the
token was declared). Sessions come from ``zenoh_session``.
"""
from __future__ import annotations

import json
import time

from mpca.schemas import keys

from .zenoh_session import STATUS_STREAM, STEP_STREAM


class ZenohTransport:
    """One vehicle id's allocator on a Zenoh session; ``start(daemon)`` hands it an ``AllocatorDaemon``."""

    def __init__(self, session, vehicle_id: str, config_json: dict | None = None):
        self.session, self.vehicle_id = session, keys.validate_vehicle_id(vehicle_id)
        self.config_json = config_json or {}
        self._declared: list = []

    def describe(self) -> str:
        return f"Zenoh mpca/{self.vehicle_id}/*"

    def start(self, daemon) -> None:
        self.daemon, s, vid = daemon, self.session, self.vehicle_id
        self._surfaces = s.declare_publisher(keys.surfaces(vid), **STEP_STREAM)
        self._status = s.declare_publisher(keys.status(vid), **STATUS_STREAM)
        self._declared += [
            s.declare_subscriber(keys.demand(vid), self._on_demand),
            s.declare_subscriber(keys.failure(vid), self._on_failure),
            s.declare_queryable(keys.config(vid), self._on_config_query),
            s.declare_queryable(keys.timing(vid), self._on_timing_query),
            self._surfaces, self._status,
        ]
        self._declared.append(s.liveliness().declare_token(keys.alive_allocator(vid)))
        # when it began to serve (wall clock), in the config document: clients measure their resumption from it
        self.config_json["serving_since_unix_s"] = time.time()

    def stop(self) -> None:
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except Exception:   # the session may already be closed: nothing left to undeclare
                pass

    def _on_demand(self, sample) -> None:
        arrival_s = time.perf_counter()
        self.daemon.serve_demand(sample.payload.to_bytes(), arrival_s, self.publish_commands)

    def _on_failure(self, sample) -> None:
        self.daemon.failure(sample.payload.to_bytes(), self.publish_status)

    def _on_config_query(self, query) -> None:
        query.reply(keys.config(self.vehicle_id), json.dumps(self.config_json))

    def _on_timing_query(self, query) -> None:
        """Where the time of the recent steps went, per stage (µs percentiles), and the monitor's compute times
        (read outside the step lock: a client that asks often does not hold up the steps)."""
        timing = self.daemon.timing()
        query.reply(keys.timing(self.vehicle_id), json.dumps(timing))

    def publish_commands(self, outcome, packet: bytes) -> None:
        self._surfaces.put(packet)

    def publish_stale(self, outcome) -> None:
        self._surfaces.put(self.daemon.server.commands_packet(outcome))

    def publish_status(self, packet: bytes) -> None:
        self._status.put(packet)
