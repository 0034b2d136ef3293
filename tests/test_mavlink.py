"""The MAVLink 2 endpoint over real UDP on 127.0.0.1: lockstep equals in-process, a common-dialect-only
client sees heartbeats and HIL_ACTUATOR_CONTROLS and injects and clears servo failures, malformed datagrams and a
bounded flood are counted, signing refuses unsigned failure commands."""
from __future__ import annotations

import hashlib
import socket
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common

from mpca.schemas import wire
from mpca.schemas.contract import Demand
from mpca.schemas.vehicle import load_vehicle
from mpca.sim_client.loop import run, scenario_vehicle
from mpca.sim_client.mavlink_link import MavlinkLink
from mpca.sim_client.scenarios import get_scenario
from mpca.sim_client.wire_link import WireLink
from tests.conftest import STARTUP_S, free_port, wait_until

VEHICLE = load_vehicle()
G = VEHICLE.effectiveness()


def start(allocator_processes, *extra) -> int:
    port = free_port()
    allocator_processes("--no-zenoh", "--mavlink", f"udpin:127.0.0.1:{port}", *extra)
    return port


class CommonClient:
    """A peer that knows only pymavlink's common dialect for what it reads and sends (a ground tool), and
    sends demand bundles as a HIL rig built from our schema would."""

    def __init__(self, port: int, key: bytes | None = None, sysid: int = 255):
        self.target = ("127.0.0.1", port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.reader = common.MAVLink(None)
        self.reader.robust_parsing = True
        self.writer = common.MAVLink(None, srcSystem=sysid, srcComponent=190)
        if key is not None:
            self.writer.signing.secret_key = key
            self.writer.signing.sign_outgoing = True
            self.writer.signing.timestamp = int((time.time() - 1420070400) * 100_000)
        self.seen: list = []

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, self.target)

    def connect(self, timeout_s: float = STARTUP_S):
        """Say HEARTBEAT until the allocator's own comes back (it answers the peer it last heard)."""
        hello = self.writer.heartbeat_encode(common.MAV_TYPE_GCS, common.MAV_AUTOPILOT_INVALID, 0, 0, 0)

        def heard():
            self.send(hello.pack(self.writer))
            self.pump(0.2)
            return [m for m in self.seen if m.get_type() == "HEARTBEAT"]
        assert wait_until(heard, timeout_s), "the allocator never answered"
        return heard()[-1]

    def demand(self, sequence: int, new_run: bool = False) -> None:
        d = Demand(y_des=G @ VEHICLE.preferred_rad + np.array([0.3, -0.2, 0.05]), effectiveness=G)
        self.send(wire.encode_demand(d, run_id=3, sequence=sequence, time_usec=sequence * 20_000,
                                     new_run=new_run, lockstep=True))

    def pump(self, seconds: float = 0.05) -> None:
        """Read what arrives for ``seconds`` (the allocator keeps sending: STALE holds, status, heartbeats)."""
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            try:
                data, _ = self.sock.recvfrom(65535)
            except socket.timeout:
                continue
            self.seen += [m for m in (self.reader.parse_buffer(data) or []) if m.get_type() != "BAD_DATA"]

    def wait_for(self, kind: str, predicate=lambda m: True, timeout_s: float = 5.0):
        def found():
            self.pump()
            return [m for m in self.seen if m.get_type() == kind and predicate(m)]
        assert wait_until(found, timeout_s), f"no {kind}; seen {sorted({m.get_type() for m in self.seen})}"
        return found()[-1]

    def inject(self, instance: int, failure_type: int, unit: int = common.FAILURE_UNIT_SYSTEM_SERVO) -> int:
        self.seen.clear()
        message = self.writer.command_long_encode(1, 1, common.MAV_CMD_INJECT_FAILURE, 0, unit, failure_type,
                                                  instance, 0, 0, 0, 0)
        self.send(message.pack(self.writer))
        return self.wait_for("COMMAND_ACK", lambda m: m.command == common.MAV_CMD_INJECT_FAILURE).result


def test_lockstep_over_mavlink_gives_the_in_process_numbers(allocator_processes):
    scenario = get_scenario("T1-1")
    vehicle = scenario_vehicle(scenario)
    groups = {s.group: s.omega_n_rad_s for s in vehicle.surfaces}
    port = start(allocator_processes, "--actuators",
                 f"{vehicle.surfaces[0].zeta:g},{groups['wing']:g},{groups['tail']:g},{groups['body']:g}")
    link = MavlinkLink(vehicle, f"udpout:127.0.0.1:{port}", clock="lockstep")
    try:
        assert link.wait_for_allocator(STARTUP_S)
        over_mavlink = run(scenario, link, vehicle=vehicle)
        in_process = run(scenario, WireLink(vehicle), vehicle=vehicle)
        assert link.stats.lost == 0 and over_mavlink.metrics.steps == 2500
        np.testing.assert_array_equal(over_mavlink.command, in_process.command)
        assert over_mavlink.metrics.pitch_mse == pytest.approx(in_process.metrics.pitch_mse, rel=0, abs=1e-9)
    finally:
        link.close()


def test_a_common_dialect_client_sees_heartbeats_and_hil_controls_and_injects_failures(allocator_processes):
    port = start(allocator_processes)
    client = CommonClient(port)
    heartbeat = client.connect()
    client.demand(0, new_run=True)
    assert heartbeat.type == common.MAV_TYPE_ONBOARD_CONTROLLER and heartbeat.autopilot == common.MAV_AUTOPILOT_INVALID
    hil = client.wait_for("HIL_ACTUATOR_CONTROLS")
    assert hil.flags & common.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP and hil.time_usec == 0
    assert all(-1.0 <= c <= 1.0 for c in hil.controls) and all(c == 0.0 for c in hil.controls[VEHICLE.m:])
    assert client.wait_for("ACTUATOR_OUTPUT_STATUS").active == (1 << VEHICLE.m) - 1

    assert client.inject(3, common.FAILURE_TYPE_STUCK) == common.MAV_RESULT_ACCEPTED   # right tail (surface 2)
    controls = []
    for k in range(1, 30):
        client.demand(k)
        controls.append(client.wait_for("HIL_ACTUATOR_CONTROLS", lambda m, k=k: m.time_usec == k * 20_000).controls)
    locked = np.array(controls)[:, 2]
    band = 2 * np.radians(0.05) / (VEHICLE.upper_rad[2] - VEHICLE.lower_rad[2])   # ±0.05 deg, normalised
    assert np.ptp(locked) <= 2 * band + 1e-6
    assert np.ptp(np.array(controls)[:, 3]) > 10 * band     # the left tail moves to make up for it

    assert client.inject(3, common.FAILURE_TYPE_OK) == common.MAV_RESULT_ACCEPTED      # cleared
    assert client.inject(9, common.FAILURE_TYPE_STUCK) == common.MAV_RESULT_DENIED     # no surface 9
    assert client.inject(0, common.FAILURE_TYPE_STUCK) == common.MAV_RESULT_DENIED     # "all" is not offered
    assert client.inject(3, common.FAILURE_TYPE_SLOW) == common.MAV_RESULT_UNSUPPORTED
    assert client.inject(3, common.FAILURE_TYPE_STUCK, unit=common.FAILURE_UNIT_SENSOR_GPS) == \
        common.MAV_RESULT_UNSUPPORTED


def test_malformed_datagrams_and_a_bounded_flood_are_counted(allocator_processes):
    port = start(allocator_processes)
    client = CommonClient(port)
    client.connect()
    client.demand(0, new_run=True)
    good = wire.encode_demand(Demand(y_des=np.zeros(3), effectiveness=G), run_id=3, sequence=1, time_usec=0)
    flipped = bytearray(good)
    flipped[30] ^= 0x55
    bad = [bytes(flipped), good[:40], b"\x00" * 5, wire.encode_demand(
        Demand(y_des=np.array([np.nan, 0, 0]), effectiveness=G), run_id=3, sequence=1, time_usec=0)]
    rng = np.random.default_rng(11)
    flood = [rng.bytes(int(n)) for n in rng.integers(1, 1400, size=1000)]
    statuses = []

    def poll():   # MPCA_ALLOCATOR_STATUS is not in common: read it with our own dialect
        try:
            data, _ = client.sock.recvfrom(65535)
        except socket.timeout:
            return False
        for message in wire.parse_packet(data):
            if message.get_msgId() == wire.mav.MAVLINK_MSG_ID_MPCA_ALLOCATOR_STATUS:
                statuses.append(wire.decode_status(message))
        return bool(statuses) and statuses[-1].received >= 1 + len(bad) + len(flood) + 1

    sent = 1
    for start_at in range(0, len(bad + flood), 100):   # bounded: 1004 datagrams to 127.0.0.1 in bursts of 100
        burst = (bad + flood)[start_at:start_at + 100]
        for datagram in burst:
            client.send(datagram)
        sent += len(burst)
        assert wait_until(lambda: poll() or (statuses and statuses[-1].received >= sent), 15.0), statuses[-1:]
    client.demand(2)
    assert wait_until(poll, 15.0), statuses[-1:] if statuses else "no status"
    final = statuses[-1]
    assert final.received == final.answered + final.rejected
    assert final.answered == 2 and final.rejected == len(bad) + len(flood)
    assert final.rejected_by_cause[wire.RejectCause.BAD_CRC] >= 1
    assert final.rejected_by_cause[wire.RejectCause.NOT_FINITE] == 1
    client.demand(3)
    assert client.wait_for("HIL_ACTUATOR_CONTROLS", lambda m: m.time_usec == 60_000)   # still serving


def test_with_signing_an_unsigned_failure_command_is_refused(allocator_processes, tmp_path):
    key_file = tmp_path / "key"
    key_file.write_text("correct horse battery staple")
    port = start(allocator_processes, "--mavlink-key", str(key_file))
    key = hashlib.sha256(b"correct horse battery staple").digest()
    # three ground stations (their own system ids: a signing stream's timestamps are kept per sender)
    unsigned = CommonClient(port, sysid=250)
    signed, wrong = CommonClient(port, key=key, sysid=251), CommonClient(port, key=b"\x01" * 32, sysid=252)
    unsigned.connect()
    unsigned.demand(0, new_run=True)
    assert unsigned.inject(3, common.FAILURE_TYPE_STUCK) == common.MAV_RESULT_DENIED
    assert wrong.inject(3, common.FAILURE_TYPE_STUCK) == common.MAV_RESULT_DENIED
    assert signed.inject(3, common.FAILURE_TYPE_STUCK) == common.MAV_RESULT_ACCEPTED
    signed.demand(1)   # demands need no signature
    assert signed.wait_for("HIL_ACTUATOR_CONTROLS", lambda m: m.time_usec == 20_000)
