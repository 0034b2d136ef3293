"""The MAVLink 2 endpoint over real UDP on 127.0.0.1: lockstep equals in-process, a common-dialect-only
client sees heartbeats and HIL_ACTUATOR_CONTROLS and injects and clears servo failures, a command for another
system or component is ignored, a ground station keeps its heartbeats while a simulator flies, malformed datagrams
and a bounded flood are counted, signing refuses unsigned failure commands, and a tlog of the traffic reads by name
with tools/mavlogdump.py."""
from __future__ import annotations

import hashlib
import socket
import subprocess
import sys
import threading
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
from tests.conftest import ROOT, STARTUP_S, free_port, wait_until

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

    def inject(self, instance: int, failure_type: int, unit: int = common.FAILURE_UNIT_SYSTEM_SERVO,
               target: tuple[int, int] = (1, 1), answered: bool = True) -> int | None:
        """MAV_CMD_INJECT_FAILURE to ``target`` (system, component); its ACK's result (``answered``), or None after
        a command the allocator must answer (an unsupported one, to the allocator) has been answered first."""
        self.seen.clear()
        message = self.writer.command_long_encode(*target, common.MAV_CMD_INJECT_FAILURE, 0, unit, failure_type,
                                                  instance, 0, 0, 0, 0)
        self.send(message.pack(self.writer))
        if answered:
            return self.wait_for("COMMAND_ACK", lambda m: m.command == common.MAV_CMD_INJECT_FAILURE).result
        probe = self.writer.command_long_encode(1, 1, common.MAV_CMD_DO_SET_MODE, 0, 0, 0, 0, 0, 0, 0, 0)
        self.send(probe.pack(self.writer))   # the same socket and receiving thread: answered after the first
        assert self.wait_for("COMMAND_ACK", lambda m: m.command == common.MAV_CMD_DO_SET_MODE).result == \
            common.MAV_RESULT_UNSUPPORTED
        acks = [m for m in self.seen if m.get_type() == "COMMAND_ACK" and m.command == common.MAV_CMD_INJECT_FAILURE]
        return acks[-1].result if acks else None

    def status(self, after_s: float = 0.0):
        """The allocator's next MPCA_ALLOCATOR_STATUS published after Unix time ``after_s`` (not in common.xml:
        decoded from its frame with our dialect)."""
        def statuses():
            self.pump()
            return [s for s in (wire.decode_status(wire.parse_packet(bytes(m.get_msgbuf()))[0]) for m in self.seen
                                if m.get_type() == "UNKNOWN_53005") if s.time_usec > after_s * 1e6]
        assert wait_until(statuses, 5.0), "no status"
        return statuses()[-1]


def simulator_link(allocator_processes, clock: str, *extra: str):
    """T1-1, an allocator with its actuators on MAVLink only, and a simulator link to it: (scenario, vehicle, port,
    link)."""
    scenario = get_scenario("T1-1")
    vehicle = scenario_vehicle(scenario)
    groups = {s.group: s.omega_n_rad_s for s in vehicle.surfaces}
    port = start(allocator_processes, "--actuators",
                 f"{vehicle.surfaces[0].zeta:g},{groups['wing']:g},{groups['tail']:g},{groups['body']:g}", *extra)
    return scenario, vehicle, port, MavlinkLink(vehicle, f"udpout:127.0.0.1:{port}", clock=clock)


def test_lockstep_over_mavlink_gives_the_in_process_numbers(allocator_processes):
    scenario, vehicle, _, link = simulator_link(allocator_processes, "lockstep")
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


def test_a_command_for_another_system_or_component_is_ignored(allocator_processes):
    port = start(allocator_processes)
    client = CommonClient(port)
    client.connect()
    client.demand(0, new_run=True)
    for target in ((42, 42), (1, 42), (42, 1)):   # another system, another component of ours, ...
        assert client.inject(3, common.FAILURE_TYPE_STUCK, target=target, answered=False) is None, target
    assert client.status(after_s=time.time()).failure_mask == 0
    assert client.inject(3, common.FAILURE_TYPE_STUCK, target=(0, 0)) == common.MAV_RESULT_ACCEPTED   # broadcast
    assert client.status(after_s=time.time()).failure_mask == 1 << 2
    assert client.inject(3, common.FAILURE_TYPE_OK, target=(1, 0)) == common.MAV_RESULT_ACCEPTED   # our system
    assert client.status(after_s=time.time()).failure_mask == 0


class GroundStation(CommonClient):
    """A ground station as MAVProxy is one: HEARTBEAT at 1 Hz from its own socket, listening all the while."""

    def __init__(self, port: int):
        super().__init__(port, sysid=255)
        self.heartbeats: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        hello = self.writer.heartbeat_encode(common.MAV_TYPE_GCS, common.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        next_hello = 0.0
        while not self._stop.is_set():
            if time.monotonic() >= next_hello:
                self.send(hello.pack(self.writer))
                next_hello = time.monotonic() + 1.0
            count = len(self.seen)
            self.pump(0.05)
            self.heartbeats += [time.monotonic() for m in self.seen[count:] if m.get_type() == "HEARTBEAT"]

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(5.0)


def test_a_ground_station_keeps_its_heartbeats_while_a_mavlink_simulator_flies(allocator_processes):
    # the daemon's own 20 ms budget (measured: 0 misses in 4 runs at load average 2.5 with a campaign running)
    scenario, vehicle, port, link = simulator_link(allocator_processes, "realtime")
    try:
        with GroundStation(port) as gcs:
            assert link.wait_for_allocator(15.0)
            assert wait_until(lambda: gcs.heartbeats, 5.0)
            flown = run(scenario, link, vehicle=vehicle, duration_s=10.0)
            flown_until = time.monotonic()
        statuses = [m for m in gcs.seen if m.get_type() == "UNKNOWN_53005"]
    finally:
        link.close()
    beats = np.array([b for b in gcs.heartbeats if b <= flown_until])
    gaps = np.diff(beats)
    print(f"ground station: {len(beats)} heartbeats, largest gap {gaps.max():.2f} s; simulator: "
          f"{link.stats.deadline_misses} deadline misses, {link.stats.late} late")
    assert len(beats) >= 10 and gaps.max() <= 2.0           # 1 Hz all through the flight
    assert statuses                                          # and the status at 5 Hz
    assert link.stats.deadline_misses == 0 and link.stats.allocator_losses == 0 and link.stats.held_allocator_away == 0
    assert flown.metrics.steps == 500 and not flown.metrics.unstable


def test_the_traffic_written_to_a_tlog_reads_by_name_with_mavlogdump(allocator_processes, tmp_path):
    tlog = tmp_path / "allocator.tlog"
    port = free_port()
    process = allocator_processes("--no-zenoh", "--mavlink", f"udpin:127.0.0.1:{port}", "--mavlink-tlog", str(tlog))
    client = CommonClient(port)
    client.connect()
    for k in range(3):
        client.demand(k, new_run=k == 0)
        client.wait_for("HIL_ACTUATOR_CONTROLS", lambda m, k=k: m.time_usec == k * 20_000)
    client.status()
    process.stop()   # the tlog is complete once the endpoint has stopped
    dump = subprocess.run([sys.executable, str(ROOT / "tools" / "mavlogdump.py"), str(tlog)], capture_output=True,
                          text=True, timeout=60, cwd=ROOT)
    assert dump.returncode == 0, dump.stderr
    types = {line.split()[2] for line in dump.stdout.splitlines() if line.count(" ") >= 2}
    assert {"MPCA_EFFECTIVENESS", "MPCA_DEMAND", "MPCA_SURFACE_COMMANDS", "MPCA_ALLOCATOR_STATUS", "HEARTBEAT",
            "HIL_ACTUATOR_CONTROLS", "ACTUATOR_OUTPUT_STATUS"} <= types, types
    assert not {t for t in types if t.startswith(("UNKNOWN", "BAD_DATA"))}, types
    plain = subprocess.run([sys.executable, "-m", "pymavlink.tools.mavlogdump", str(tlog)], capture_output=True,
                           text=True, timeout=60, cwd=ROOT)
    assert "UNKNOWN_53004" in plain.stdout   # what pymavlink's own dialects make of it: hence the wrapper


def test_the_links_datagram_reader_gives_pymavlinks_verdicts():
    """read_datagram (the answer read from its bytes, the rest by pymavlink) against parsing the whole datagram
    with pymavlink: the same report and messages, or WireError, for answers with HIL_ACTUATOR_CONTROLS after them,
    cut, corrupted and reordered."""
    from mpca.schemas import mavlink_mpca as mav
    from mpca.schemas.contract import Method
    from mpca.sim_client.mavlink_link import read_datagram

    def whole(data):   # the link's reading before read_datagram
        messages = wire.parse_packet(data)
        answers = [m for m in messages if m.get_msgId() == mav.MAVLINK_MSG_ID_MPCA_SURFACE_COMMANDS]
        return [wire.decode_commands(m) for m in answers], [m.get_type() for m in messages if m not in answers]

    def outcome(read, data):
        try:
            reports, others = read(data)
        except wire.WireError as err:
            return "ignored", err.cause
        return [(r.sequence, r.command_rad.tolist(), r.method) for r in reports], others

    rng = np.random.default_rng(5)
    packer = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    answer = wire.encode_commands_fields(1, 2, 3, rng.normal(0, 0.1, 6), np.zeros(3), np.zeros(6, np.uint8),
                                         Method.MOIC)
    hil = mav.MAVLink_hil_actuator_controls_message(1, [0.1] * 16, 0, 1).pack(packer)
    cases = [answer + hil, answer, hil + answer, answer + answer, hil]
    cases += [(answer + hil)[:cut] for cut in range(1, len(answer + hil), 9)]
    for _ in range(40):
        data = bytearray(answer + hil)
        data[int(rng.integers(len(data)))] ^= 1 << int(rng.integers(8))
        cases.append(bytes(data))

    def fast(data):   # as the link reads it now
        report, messages = read_datagram(data)
        answers = [m for m in messages if m.get_msgId() == mav.MAVLINK_MSG_ID_MPCA_SURFACE_COMMANDS]
        return ([report] if report is not None else []) + [wire.decode_commands(m) for m in answers], \
            [m.get_type() for m in messages if m not in answers]
    for data in cases:
        assert outcome(fast, data) == outcome(whole, data), data
