"""The daemon on MAVLink 2 over UDP, for HIL rigs and ground tools (docs/design.md §5).

``--mavlink udpin:127.0.0.1:14560``: one UDP socket; every datagram carries whole MAVLink 2 frames of the
project's dialect (which includes common.xml) and goes through the same parser and step path as Zenoh.

In: a demand bundle (MPCA_EFFECTIVENESS [+ MPCA_ACTUATOR_STATE] + MPCA_DEMAND); MPCA_FAILURE; COMMAND_LONG
MAV_CMD_INJECT_FAILURE with param1 = FAILURE_UNIT_SYSTEM_SERVO, param2 = failure type (STUCK: locked at its
present position; OFF: loss of all effectiveness; OK: cleared), param3 = instance, the surface number 1..m
in the vehicle file's order (0, "all", is refused), answered by COMMAND_ACK (ACCEPTED; DENIED for an unknown
surface; UNSUPPORTED for another unit or type).
A COMMAND_LONG is taken only when it is addressed to this component: target_system 0 (broadcast) or
``wire.ALLOCATOR_SYSID``, and target_component 0 or ``wire.ALLOCATOR_COMPID``; one for another system or component
is not ours, and gets no answer.
Out, to the peer that sent the demand: MPCA_SURFACE_COMMANDS and HIL_ACTUATOR_CONTROLS (commands normalised
to −1..1 by each surface's limits, vehicle order, channels beyond m zero; the LOCKSTEP flag set when the
demand asked for lockstep), and the STALE holds of its run. To every peer heard from (well-formed MAVLink) within
``PEER_TIMEOUT_S``, a ground station and a simulator at once: HEARTBEAT at 1 Hz (MAV_TYPE_ONBOARD_CONTROLLER,
autopilot MAV_AUTOPILOT_INVALID: a component, not an autopilot), MPCA_ALLOCATOR_STATUS and ACTUATOR_OUTPUT_STATUS
(the last commands, normalised as above) at 5 Hz.

``--mavlink-tlog FILE`` writes every frame in and out to a telemetry log (pymavlink's tlog: each frame after its
8-byte big-endian Unix time in µs), by a background thread; ``tools/mavlogdump.py FILE`` reads it with the dialect.

With ``--mavlink-key FILE`` the commands that change the allocator's state (COMMAND_LONG, MPCA_FAILURE) must
be signed with that key (MAVLink 2 signing); unsigned or badly signed ones are refused and counted. The file
holds the 32-byte key as 64 hex digits, or a passphrase whose SHA-256 is the key (MAVProxy's convention).
"""
from __future__ import annotations

import hashlib
import logging
import math
import queue
import socket
import struct
import threading
import time
from pathlib import Path

import numpy as np

from mpca.schemas import frames
from mpca.schemas import mavlink_mpca as mav
from mpca.schemas import wire

from mpca.schemas.contract import Failure, FailureKind
from mpca.schemas.contract import RejectCause

log = logging.getLogger("mpca.allocator.mavlink")

HEARTBEAT_PERIOD_S = 1.0
MAX_DATAGRAM = 65535
RECEIVE_BUFFER_BYTES = 4 << 20   # room for a burst: what the kernel drops the daemon can never count
SIGNED_IDS = (mav.MAVLINK_MSG_ID_COMMAND_LONG, mav.MAVLINK_MSG_ID_MPCA_FAILURE)  # they change the state
PEER_TIMEOUT_S = 5.0    # a peer not heard from this long gets no more heartbeats and status (a GCS says HEARTBEAT at 1 Hz)
MAX_PEERS = 16          # the peers kept; the one heard from longest ago makes room


def parse_address(address: str) -> tuple[str, int]:
    """``udpin:HOST:PORT`` (this end listens) to (host, port), with a clear error otherwise."""
    scheme, _, rest = address.partition(":")
    host, _, port = rest.rpartition(":")
    if scheme not in ("udpin", "udpout") or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"MAVLink address {address!r}: expected udpin:HOST:PORT, e.g. udpin:127.0.0.1:14560")
    return host, int(port)


def load_key(path: str | Path) -> bytes:
    """The 32-byte signing key from a file: 64 hex digits, or a passphrase (its SHA-256)."""
    text = Path(path).read_text(encoding="utf-8").strip()
    if not text:
        raise ValueError(f"{path}: empty signing key file")
    try:
        key = bytes.fromhex(text)
        if len(key) == 32:
            return key
    except ValueError:
        pass
    return hashlib.sha256(text.encode()).digest()


def normalised(command_rad: np.ndarray, lower: np.ndarray, upper: np.ndarray, channels: int) -> list[float]:
    """Commands mapped to −1..1 by the limits (lower → −1, upper → +1), padded with zeros to ``channels``."""
    values = 2.0 * (np.asarray(command_rad) - lower) / (upper - lower) - 1.0
    out = [0.0] * channels
    out[:len(values)] = [float(v) for v in np.clip(values, -1.0, 1.0)]
    return out


def addressed_to_us(command) -> bool:
    """Whether a COMMAND_LONG is for this component: broadcast (0) or our system, and 0 or our component."""
    return command.target_system in (0, wire.ALLOCATOR_SYSID) and command.target_component in (0, wire.ALLOCATOR_COMPID)


class TlogWriter:
    """Frames to a tlog file (8-byte big-endian Unix µs, then the frame), written by its own thread so that the
    step path only queues them."""

    _STAMP = struct.Struct(">Q")

    def __init__(self, path: str | Path):
        self.file = open(path, "ab")
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._write, name="tlog", daemon=True)
        self._thread.start()

    def log(self, data: bytes) -> None:
        self._queue.put((time.time(), data))

    def _write(self) -> None:
        while (item := self._queue.get()) is not None:
            stamp = self._STAMP.pack(int(item[0] * 1e6))
            self.file.write(b"".join(stamp + frame for frame in frames.spans(item[1])))

    def close(self) -> None:
        self._queue.put(None)
        self._thread.join(timeout=5.0)
        self.file.close()


class MavlinkEndpoint:
    """A transport of :class:`~mpca.service.daemon.AllocatorDaemon` on one UDP socket."""

    def __init__(self, address: str, vehicle, signing_key: bytes | None = None, tlog: str | Path | None = None):
        self.host, self.port = parse_address(address)
        self.vehicle, self.signing_key = vehicle, signing_key
        self._lower, self._upper = vehicle.lower_rad, vehicle.upper_rad
        self._packer = mav.MAVLink(None, srcSystem=wire.ALLOCATOR_SYSID, srcComponent=wire.ALLOCATOR_COMPID)
        self._verifier = None
        if signing_key is not None:   # a parser that checks signatures and keeps each stream's timestamps
            self._verifier = mav.MAVLink(None)
            self._verifier.robust_parsing = True
            self._verifier.signing.secret_key = signing_key
            self._verifier.signing.allow_unsigned_callback = lambda _mav, msg_id: msg_id not in SIGNED_IDS
        self._send_lock = threading.Lock()
        self._stop = threading.Event()
        self.peers: dict[tuple[str, int], float] = {}    # who spoke MAVLink to us, and when (monotonic)
        self.demand_peer: tuple[str, int] | None = None  # the sender of the last answered demand: STALE goes there
        self.tlog = None if tlog is None else TlogWriter(tlog)
        self.last_command = vehicle.preferred_rad.copy()
        self.refused_unsigned = 0
        self._threads: list[threading.Thread] = []

    def describe(self) -> str:
        return f"MAVLink udpin:{self.host}:{self.port}" + (" (signed commands)" if self.signing_key else "")

    # -- life cycle -----------------------------------------------------------------------------------
    def start(self, daemon) -> None:
        self.daemon = daemon
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
        self.sock.bind((self.host, self.port))
        self.sock.settimeout(0.2)
        for target in (self._receive_loop, self._heartbeat_loop):
            thread = threading.Thread(target=target, name=f"mavlink{target.__name__}", daemon=True)
            thread.start()
            self._threads.append(thread)

    def stop(self) -> None:
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout=2.0)
        self.sock.close()
        if self.tlog is not None:
            self.tlog.close()

    # -- peers ----------------------------------------------------------------------------------------
    def _heard(self, peer) -> None:
        with self._send_lock:
            self.peers[peer] = time.monotonic()
            if len(self.peers) > MAX_PEERS:
                del self.peers[min(self.peers, key=self.peers.get)]

    def recent_peers(self) -> list[tuple[str, int]]:
        """The peers heard from within ``PEER_TIMEOUT_S``: they get the heartbeats and the status."""
        now = time.monotonic()
        with self._send_lock:
            return [peer for peer, heard in self.peers.items() if now - heard <= PEER_TIMEOUT_S]

    # -- sending --------------------------------------------------------------------------------------
    def _send(self, data: bytes, peer) -> None:
        if peer is None:
            return
        with self._send_lock:
            try:
                self.sock.sendto(data, peer)
            except OSError as err:   # a peer gone away must not stop the endpoint
                log.debug("send to %s failed: %s", peer, err)
        if self.tlog is not None:
            self.tlog.log(data)

    def _broadcast(self, data: bytes) -> None:
        for peer in self.recent_peers():
            self._send(data, peer)

    def _frame(self, message) -> bytes:
        with self._send_lock:
            return message.pack(self._packer)

    def _reply_to(self, peer):
        def reply(outcome, packet: bytes) -> None:
            """The answer on the step thread; the demand's own packet gives the lockstep flag."""
            demand_packet = self.daemon.server.last_packet
            self.demand_peer = peer
            self.last_command = np.asarray(outcome.command_rad, dtype=float)
            controls = normalised(outcome.command_rad, self._lower, self._upper, 16)
            hil = mav.MAVLink_hil_actuator_controls_message(
                outcome.time_usec, controls, 0, mav.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP if demand_packet.lockstep else 0)
            self._send(packet + self._frame(hil), peer)
        return reply

    def publish_stale(self, outcome) -> None:
        self._send(self.daemon.server.commands_packet(outcome), self.demand_peer)

    def publish_status(self, packet: bytes) -> None:
        actuators = mav.MAVLink_actuator_output_status_message(
            int(time.time() * 1e6), (1 << self.vehicle.m) - 1,
            normalised(self.last_command, self._lower, self._upper, 32))
        self._broadcast(packet + self._frame(actuators))

    def _heartbeat_loop(self) -> None:
        while not self._stop.wait(HEARTBEAT_PERIOD_S):
            heartbeat = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID,
                                                      0, 0, mav.MAV_STATE_ACTIVE, 3)
            self._broadcast(self._frame(heartbeat))

    # -- receiving ------------------------------------------------------------------------------------
    def _receive_loop(self) -> None:
        while not self._stop.is_set():
            try:
                data, peer = self.sock.recvfrom(MAX_DATAGRAM)
            except socket.timeout:
                continue
            except OSError:
                if self._stop.is_set():
                    return
                continue
            if self.tlog is not None:
                self.tlog.log(data)
            self._dispatch(data, peer, time.perf_counter())

    def _signature_refused(self, data: bytes) -> bool:
        """With signing on: True when a state-changing frame in ``data`` is unsigned or badly signed."""
        if self._verifier is None:
            return False
        for message in self._verifier.parse_buffer(data) or []:
            if message.get_msgId() == mav.MAVLINK_MSG_ID_BAD_DATA and "signature" in str(getattr(message, "reason", "")):
                return True
        return False

    def _dispatch(self, data: bytes, peer, arrival_s: float) -> None:
        server = self.daemon.server
        if wire.is_demand_bundle(data):   # the common case, read once (the decode reuses this read)
            self._heard(peer)
            self.daemon.serve_demand(data, arrival_s, self._reply_to(peer))
            return
        try:
            messages = wire.parse_packet(data)
            kind = wire.classify(messages)
        except wire.WireError as err:   # garbage on the only input there is: counted as a rejected demand
            cause = RejectCause(int(err.cause))
            self.daemon.run(lambda: server.monitor.reject(cause, is_demand=True))
            server.log.warning(f"mavlink:{cause.name}", f"datagram from {peer} rejected ({cause.name}): {err}")
            return
        self._heard(peer)
        commands = [m for m in messages if m.get_msgId() == mav.MAVLINK_MSG_ID_COMMAND_LONG and addressed_to_us(m)]
        if kind == wire.PacketKind.DEMAND:   # a bundle the daemon will check and reject or answer
            self.daemon.serve_demand(data, arrival_s, self._reply_to(peer))
        elif kind == wire.PacketKind.FAILURE or commands:
            if self._signature_refused(data):
                self.refused_unsigned += 1
                self.daemon.run(lambda: server.monitor.reject(RejectCause.OTHER, is_demand=False))
                server.log.warning("mavlink:unsigned", f"unsigned or badly signed command from {peer} refused")
                for message in commands:
                    self._ack(message, mav.MAV_RESULT_DENIED, peer)
                return
            if kind == wire.PacketKind.FAILURE:
                self.daemon.failure(data, self._broadcast)
            for message in commands:
                self.daemon.run(lambda: self._command(message, peer))
        # other standard messages (a ground tool's HEARTBEAT, commands for other components) are heard and ignored

    def _ack(self, command, result: int, peer) -> None:
        ack = mav.MAVLink_command_ack_message(command.command, result, 0, 0, command.get_srcSystem(),
                                              command.get_srcComponent())
        self._send(self._frame(ack), peer)

    def _command(self, command, peer) -> None:
        """COMMAND_LONG on the step thread: MAV_CMD_INJECT_FAILURE for a servo, else UNSUPPORTED."""
        if command.command != mav.MAV_CMD_INJECT_FAILURE:
            self._ack(command, mav.MAV_RESULT_UNSUPPORTED, peer)
            return
        unit, kind, instance = int(command.param1), int(command.param2), command.param3
        kinds = {mav.FAILURE_TYPE_STUCK: FailureKind.LOCKED, mav.FAILURE_TYPE_OFF: FailureKind.LOSS,
                 mav.FAILURE_TYPE_OK: FailureKind.NONE}
        if unit != mav.FAILURE_UNIT_SYSTEM_SERVO or kind not in kinds:
            log.warning("failure injection refused: unit %d type %d (servo STUCK, OFF and OK only)", unit, kind)
            self._ack(command, mav.MAV_RESULT_UNSUPPORTED, peer)
            return
        if not (math.isfinite(instance) and instance == int(instance) and 1 <= instance <= self.vehicle.m):
            log.warning("failure injection refused: servo instance %r (surfaces are 1..%d)", instance, self.vehicle.m)
            self._ack(command, mav.MAV_RESULT_DENIED, peer)
            return
        surface = int(instance) - 1
        failure = Failure(surface, kinds[kind], position_rad=float(self.daemon.server.last_position[surface]),
                          loss_fraction=1.0 if kinds[kind] == FailureKind.LOSS else 0.0)
        self.daemon.monitor.set_failure(failure)
        log.warning("failure injected over MAVLink: surface %d (%s) %s", surface, self.vehicle.surfaces[surface].name,
                    failure.kind.name)
        self._ack(command, mav.MAV_RESULT_ACCEPTED, peer)
