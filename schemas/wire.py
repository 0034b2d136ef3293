"""The one parser and encoder of the wire (docs/design.md §5, §7), shared by the Zenoh and UDP transports.

Every Zenoh sample and every UDP datagram (a *packet*) carries one or more whole MAVLink 2 frames of the
``mpca.xml`` dialect. :func:`parse_packet` turns a packet into messages or raises :class:`WireError` with a
:class:`RejectCause`; the ``decode_*`` functions check the messages against the vehicle (m surfaces) and return
domain objects; the ``encode_*`` functions build packets. Nothing here touches sockets or clocks.

Decisions:

* Sources. Frames are sent with the constants below; decoders accept any sysid/compid. The allocator plays
  the vehicle's autopilot for tools that know only common.xml (it is the component that commands the surfaces,
  sender of HEARTBEAT and HIL_ACTUATOR_CONTROLS), so it is sysid 1, compid ``MAV_COMP_ID_AUTOPILOT1``; the
  simulator is a separate component of the same system, compid ``MAV_COMP_ID_USER1``.
* Header seq (uint8). Demand-bundle and command frames carry the low byte of the step sequence; failure and
  status frames carry ``link_seq`` (default 0).
* Padding. Unused entries (effectiveness columns, actuator entries, command entries m..7; preview rows n..9)
  must be exactly 0: a non-zero one means the sender packed with the wrong stride, and is rejected as
  BAD_DIMENSION.
* Check order, first failure wins: frame level (BAD_CRC, UNKNOWN_ID, INCOMPLETE, OTHER), bundle structure
  (INCOMPLETE, OTHER), counts (BAD_DIMENSION), values (NOT_FINITE), padding (BAD_DIMENSION), ranges and enum
  values (OTHER). Sequence order (SEQUENCE_BACKWARDS) needs state and is the daemon's check.
* The step path (:func:`decode_demand_packet`, :func:`decode_commands_packet`) first reads a well-formed bundle
  or answer whole, with one ``struct`` per layout (``_valid_bundle``, ``_valid_commands``), and takes it only if
  it passes every check; anything else goes on to the checks above, in that order, which give the verdict. So a
  verdict never depends on which path read the packet (``tests/test_frames.py`` checks both against pymavlink).
* Parsing the dialect's own well-formed frames skips pymavlink (``frames``); anything else uses a fresh
  robust-parsing pymavlink parser per packet (safe from any thread); pymavlink's ``MAV_IGNORE_CRC`` switch is
  forced off. Signed frames are accepted without checking the signature.
* A demand without preview (n = 0) decodes with ``preview=None``; without actuator state, ``actuator_state=None``.
* Encoders check shapes and integer ranges (ValueError) but not finiteness: a NaN is sent as NaN and the
  receiver rejects it. Values beyond float32 range become ±inf.
"""
from __future__ import annotations

import math
import operator
import re
import struct
from dataclasses import dataclass
from enum import Enum, IntFlag
from typing import Iterable, Sequence

import numpy as np

from . import frames
from . import mavlink_mpca as mav
from .contract import (AXES, MAX_PREVIEW_STEPS, MAX_SURFACES, WIRE_REJECT_CAUSES, AllocationResult, Demand, Failure,
                       FailureKind, Method, RejectCause, SolveStatus, StatusFlags)

# pymavlink's MAV_IGNORE_CRC environment switch would let corrupt frames through: never on this wire.
mav.MAVLINK_IGNORE_CRC = 0

SIM_SYSID = 1
SIM_COMPID = mav.MAV_COMP_ID_USER1            # 25
ALLOCATOR_SYSID = 1
ALLOCATOR_COMPID = mav.MAV_COMP_ID_AUTOPILOT1  # 1

MAVLinkMessage = mav.MAVLink_message


class DemandFlags(IntFlag):
    """Flags of a demand bundle; mirrors MPCA_DEMAND_FLAGS."""

    NONE = 0
    HAS_ACTUATOR_STATE = 1
    NEW_RUN = 2
    LOCKSTEP = 4


class PacketKind(Enum):
    """What a packet carries (see :func:`classify`)."""

    DEMAND = "demand"        # a demand bundle (decode_demand)
    FAILURE = "failure"      # one or more MPCA_FAILURE (decode_failure each)
    COMMANDS = "commands"    # MPCA_SURFACE_COMMANDS (decode_commands)
    STATUS = "status"        # MPCA_ALLOCATOR_STATUS (decode_status)
    STANDARD = "standard"    # common.xml messages only (HEARTBEAT, COMMAND_LONG, ...)


class WireError(ValueError):
    """A packet or message that must be rejected; ``cause`` says why (counted per cause)."""

    def __init__(self, cause: RejectCause, message: str) -> None:
        self.cause = RejectCause(cause)
        super().__init__(f"{self.cause.name}: {message}")


# ---------------------------------------------------------------------------------------------- parsing

_BUNDLE_IDS = (mav.MAVLINK_MSG_ID_MPCA_EFFECTIVENESS, mav.MAVLINK_MSG_ID_MPCA_ACTUATOR_STATE,
               mav.MAVLINK_MSG_ID_MPCA_DEMAND)
_BUNDLE_ID_SET = frozenset(_BUNDLE_IDS)
_KIND_BY_ID = {**{i: PacketKind.DEMAND for i in _BUNDLE_IDS},
               mav.MAVLINK_MSG_ID_MPCA_FAILURE: PacketKind.FAILURE,
               mav.MAVLINK_MSG_ID_MPCA_SURFACE_COMMANDS: PacketKind.COMMANDS,
               mav.MAVLINK_MSG_ID_MPCA_ALLOCATOR_STATUS: PacketKind.STATUS}


def _new_parser() -> mav.MAVLink:
    parser = mav.MAVLink(None)
    parser.robust_parsing = True  # bad data comes back as BAD_DATA messages instead of exceptions
    return parser


def _bad_data_cause(reason: str) -> RejectCause:
    if "CRC" in reason:
        return RejectCause.BAD_CRC
    if "prefix" in reason or "length" in reason:
        return RejectCause.INCOMPLETE
    return RejectCause.OTHER


def parse_packet(data: bytes) -> list[MAVLinkMessage]:
    """All frames of one packet, in order; WireError on the first frame that is not a valid MAVLink 2 frame.

    Causes: BAD_CRC (CRC or CRC_EXTRA mismatch: corrupt, or a peer built from another schema), UNKNOWN_ID (id not
    in the dialect), INCOMPLETE (empty packet, bytes that are not a frame, a frame cut short, a MAVLink 1 frame),
    OTHER (anything else the codec refuses). Raises nothing but WireError for any byte string.
    """
    data = bytes(data)
    if not data:
        raise WireError(RejectCause.INCOMPLETE, "empty packet")
    fast = frames.parse(data)   # the dialect's own well-formed frames; anything else takes pymavlink's path
    if fast is not None:
        return fast
    parser = _new_parser()
    try:
        messages = parser.parse_buffer(data) or []
        leftover = parser.buf_len()
    except Exception as exc:  # defensive: robust parsing should never raise
        raise WireError(RejectCause.OTHER, f"codec error: {exc}") from exc
    for index, msg in enumerate(messages):
        if msg.get_msgId() == mav.MAVLINK_MSG_ID_BAD_DATA:
            cause = _bad_data_cause(str(getattr(msg, "reason", "")))
            raise WireError(cause, f"frame {index}: {msg.reason}")
        if msg.get_msgId() == mav.MAVLINK_MSG_ID_UNKNOWN:
            raise WireError(RejectCause.UNKNOWN_ID, f"frame {index}: message {msg.get_type()} not in the dialect")
        if msg.get_msgbuf()[0] != mav.PROTOCOL_MARKER_V2:
            raise WireError(RejectCause.INCOMPLETE, f"frame {index}: MAVLink 1 frame ({msg.get_type()}); "
                                                    "this wire carries MAVLink 2 only")
    if leftover:
        raise WireError(RejectCause.INCOMPLETE, f"{leftover} trailing byte(s) after {len(messages)} whole "
                                                "frame(s): a frame cut short")
    return messages


def classify(messages: Sequence[MAVLinkMessage]) -> PacketKind:
    """The kind of a parsed packet; WireError(INCOMPLETE) if empty, WireError(OTHER) if it mixes kinds."""
    if not messages:
        raise WireError(RejectCause.INCOMPLETE, "no messages")
    kinds = {_KIND_BY_ID.get(m.get_msgId(), PacketKind.STANDARD) for m in messages}
    if len(kinds) != 1:
        names = ", ".join(m.get_type() for m in messages)
        raise WireError(RejectCause.OTHER, f"packet mixes message kinds: {names}")
    return kinds.pop()


# ---------------------------------------------------------------------------------------------- helpers

def _sim_frame(message, seq: int) -> bytes:
    return frames.pack(message, seq, SIM_SYSID, SIM_COMPID)


def _allocator_frame(message, seq: int) -> bytes:
    return frames.pack(message, seq, ALLOCATOR_SYSID, ALLOCATOR_COMPID)


def _check_uint(name: str, value: int, bits: int) -> int:
    if type(value) is not int and (isinstance(value, bool) or not isinstance(value, (int, np.integer))) \
            or not 0 <= value < (1 << bits):
        raise ValueError(f"{name} must be an integer in [0, 2**{bits}), got {value!r}")
    return int(value)


def _shaped(values, shape: tuple[int, ...], name: str) -> np.ndarray:
    arr = np.asarray(values, dtype=np.float64)
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    return arr


def _f32(values, shape: tuple[int, ...], name: str) -> np.ndarray:
    with np.errstate(over="ignore", invalid="ignore"):   # beyond float32: ±inf; a signalling NaN: quiet
        return _shaped(values, shape, name).astype(np.float32)


def _expect(message: MAVLinkMessage, msg_id: int) -> None:
    if message.get_msgId() != msg_id:
        raise WireError(RejectCause.OTHER, f"expected {mav.mavlink_map[msg_id].msgname}, got {message.get_type()}")


def _finite(name: str, values: Iterable[float]) -> None:
    if not all(map(math.isfinite, values)):
        raise WireError(RejectCause.NOT_FINITE, f"{name} has a NaN or infinite value")


def _zero_padding(name: str, values: Sequence[float], used: int) -> None:
    if any(values[used:]):
        raise WireError(RejectCause.BAD_DIMENSION, f"{name}: unused entries {used}.. must be 0 (wrong stride?)")


def _check_m(m: int) -> int:
    if not 1 <= int(m) <= MAX_SURFACES:
        raise ValueError(f"surface count m must be 1..{MAX_SURFACES}, got {m}")
    return int(m)


# ---------------------------------------------------------------------------------------------- demand

@dataclass(slots=True)
class DemandPacket:
    """A decoded demand bundle: the step's identity, flight condition θ and the :class:`Demand`.

    Read-only by convention, not frozen: one is made per demand on the step path, and a frozen dataclass's
    ``__init__`` (``object.__setattr__`` per field) costs about 3 µs there, a plain one with slots 0.7 µs."""

    run_id: int
    sequence: int
    time_usec: int
    new_run: bool
    theta: tuple[float, float, float]   # Mach, alpha (rad), dynamic pressure (Pa)
    demand: Demand
    lockstep: bool = False              # the simulator waits for each command
    failure_mask: int = 0               # bit j: the client takes surface j's reported failure to be in force


_NO_THETA = (0.0, 0.0, 0.0)   # θ as the simulator's links send it
_U32, _U64 = 1 << 32, 1 << 64


def encode_demand(demand: Demand, *, run_id: int, sequence: int | None = None, time_usec: int,
                  theta: Sequence[float] = _NO_THETA, new_run: bool = False, lockstep: bool = False,
                  failure_mask: int = 0) -> bytes:
    """The demand-bundle packet: MPCA_EFFECTIVENESS, MPCA_ACTUATOR_STATE (if the demand has one), MPCA_DEMAND.

    ``sequence`` defaults to ``demand.sequence``. ``failure_mask``: the failures the client has reported and
    takes to be in force (bit j: surface j). ValueError for shapes the wire cannot carry (m outside 1..8, preview
    longer than 10, actuator state not 2m) or integers out of range.
    """
    seq = demand.sequence if sequence is None else sequence
    if not (type(failure_mask) is type(seq) is type(run_id) is type(time_usec) is int and 0 <= failure_mask < 256
            and 0 <= seq < _U32 and 0 <= run_id < _U32 and 0 <= time_usec < _U64):   # else: which one, and why
        failure_mask = _check_uint("failure_mask", failure_mask, MAX_SURFACES)
        seq = _check_uint("sequence", seq, 32)
        run_id = _check_uint("run_id", run_id, 32)
        time_usec = _check_uint("time_usec", time_usec, 64)
    g = np.asarray(demand.effectiveness, dtype=np.float64)
    if g.ndim != 2 or g.shape[0] != AXES or not 1 <= g.shape[1] <= MAX_SURFACES:
        raise ValueError(f"effectiveness must be (3, m) with 1 <= m <= {MAX_SURFACES}, got {g.shape}")
    m = g.shape[1]
    y_des = _shaped(demand.y_des, (AXES,), "y_des").tolist()
    theta = _NO_THETA if theta is _NO_THETA else _shaped(theta, (3,), "theta").tolist()
    n, preview = 0, ()
    if demand.preview is not None:
        rows = np.asarray(demand.preview, dtype=np.float64)
        if rows.ndim != 2 or rows.shape[1] != AXES or rows.shape[0] > MAX_PREVIEW_STEPS:
            raise ValueError(f"preview must be (n, 3) with n <= {MAX_PREVIEW_STEPS}, got {rows.shape}")
        n, preview = rows.shape[0], rows.ravel().tolist()
    state = None if demand.actuator_state is None else _shaped(demand.actuator_state, (2 * m,), "actuator_state")
    flags = (_NEW_RUN if new_run else 0) | (_LOCKSTEP if lockstep else 0) | (_HAS_STATE if state is not None else 0)
    if state is None:
        floats = [theta, *g.tolist(), y_des, preview]
    else:
        state = state.tolist()
        floats = [theta, *g.tolist(), y_des, preview, state[:m], state[m:]]
    head = (time_usec, run_id, seq, flags, n, failure_mask, m)
    try:
        return _bundle_frames(head, *floats)
    except OverflowError:   # a value beyond float32's range: sent as numpy's cast makes it (±inf)
        return _bundle_frames(head, *[_f32(part, (len(part),), "floats").tolist() for part in floats])


def _bundle_frames(head: tuple, theta, g0, g1, g2, y_des, preview, position=None, rate=None) -> bytes:
    """The bundle's frames from its integers and its floats (lists, G by rows of m): all three payloads packed
    with one struct (the generated layouts one after the other, padding as zeros), then framed. OverflowError for
    a float beyond float32's range, which ``struct`` does not pack."""
    t_us, run, seq, flags, n, mask, m = head
    pad, tail = _ZEROS[:MAX_SURFACES - m], _ZEROS[:AXES * (MAX_PREVIEW_STEPS - n)]
    if position is None:
        payload = _BUNDLE_STRUCTS[_WITHOUT_STATE].pack(t_us, run, seq, *theta, *g0, *pad, *g1, *pad, *g2, *pad, m,
                                                       t_us, run, seq, *y_des, *preview, *tail, flags, n, mask)
        state = b""
    else:
        payload = _BUNDLE_STRUCTS[_WITH_STATE].pack(t_us, run, seq, *theta, *g0, *pad, *g1, *pad, *g2, *pad, m,
                                                    t_us, run, seq, *position, *pad, *rate, *pad, m,
                                                    t_us, run, seq, *y_des, *preview, *tail, flags, n, mask)
        state = frames.frame(_ACT, payload[_SIZES[_EFF]:_DEM_BYTE], seq, SIM_SYSID, SIM_COMPID)
    return (frames.frame(_EFF, payload[:_SIZES[_EFF]], seq, SIM_SYSID, SIM_COMPID) + state
            + frames.frame(_DEM, payload[-_SIZES[_DEM]:], seq, SIM_SYSID, SIM_COMPID))


_ZEROS = [0.0] * (AXES * MAX_PREVIEW_STEPS)


_DEMAND_FLAGS_ALL = sum(int(flag) for flag in DemandFlags)


def _name(msg_id: int) -> str:
    return mav.mavlink_map[msg_id].msgname


def _bundle_of_messages(messages: Sequence[MAVLinkMessage]) -> dict:
    """The bundle's parts by message id, as records (pymavlink's messages: the general path)."""
    bundle = {}
    for msg in messages:
        msg_id = msg.get_msgId()
        if msg_id not in _BUNDLE_IDS:
            raise WireError(RejectCause.OTHER, f"{msg.get_type()} in a demand bundle")
        if msg_id in bundle:
            raise WireError(RejectCause.OTHER, f"{msg.get_type()} twice in a demand bundle")
        bundle[msg_id] = frames.record_of(msg)
    return bundle


def _bundle_parts(bundle: dict):
    eff = bundle.get(mav.MAVLINK_MSG_ID_MPCA_EFFECTIVENESS)
    act = bundle.get(mav.MAVLINK_MSG_ID_MPCA_ACTUATOR_STATE)
    dem = bundle.get(mav.MAVLINK_MSG_ID_MPCA_DEMAND)
    if eff is None or dem is None:
        missing = [n for n, x in (("MPCA_EFFECTIVENESS", eff), ("MPCA_DEMAND", dem)) if x is None]
        raise WireError(RejectCause.INCOMPLETE, f"demand bundle without {' and '.join(missing)}")
    flags = dem["flags"]
    if flags & ~_DEMAND_FLAGS_ALL:
        raise WireError(RejectCause.OTHER, f"unknown demand flag bits 0x{flags:02x}")
    has_state = bool(flags & _HAS_STATE)
    if has_state and act is None:
        raise WireError(RejectCause.INCOMPLETE, "HAS_ACTUATOR_STATE set but no MPCA_ACTUATOR_STATE in the bundle")
    if act is not None and not has_state:
        raise WireError(RejectCause.OTHER, "MPCA_ACTUATOR_STATE in the bundle but HAS_ACTUATOR_STATE not set")
    stamp = (dem["run_id"], dem["sequence"], dem["time_usec"])
    for msg_id, part in ((mav.MAVLINK_MSG_ID_MPCA_EFFECTIVENESS, eff), (mav.MAVLINK_MSG_ID_MPCA_ACTUATOR_STATE, act)):
        if part is not None and (part["run_id"], part["sequence"], part["time_usec"]) != stamp:
            raise WireError(RejectCause.INCOMPLETE,
                            f"{_name(msg_id)} is for run {part['run_id']} step {part['sequence']} t={part['time_usec']} us, "
                            f"MPCA_DEMAND for run {stamp[0]} step {stamp[1]} t={stamp[2]} us")
    return eff, act, dem


def decode_demand(messages: Sequence[MAVLinkMessage], m: int) -> DemandPacket:
    """Check a parsed demand bundle against a vehicle of ``m`` surfaces and return it as a :class:`DemandPacket`.

    WireError causes: INCOMPLETE (effectiveness or demand missing, actuator state announced but missing, parts for
    different run/sequence/time), BAD_DIMENSION (surface_count != m, preview_count > 10, non-zero padding),
    NOT_FINITE (NaN/inf anywhere in the bundle), UNKNOWN_SURFACE (a failure_mask bit for a surface >= m),
    OTHER (foreign or duplicate messages, unknown flag bits).
    """
    return _demand(_bundle_of_messages(messages), _check_m(m))


def is_demand_bundle(data: bytes) -> bool:
    """Whether ``data`` is well-formed frames of the demand bundle's messages only (each at most once).

    The UDP endpoint asks this of each datagram and then decodes it (:func:`decode_demand_packet`): what this
    read is kept (the last packet only, by identity), so that the decode does not read the frames again."""
    global _last_read
    data = bytes(data)
    read = frames.payloads(data)
    _last_read = (data, read)   # one assignment: a decode on another thread sees this pair or the one before
    return read is not None and _bundle_ids_ok(read[0])


_last_read: tuple = (None, None)   # (packet, frames.payloads of it) of the last is_demand_bundle


def _bundle_ids_ok(ids) -> bool:
    return len(set(ids)) == len(ids) and _BUNDLE_ID_SET.issuperset(ids)


def decode_demand_packet(data: bytes, m: int) -> DemandPacket:
    """:func:`decode_demand` of :func:`parse_packet` of ``data``, with the same verdicts: the daemon's path for
    every demand. A valid bundle in the simulator's order is read at once (:func:`_valid_bundle`); any other
    well-formed one goes through records of its frames (``frames.split``), anything else through pymavlink."""
    data = bytes(data)
    m = m if type(m) is int and 1 <= m <= MAX_SURFACES else _check_m(m)
    packet = _valid_bundle(data, m)
    if packet is not None:
        return packet
    parts = frames.split(data)
    if not parts or not _bundle_ids_ok([part[0] for part in parts]):   # no frames at all: "empty packet"
        return decode_demand(parse_packet(data), m)
    return _demand({msg_id: frames.record(msg_id, payload) for msg_id, _, payload in parts}, m)


_EFF, _ACT, _DEM = _BUNDLE_IDS
_WITH_STATE, _WITHOUT_STATE = (_EFF, _ACT, _DEM), (_EFF, _DEM)   # the simulator's bundles, its frames in its order
# Per bundle, the one struct of its payloads as frames.payloads joins them (the generated layouts, one after the
# other), and where its values sit in that struct's tuple and in those bytes (:func:`field_positions`):
_BUNDLE_STRUCTS = {ids: struct.Struct("<" + "".join(mav.mavlink_map[i].unpacker.format[1:] for i in ids))
                   for ids in (_WITH_STATE, _WITHOUT_STATE)}
_SIZES = {i: mav.mavlink_map[i].unpacker.size for i in _BUNDLE_IDS}   # full payloads: 125, 81, 151 bytes
_STRUCT_ITEM = re.compile(r"(\d*)([a-zA-Z?])")


def field_positions(ids: tuple) -> dict:
    """Where each field of the messages ``ids`` sits when their full payloads are joined in this order and
    unpacked with one struct (the generated layouts, one after the other): ``{(msg_id, name): (index of its
    first value in the tuple, its byte offset)}``."""
    positions, index, offset = {}, 0, 0
    for msg_id in ids:
        cls = mav.mavlink_map[msg_id]
        items = _STRUCT_ITEM.findall(cls.unpacker.format[1:])   # one per field, in wire order
        for name, values, item in zip(cls.ordered_fieldnames, cls.lengths, items, strict=True):
            positions[msg_id, name] = (index, offset)
            index += values                                       # values in the tuple (a char array: 1)
            offset += struct.calcsize("<" + "".join(item))
    return positions


_AT = {ids: field_positions(ids) for ids in (_WITH_STATE, _WITHOUT_STATE)}
_WITH, _WITHOUT = _AT[_WITH_STATE], _AT[_WITHOUT_STATE]
_THETA, _G, _EFF_COUNT = (_WITH[_EFF, name][0] for name in ("theta", "effectiveness", "surface_count"))
_ACT_AT, _POS, _RATE, _ACT_COUNT = (_WITH[_ACT, name][0] for name in ("time_usec", "position", "rate",
                                                                       "surface_count"))
_DEM_BYTE = _WITH[_DEM, "time_usec"][1]   # with state: where MPCA_DEMAND's payload starts in the bytes
_DEM_AT = (_WITHOUT[_DEM, "time_usec"][0], _WITH[_DEM, "time_usec"][0])   # without, with state: its stamp
# MPCA_DEMAND's fields after its stamp (time_usec, run_id, sequence), counted from the stamp
_DEM_PREVIEW, _DEM_FLAGS, _DEM_N, _DEM_MASK = (_WITH[_DEM, name][0] - _DEM_AT[1]
                                               for name in ("preview", "flags", "preview_count", "failure_mask"))
_FLOAT_AT = {ids: tuple(at[key][1] if key in at else None for key in
                        ((_DEM, "y_des"), (_EFF, "effectiveness"), (_DEM, "preview"), (_ACT, "position"),
                         (_ACT, "rate")))
             for ids, at in _AT.items()}   # bytes: y_des, G, preview, position, rate
_READERS: dict = {}


def _bundle_reader(ids: tuple, m: int, n: int):
    """(the padding's values from a bundle's tuple, the demand's float32 bytes from its payloads in
    :func:`_demand`'s order: y_des, G (3×8), preview (n rows), [position, rate (m each)]), as two functions
    (``operator.itemgetter``: one C call each); made once per (bundle, m, n)."""
    key = (ids, m, n)
    if key not in _READERS:
        preview = _DEM_AT[ids == _WITH_STATE] + _DEM_PREVIEW
        y_at, g_at, preview_at, pos_at, rate_at = _FLOAT_AT[ids]
        padding = [_G + row * MAX_SURFACES + col for row in range(AXES) for col in range(m, MAX_SURFACES)]
        padding += range(preview + AXES * n, preview + AXES * MAX_PREVIEW_STEPS)
        spans = [(y_at, AXES), (g_at, AXES * MAX_SURFACES), (preview_at, AXES * n)]
        if pos_at is not None:
            padding += [*range(_POS + m, _POS + MAX_SURFACES), *range(_RATE + m, _RATE + MAX_SURFACES)]
            spans += [(pos_at, m), (rate_at, m)]
        _READERS[key] = (_getter(padding), _getter([slice(at, at + 4 * count) for at, count in spans]))
    return _READERS[key]


def _getter(indices: list):
    """The values at ``indices`` of a tuple, as a tuple, in one C call (``operator.itemgetter``, which returns a
    bare value for one index)."""
    if len(indices) >= 2:
        return operator.itemgetter(*indices)
    return (lambda v: (v[indices[0]],)) if indices else (lambda v: ())


def _valid_bundle(data: bytes, m: int) -> DemandPacket | None:
    """The bundle of ``data`` when it is one the simulator sends (EFFECTIVENESS, [ACTUATOR_STATE], DEMAND, in
    this order, well-formed) and passes every check of :func:`_demand`; None otherwise, and :func:`_demand` or the
    general path gives the verdict. It is that check's fast path: one ``struct`` unpack of the whole bundle, its
    checks on that tuple, one numpy read of the floats into the same arrays :func:`_demand` makes (one float64
    array, the parts views of it)."""
    packet, read = _last_read
    if packet is not data:
        read = frames.payloads(data)
    if read is None or read[0] not in _BUNDLE_STRUCTS:
        return None
    ids, payload = read
    v = _BUNDLE_STRUCTS[ids].unpack(payload)
    with_state = ids == _WITH_STATE
    dem = _DEM_AT[with_state]
    stamp, flags, n, mask = v[:3], v[dem + _DEM_FLAGS], v[dem + _DEM_N], v[dem + _DEM_MASK]
    if (v[_EFF_COUNT] != m or v[dem:dem + 3] != stamp or n > MAX_PREVIEW_STEPS or mask >> m
            or flags & ~_DEMAND_FLAGS_ALL or bool(flags & _HAS_STATE) is not with_state
            or with_state and (v[_ACT_COUNT] != m or v[_ACT_AT:_ACT_AT + 3] != stamp)):
        return None
    padding, float32 = _bundle_reader(ids, m, n)
    # float32 values and integers < 2**64 sum to at most ~1e41 in float64: the sum is finite exactly when every
    # float is; and the padding is all zeros (-0.0 included)
    if not math.isfinite(sum(v)) or any(padding(v)):
        return None
    values = np.frombuffer(b"".join(float32(payload)), "<f4").astype(np.float64)
    cut = AXES + AXES * MAX_SURFACES
    demand = Demand(y_des=values[:AXES], effectiveness=values[AXES:cut].reshape(AXES, MAX_SURFACES)[:, :m],
                    preview=values[cut:cut + AXES * n].reshape(n, AXES) if n else None,
                    actuator_state=values[cut + AXES * n:] if with_state else None, sequence=stamp[2])
    return DemandPacket(stamp[1], stamp[2], stamp[0], bool(flags & _NEW_RUN), v[_THETA:_G], demand,
                        bool(flags & _LOCKSTEP), mask)


def _demand(bundle: dict, m: int) -> DemandPacket:
    """The checks of the module docstring, in its order, on a bundle of records (``frames.record``)."""
    eff, act, dem = _bundle_parts(bundle)
    for msg_id, part in ((mav.MAVLINK_MSG_ID_MPCA_EFFECTIVENESS, eff), (mav.MAVLINK_MSG_ID_MPCA_ACTUATOR_STATE, act)):
        if part is not None and part["surface_count"] != m:
            raise WireError(RejectCause.BAD_DIMENSION,
                            f"{_name(msg_id)}.surface_count = {part['surface_count']}, the vehicle has {m}")
    n = dem["preview_count"]
    if n > MAX_PREVIEW_STEPS:
        raise WireError(RejectCause.BAD_DIMENSION, f"preview_count = {n} > {MAX_PREVIEW_STEPS}")
    state = () if act is None else act["position"] + act["rate"]
    if not all(map(math.isfinite, eff["theta"] + eff["effectiveness"] + dem["y_des"] + dem["preview"] + state)):
        for name, values in (("theta", eff["theta"]), ("effectiveness", eff["effectiveness"]), ("y_des", dem["y_des"]),
                             ("preview", dem["preview"]), ("actuator position", state[:MAX_SURFACES]),
                             ("actuator rate", state[MAX_SURFACES:])):
            _finite(name, values)   # which one, in this order
    g = eff["effectiveness"]
    if any(any(g[row * MAX_SURFACES + m:(row + 1) * MAX_SURFACES]) for row in range(AXES)):
        raise WireError(RejectCause.BAD_DIMENSION, f"effectiveness columns {m}..7 must be 0 (wrong stride?)")
    _zero_padding("preview", dem["preview"], AXES * n)
    if dem["failure_mask"] >> m:
        raise WireError(RejectCause.UNKNOWN_SURFACE, f"failure_mask 0x{dem['failure_mask']:02x} names a surface >= {m}")
    if act is not None:
        _zero_padding("actuator position", act["position"], m)
        _zero_padding("actuator rate", act["rate"], m)
        state = act["position"][:m] + act["rate"][:m]
    values = np.array(dem["y_des"] + g + dem["preview"][:AXES * n] + state)   # one array; the parts are views
    cut = AXES + AXES * MAX_SURFACES
    demand = Demand(y_des=values[:AXES], effectiveness=values[AXES:cut].reshape(AXES, MAX_SURFACES)[:, :m],
                    preview=values[cut:cut + AXES * n].reshape(n, AXES) if n else None,
                    actuator_state=values[cut + AXES * n:] if act is not None else None, sequence=dem["sequence"])
    flags = dem["flags"]
    return DemandPacket(run_id=dem["run_id"], sequence=dem["sequence"], time_usec=dem["time_usec"],
                        new_run=bool(flags & _NEW_RUN), theta=eff["theta"], demand=demand,
                        lockstep=bool(flags & _LOCKSTEP), failure_mask=dem["failure_mask"])


_NEW_RUN, _LOCKSTEP, _HAS_STATE = int(DemandFlags.NEW_RUN), int(DemandFlags.LOCKSTEP), int(DemandFlags.HAS_ACTUATOR_STATE)


# ---------------------------------------------------------------------------------------------- failure

def encode_failure(failure: Failure, *, run_id: int, time_usec: int, link_seq: int = 0) -> bytes:
    """One MPCA_FAILURE frame for ``failure`` (sent by the simulator)."""
    surface = _check_uint("surface", failure.surface, 8)
    kind = int(FailureKind(failure.kind))
    values = _f32([failure.position_rad, failure.loss_fraction], (2,), "position_rad/loss_fraction").tolist()
    msg = mav.MAVLink_mpca_failure_message(_check_uint("time_usec", time_usec, 64), _check_uint("run_id", run_id, 32),
                                           surface, kind, values[0], values[1])
    return _sim_frame(msg, link_seq)


def decode_failure(message: MAVLinkMessage, m: int) -> tuple[int, Failure]:
    """``(run_id, Failure)`` from one MPCA_FAILURE, checked against a vehicle of ``m`` surfaces.

    WireError causes: UNKNOWN_SURFACE (surface >= m), NOT_FINITE (position or loss_fraction), OTHER (not an
    MPCA_FAILURE, unknown kind, loss_fraction outside [0, 1]).
    """
    m = _check_m(m)
    _expect(message, mav.MAVLINK_MSG_ID_MPCA_FAILURE)
    if message.surface >= m:
        raise WireError(RejectCause.UNKNOWN_SURFACE, f"failure for surface {message.surface}; the vehicle has {m} "
                                                     f"(0..{m - 1})")
    _finite("failure position/loss_fraction", (message.position, message.loss_fraction))
    try:
        kind = FailureKind(message.kind)
    except ValueError:
        raise WireError(RejectCause.OTHER, f"unknown failure kind {message.kind}") from None
    if not 0.0 <= message.loss_fraction <= 1.0:
        raise WireError(RejectCause.OTHER, f"loss_fraction {message.loss_fraction} outside [0, 1]")
    return message.run_id, Failure(surface=message.surface, kind=kind, position_rad=float(message.position),
                                   loss_fraction=float(message.loss_fraction))


# ---------------------------------------------------------------------------------------------- commands

_STATUS_FLAGS_ALL = sum(int(flag) for flag in StatusFlags)

@dataclass(slots=True)
class CommandsReport:
    """The allocator's answer to one demand (MPCA_SURFACE_COMMANDS); arrays have m entries.

    Read-only by convention, not frozen: the simulator makes one per answer, and a frozen dataclass's ``__init__``
    costs about 3 µs there, a plain one with slots 0.7 µs."""

    time_usec: int                 # echo of the demand's
    run_id: int                    # echo of the demand's
    sequence: int                  # echo of the demand's
    command_rad: np.ndarray        # (m,)
    unallocated: np.ndarray        # (3,) rad/s²
    saturation: np.ndarray         # (m,) uint8, Saturation bits
    method: Method
    status_flags: StatusFlags = StatusFlags.NONE
    iterations: int = 0
    compute_time_us: int = 0       # demand arrival to the answer (before encoding and publication)

    def to_result(self, m: int) -> AllocationResult:
        """The answer as the closed loop takes it from any allocator (the first m surfaces)."""
        return AllocationResult(command_rad=np.asarray(self.command_rad[:m], dtype=float),
                                unallocated=np.asarray(self.unallocated, dtype=float),
                                saturation=np.asarray(self.saturation[:m], dtype=np.uint8),
                                status=SolveStatus.SOLVED, iterations=self.iterations,
                                method=_LABELS.get(self.method) or Method(self.method).label,
                                compute_time_s=self.compute_time_us * 1e-6)


def encode_commands(report: CommandsReport) -> bytes:
    """One MPCA_SURFACE_COMMANDS frame (sent by the allocator) for ``report``: :func:`encode_commands_fields`."""
    return encode_commands_fields(report.time_usec, report.run_id, report.sequence, report.command_rad,
                                  report.unallocated, report.saturation, report.method, report.status_flags,
                                  report.iterations, report.compute_time_us)


def encode_commands_fields(time_usec: int, run_id: int, sequence: int, command_rad, unallocated, saturation,
                           method, status_flags=0, iterations: int = 0, compute_time_us: int = 0) -> bytes:
    """One MPCA_SURFACE_COMMANDS frame from the fields of a :class:`CommandsReport`, without one: the daemon
    sends it after every answered demand (``PacketServer.commands_packet``), so it is written straight into its
    payload with only the checks the wire needs (ValueError: shapes, integer ranges, Saturation bits, method)."""
    command = np.asarray(command_rad, dtype=np.float64)
    m = command.size
    if command.ndim != 1 or not 1 <= m <= MAX_SURFACES:
        raise ValueError(f"command_rad must be (m,) with 1 <= m <= {MAX_SURFACES}, got {m} values")
    saturation = list(map(int, saturation.tolist() if isinstance(saturation, np.ndarray) else saturation))
    if len(saturation) != m or min(saturation) < 0 or max(saturation) > 15:
        raise ValueError(f"saturation must be (m,) = ({m},) of Saturation bits 0..15, got {saturation!r}")
    unallocated = np.asarray(unallocated, dtype=np.float64)
    if unallocated.shape != (AXES,):
        raise ValueError(f"unallocated must have shape ({AXES},), got {unallocated.size} values")
    status_flags = int(status_flags)
    if not (type(time_usec) is type(run_id) is type(sequence) is type(iterations) is type(compute_time_us) is int
            and 0 <= time_usec < _U64 and 0 <= run_id < _U32 and 0 <= sequence < _U32 and 0 <= compute_time_us < _U32
            and 0 <= status_flags <= 0xFFFF and 0 <= iterations <= 0xFFFF):   # else: which one, and why
        sequence = _check_uint("sequence", sequence, 32)
        time_usec, run_id = _check_uint("time_usec", time_usec, 64), _check_uint("run_id", run_id, 32)
        Method(method)
        compute_time_us = _check_uint("compute_time_us", compute_time_us, 32)
        status_flags = _check_uint("status_flags", status_flags, 16)
        iterations = _check_uint("iterations", iterations, 16)
    try:
        method = int(method) if method in _METHOD_VALUES else int(Method(method))   # Method(): its ValueError
    except TypeError:   # unhashable
        method = int(Method(method))
    floats = command.tolist() + _ZEROS[:MAX_SURFACES - m] + unallocated.tolist()
    if not (-_F32_MAX <= min(floats) and max(floats) <= _F32_MAX):   # also when a NaN comes first: min/max keep it
        floats = _float32(floats)
    payload = _COMMANDS.pack(time_usec, run_id, sequence, *floats, compute_time_us, status_flags, iterations, m,
                             *saturation, *_NO_BITS[:MAX_SURFACES - m], method)
    return frames.frame(_SURFACE_COMMANDS, payload, sequence, ALLOCATOR_SYSID, ALLOCATOR_COMPID)


_SURFACE_COMMANDS = mav.MAVLINK_MSG_ID_MPCA_SURFACE_COMMANDS
_COMMANDS = mav.mavlink_map[_SURFACE_COMMANDS].unpacker
_CMD = {name: at for (_, name), at in field_positions((_SURFACE_COMMANDS,)).items()}   # (tuple index, byte)
_CMD_COMMAND, _CMD_UNALLOCATED, _CMD_TIME, _CMD_FLAGS, _CMD_ITERATIONS, _CMD_COUNT, _CMD_SATURATION, _CMD_METHOD = (
    _CMD[name][0] for name in ("command", "unallocated", "compute_time_us", "status_flags", "iterations",
                               "surface_count", "saturation", "method"))
_CMD_FLOATS_BYTE = _CMD["command"][1]   # command[8], then unallocated[3]
_NO_BITS = (0,) * MAX_SURFACES
_METHOD_VALUES = frozenset(int(method) for method in Method)


def _float32(values: list[float]) -> list[float]:
    """Values beyond float32's range as ±inf (what the wire can carry; the receiver rejects them)."""
    return [v if -_F32_MAX <= v <= _F32_MAX or v != v else math.copysign(math.inf, v) for v in values]


_F32_MAX = float(np.finfo(np.float32).max)


def decode_commands(message: MAVLinkMessage, m: int | None = None) -> CommandsReport:
    """A :class:`CommandsReport` from one MPCA_SURFACE_COMMANDS (``m``, if given, must match surface_count).

    WireError causes: BAD_DIMENSION (surface_count outside 1..8 or != m, non-zero padding), NOT_FINITE,
    OTHER (not that message, unknown method, flag or saturation bits).
    """
    _expect(message, mav.MAVLINK_MSG_ID_MPCA_SURFACE_COMMANDS)
    return _commands(frames.record_of(message), m)


def decode_commands_packet(data: bytes, m: int | None = None) -> CommandsReport:
    """:func:`decode_commands` of the first message of :func:`parse_packet` of ``data``, with the same verdicts,
    reading a well-formed answer straight from its bytes: the simulator's path for every answer. A valid one is
    read at once (:func:`_valid_commands`), any other well-formed one through its record (``frames.split``),
    anything else through pymavlink."""
    data = bytes(data)
    read = frames.payloads(data)
    if read is None or read[0][0:1] != (_SURFACE_COMMANDS,):
        return decode_commands(parse_packet(data)[0], m)
    report = _valid_commands(read[1], m)
    if report is None:
        report = _commands(frames.record(_SURFACE_COMMANDS, read[1][:_COMMANDS.size]), m)
    return report


def _valid_commands(payload: bytes, m: int | None) -> CommandsReport | None:
    """The answer in ``payload`` (MPCA_SURFACE_COMMANDS first, zero-padded) when it passes every check of
    :func:`_commands`, else None (and :func:`_commands` gives the verdict): its fast path, on one ``struct``
    unpack, with the enums looked up rather than constructed."""
    v = _COMMANDS.unpack_from(payload)
    count, flags, method = v[_CMD_COUNT], v[_CMD_FLAGS], _METHODS.get(v[_CMD_METHOD])
    bits = v[_CMD_SATURATION:_CMD_SATURATION + MAX_SURFACES]
    if (not 1 <= count <= MAX_SURFACES or m is not None and (type(m) is not int or m != count) or method is None
            or flags & ~_STATUS_FLAGS_ALL or any(v[_CMD_COMMAND + count:_CMD_UNALLOCATED]) or any(bits[count:])
            or max(bits) > 15
            or not math.isfinite(sum(v[_CMD_COMMAND:_CMD_UNALLOCATED + AXES]))):   # float32 values: their sum is
        return None                                                                # finite exactly when each is
    floats = np.frombuffer(payload, "<f4", MAX_SURFACES + AXES, _CMD_FLOATS_BYTE).astype(np.float64)
    return CommandsReport(v[0], v[1], v[2], floats[:count], floats[MAX_SURFACES:], np.array(bits[:count], np.uint8),
                          method, _STATUS_FLAG_VALUES[flags], v[_CMD_ITERATIONS], v[_CMD_TIME])


_METHODS = {int(method): method for method in Method}
_LABELS = {method: method.label for method in Method}   # by Method or its int
_STATUS_FLAG_VALUES = tuple(StatusFlags(value) for value in range(_STATUS_FLAGS_ALL + 1))   # by value, made once


def _commands(rec: dict, m: int | None) -> CommandsReport:
    count = rec["surface_count"]
    if not 1 <= count <= MAX_SURFACES or (m is not None and count != _check_m(m)):
        raise WireError(RejectCause.BAD_DIMENSION, f"surface_count = {count}" + (f", the vehicle has {m}" if m else ""))
    _finite("command", rec["command"])
    _finite("unallocated", rec["unallocated"])
    _zero_padding("command", rec["command"], count)
    _zero_padding("saturation", rec["saturation"], count)
    try:
        method = Method(rec["method"])
    except ValueError:
        raise WireError(RejectCause.OTHER, f"unknown method {rec['method']}") from None
    if rec["status_flags"] & ~_STATUS_FLAGS_ALL or any(s > 15 for s in rec["saturation"]):
        raise WireError(RejectCause.OTHER, f"unknown status flag or saturation bits: 0x{rec['status_flags']:04x}, "
                                           f"{list(rec['saturation'])}")
    return CommandsReport(time_usec=rec["time_usec"], run_id=rec["run_id"], sequence=rec["sequence"],
                          command_rad=np.array(rec["command"][:count], dtype=np.float64),
                          unallocated=np.array(rec["unallocated"], dtype=np.float64),
                          saturation=np.array(rec["saturation"][:count], dtype=np.uint8), method=method,
                          status_flags=StatusFlags(rec["status_flags"]), iterations=rec["iterations"],
                          compute_time_us=rec["compute_time_us"])


# ---------------------------------------------------------------------------------------------- status

STAGES = ("decode", "allocate", "encode", "publish")   # the stages of a step the status times


@dataclass(frozen=True)
class StatusReport:
    """Allocator health (MPCA_ALLOCATOR_STATUS); counters cumulative, received = answered + rejected."""

    time_usec: int
    steps: int = 0
    received: int = 0
    answered: int = 0
    rejected: int = 0
    rejected_by_cause: tuple[int, ...] = (0,) * len(RejectCause)   # indexed by RejectCause
    deadline_misses: int = 0
    fallbacks: int = 0
    stale_holds: int = 0
    compute_p50_us: int = 0
    compute_p99_us: int = 0
    failure_mask: int = 0          # bit j: surface j failed
    method: Method = Method.MPCA   # configured method
    stage_p50_us: tuple[int, ...] = (0,) * 4   # decode, allocate, encode, publish (wire.STAGES)
    stage_p99_us: tuple[int, ...] = (0,) * 4
    active_run_id: int = 0         # the run that owns the vehicle id now; 0: none active


_BASE_CAUSES = 8   # rejected_by_cause[8]; causes 8.. are in the extension rejected_more_causes
_STATUS_COUNTERS = ("steps", "received", "answered", "rejected", "deadline_misses", "fallbacks", "stale_holds",
                    "compute_p50_us", "compute_p99_us")


def encode_status(report: StatusReport, *, link_seq: int = 0) -> bytes:
    """One MPCA_ALLOCATOR_STATUS frame (sent by the allocator)."""
    by_cause = tuple(report.rejected_by_cause)
    if len(by_cause) != len(RejectCause):
        raise ValueError(f"rejected_by_cause must have {len(RejectCause)} entries, got {len(by_cause)}")
    slots = [_check_uint("rejected_by_cause", c, 32) for c in by_cause] + [0] * (WIRE_REJECT_CAUSES - len(by_cause))
    counters = {name: _check_uint(name, getattr(report, name), 32) for name in _STATUS_COUNTERS}
    msg = mav.MAVLink_mpca_allocator_status_message(
        time_usec=_check_uint("time_usec", report.time_usec, 64),
        rejected_by_cause=slots[:_BASE_CAUSES], rejected_more_causes=slots[_BASE_CAUSES:],
        failure_mask=_check_uint("failure_mask", report.failure_mask, 8), method=int(Method(report.method)),
        stage_p50_us=[_check_uint("stage_p50_us", v, 32) for v in report.stage_p50_us],
        stage_p99_us=[_check_uint("stage_p99_us", v, 32) for v in report.stage_p99_us],
        active_run_id=_check_uint("active_run_id", report.active_run_id, 32), **counters)
    return _allocator_frame(msg, link_seq)


def decode_status(message: MAVLinkMessage) -> StatusReport:
    """A :class:`StatusReport` from one MPCA_ALLOCATOR_STATUS; WireError(OTHER) for another message or method."""
    _expect(message, mav.MAVLINK_MSG_ID_MPCA_ALLOCATOR_STATUS)
    try:
        method = Method(message.method)
    except ValueError:
        raise WireError(RejectCause.OTHER, f"unknown method {message.method}") from None
    slots = tuple(message.rejected_by_cause) + tuple(message.rejected_more_causes)
    return StatusReport(time_usec=message.time_usec, rejected_by_cause=slots[:len(RejectCause)],
                        failure_mask=message.failure_mask, method=method,
                        stage_p50_us=tuple(message.stage_p50_us), stage_p99_us=tuple(message.stage_p99_us),
                        active_run_id=message.active_run_id, **{name: getattr(message, name) for name in _STATUS_COUNTERS})
