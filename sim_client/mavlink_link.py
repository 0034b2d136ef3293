"""The simulator's allocator link over MAVLink 2 on UDP (``udpout:127.0.0.1:14560``), as a HIL rig would
connect: each ``step`` sends the demand bundle as one datagram and takes MPCA_SURFACE_COMMANDS with the same
sequence number (lockstep or real time, see ``transport_link``). The allocator counts as alive while its
HEARTBEATs (1 Hz) keep coming: none for ``HEARTBEAT_LOSS_S`` and the link holds the last command.
"""
from __future__ import annotations

import socket
import threading
import time

from mpca.schemas import mavlink_mpca as mav
from mpca.schemas import wire

from .transport_link import TransportLink

from mpca.schemas.contract import SAMPLE_PERIOD_S

HEARTBEAT_LOSS_S = 3.0      # three missed heartbeats: the allocator is taken for gone
HELLO_PERIOD_S = 0.5        # our own HEARTBEAT until the allocator has heard us (it sends to the peers it hears)


def parse_target(address: str) -> tuple[str, int]:
    """``udpout:HOST:PORT`` (the allocator listens there) to (host, port)."""
    scheme, _, rest = address.partition(":")
    host, _, port = rest.rpartition(":")
    if scheme != "udpout" or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"MAVLink address {address!r}: expected udpout:HOST:PORT, e.g. udpout:127.0.0.1:14560")
    return host, int(port)


_COMMANDS_ID = mav.MAVLINK_MSG_ID_MPCA_SURFACE_COMMANDS.to_bytes(3, "little")


def read_datagram(data: bytes) -> tuple:
    """(the answer's report or None, the other messages) of one datagram; WireError when any of its frames is not
    valid MAVLink 2 (the datagram is then ignored). The allocator's answer (MPCA_SURFACE_COMMANDS, then
    HIL_ACTUATOR_CONTROLS) is read from its bytes (``wire.decode_commands_packet``) and only the rest by
    pymavlink: half the time of parsing the whole datagram with it (~110 -> ~60 µs, measured)."""
    answer_first = len(data) >= 12 and data[0] == mav.PROTOCOL_MARKER_V2 and not data[2] and data[7:10] == _COMMANDS_ID
    cut = 12 + data[1] if answer_first else 0   # where its first frame ends (unsigned MAVLink 2: header 10, CRC 2)
    if not 0 < cut <= len(data):
        return None, wire.parse_packet(data)
    report = wire.decode_commands_packet(data[:cut])
    return report, wire.parse_packet(data[cut:]) if cut < len(data) else []


class MavlinkLink(TransportLink):
    """A :class:`TransportLink` on a UDP socket bound to 127.0.0.1 (any port)."""

    name = "mavlink"

    def __init__(self, vehicle, address: str = "udpout:127.0.0.1:14560", clock: str = "lockstep",
                 period_s: float = SAMPLE_PERIOD_S, run_id: int | None = None, signing_key: bytes | None = None):
        super().__init__(vehicle, clock, period_s, run_id)
        self.target = parse_target(address)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self._packer = mav.MAVLink(None, srcSystem=wire.SIM_SYSID, srcComponent=wire.SIM_COMPID)
        if signing_key is not None:
            self._packer.signing.secret_key = signing_key
            self._packer.signing.sign_outgoing = True
            self._packer.signing.timestamp = int((time.time() - 1420070400) * 100_000)
        self._last_heartbeat = -float("inf")
        self._stop = threading.Event()
        self._receiver = threading.Thread(target=self._receive_loop, name="mavlink-link", daemon=True)
        self._receiver.start()

    def _hello(self) -> None:
        heartbeat = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GENERIC, mav.MAV_AUTOPILOT_INVALID, 0, 0,
                                                  mav.MAV_STATE_ACTIVE, 3)
        self.sock.sendto(heartbeat.pack(self._packer), self.target)

    def wait_for_allocator(self, timeout_s: float = 10.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while not self._alive.is_set() and time.monotonic() < deadline:
            self._hello()
            self._alive.wait(HELLO_PERIOD_S)
        return self._alive.is_set()

    def send_demand(self, packet: bytes) -> None:
        if time.monotonic() - self._last_heartbeat > HEARTBEAT_LOSS_S:
            self.set_alive(False)
        self.sock.sendto(packet, self.target)

    def send_failure(self, packet: bytes) -> None:
        if self._packer.signing.sign_outgoing:   # re-pack signed: failure reports change the allocator's state
            packet = b"".join(m.pack(self._packer) for m in wire.parse_packet(packet))
        self.sock.sendto(packet, self.target)

    def send_command(self, message) -> None:
        """Any other message to the allocator (e.g. COMMAND_LONG), signed when a key is set."""
        self.sock.sendto(message.pack(self._packer), self.target)

    def _receive_loop(self) -> None:
        while not self._stop.is_set():
            try:
                data, _ = self.sock.recvfrom(65535)
            except (socket.timeout, OSError):
                if self._alive.is_set() and time.monotonic() - self._last_heartbeat > HEARTBEAT_LOSS_S:
                    self.set_alive(False)
                continue
            try:
                report, messages = read_datagram(data)
            except wire.WireError:
                continue
            if report is not None:
                self.deliver_commands(report)
            for message in messages:
                msg_id = message.get_msgId()
                if msg_id == mav.MAVLINK_MSG_ID_HEARTBEAT:
                    self._last_heartbeat = time.monotonic()
                    self.set_alive(True)
                elif msg_id == mav.MAVLINK_MSG_ID_MPCA_SURFACE_COMMANDS:
                    self.deliver_commands(wire.decode_commands(message))
                elif msg_id == mav.MAVLINK_MSG_ID_MPCA_ALLOCATOR_STATUS:
                    self.deliver_status(wire.decode_status(message))

    def close(self) -> None:
        self._stop.set()
        self._receiver.join(timeout=1.0)
        self.sock.close()
