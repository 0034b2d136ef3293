"""The simulator's allocator link over Zenoh: each ``step`` puts one demand bundle on ``mpca/<id>/demand`` and
takes the command with the same sequence number from ``mpca/<id>/surfaces`` (lockstep or real time, see
``transport_link``). The link waits for the allocator's liveliness token before the first step; when the token
goes away it holds the last command (counted, reported once) and resumes as soon as the allocator is back.
"""
from __future__ import annotations

import json

from mpca.schemas import keys, wire
from mpca.schemas.contract import SAMPLE_PERIOD_S
from mpca.service.zenoh_session import MUST_ARRIVE, STEP_STREAM

from .transport_link import TransportLink


class ZenohLink(TransportLink):
    """A :class:`TransportLink` on an open Zenoh session."""

    name = "zenoh"

    def __init__(self, session, vehicle, vehicle_id: str = "x40a", clock: str = "lockstep",
                 period_s: float = SAMPLE_PERIOD_S, run_id: int | None = None):
        super().__init__(vehicle, clock, period_s, run_id)
        self.session, self.vehicle_id = session, vehicle_id
        self._publisher = session.declare_publisher(keys.demand(vehicle_id), **STEP_STREAM)
        self._failure_publisher = session.declare_publisher(keys.failure(vehicle_id), **MUST_ARRIVE)
        self._subscriber = session.declare_subscriber(keys.surfaces(vehicle_id), self._on_surfaces)
        self._status_subscriber = session.declare_subscriber(keys.status(vehicle_id), self._on_status)
        self._liveliness = session.liveliness().declare_subscriber(keys.alive_allocator(vehicle_id),
                                                                   self._on_liveliness, history=True)
        self._token = session.liveliness().declare_token(keys.alive_sim(vehicle_id))

    def send_demand(self, packet: bytes) -> None:
        self._publisher.put(packet)

    def send_failure(self, packet: bytes) -> None:
        self._failure_publisher.put(packet)

    def _on_surfaces(self, sample) -> None:
        try:
            self.deliver_commands(wire.decode_commands_packet(sample.payload.to_bytes()))
        except wire.WireError:
            return

    def _on_status(self, sample) -> None:
        try:
            self.deliver_status(wire.decode_status(wire.parse_packet(sample.payload.to_bytes())[0]))
        except wire.WireError:
            return

    def _on_liveliness(self, sample) -> None:
        self.set_alive(str(sample.kind).endswith("PUT"))

    def allocator_config(self, timeout_s: float = 2.0) -> dict | None:
        """The allocator's ``mpca/<id>/config`` document (vehicle, actuators, settings), or None."""
        for reply in self.session.get(keys.config(self.vehicle_id), timeout=timeout_s):
            try:
                return json.loads(reply.ok.payload.to_bytes())
            except (AttributeError, ValueError):
                continue
        return None

    def model_mismatch(self, timeout_s: float = 2.0) -> str | None:
        """Why the allocator's actuator model differs from this simulator's vehicle, or None when it matches
        (the paper's allocator knows the actuators: a mismatch would make the comparison meaningless)."""
        config = self.allocator_config(timeout_s)
        if config is None:
            return f"allocator {self.vehicle_id!r} did not answer its config query"
        theirs = config.get("surfaces", [])
        if len(theirs) != self.vehicle.m:
            return f"allocator {self.vehicle_id!r} has {len(theirs)} surfaces, this vehicle {self.vehicle.m}"
        for mine, other in zip(self.vehicle.surfaces, theirs):
            if abs(mine.zeta - other["zeta"]) > 1e-9 or abs(mine.omega_n_rad_s - other["omega_n_rad_s"]) > 1e-9:
                return (f"allocator {self.vehicle_id!r} models {other['name']} with zeta {other['zeta']:g}, "
                        f"omega_n {other['omega_n_rad_s']:g} rad/s; this run needs {mine.zeta:g}, "
                        f"{mine.omega_n_rad_s:g}")
        return None

    def close(self) -> None:
        for entity in (self._token, self._liveliness, self._subscriber, self._status_subscriber, self._publisher,
                       self._failure_publisher):
            try:
                entity.undeclare()
            except Exception:   # already gone with the session
                pass
