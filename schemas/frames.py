"""MAVLink 2 framing of the messages the step path carries, without pymavlink's generic parser and packer.

pymavlink's ``parse_buffer`` and ``pack`` cost about 0.3 ms per demand and answer (measured): a parser object per
packet, a byte-by-byte state machine, a header object per frame. The demand bundle and the answer have fixed
layouts known from the generated codec, so this module reads and writes them directly with ``struct`` and the same
CRC (CRC-16/MCRF4XX with CRC_EXTRA, through ``fastcrc`` as pymavlink uses it):

- :func:`pack` makes exactly the bytes pymavlink's ``pack`` makes for an unsigned frame (trailing zeros of the
  payload trimmed, as MAVLink 2 allows); :func:`frame` does the same for a payload already packed (the step
  path's encoders in ``wire`` pack theirs straight from float lists);
- :func:`parse` reads a packet of contiguous, unsigned frames of :data:`FAST_IDS` and returns the same message
  objects (fields, header) as pymavlink's decoder. Anything else (a bad CRC, another id, a signed or truncated
  frame, stray bytes) returns None, and ``wire.parse_packet`` falls back to pymavlink, whose verdicts (the reject
  causes) stay the reference. ``tests/test_frames.py`` checks both against pymavlink;
- :func:`payloads` takes the same packets as :func:`parse` and returns only their ids and payloads, zero-padded
  to full size and joined, so that the step path's decoders in ``wire`` read a whole demand bundle or answer with
  one precompiled ``struct.Struct`` and one ``numpy.frombuffer``, without a message object or a record per frame.
"""
from __future__ import annotations

import struct

from fastcrc.crc16 import mcrf4xx

from . import mavlink_mpca as mav

_HEADER = struct.Struct("<BBBBBBBHB")   # magic, len, incompat, compat, seq, sysid, compid, msgid (24 bits)
_CRC = struct.Struct("<H")
_HEADER_LEN, _CRC_LEN = 10, 2

# The dialect's own messages (ids 53000-53005): the step path's demand bundle, answer, failure and status.
FAST_IDS = tuple(i for i in mav.mavlink_map if 53000 <= i <= 53009)


def _layout(cls) -> tuple:
    """Per field, in the constructor's order: (index of its first value in the unpacked tuple, count)."""
    starts = [sum(cls.lengths[:k]) for k in range(len(cls.lengths))]
    return tuple((starts[order], cls.lengths[order]) for order in cls.orders)


_LAYOUTS = {i: _layout(mav.mavlink_map[i]) for i in FAST_IDS}
# per field, in the constructor's order: (name, index or slice of its values in the unpacked tuple)
_KEYS = {i: tuple((name, start if count == 1 else slice(start, start + count))
                  for name, (start, count) in zip(mav.mavlink_map[i].fieldnames, _LAYOUTS[i])) for i in FAST_IDS}


# per fast message: its CRC_EXTRA as a byte, its full payload size
_FAST = {i: (bytes((mav.mavlink_map[i].crc_extra,)), mav.mavlink_map[i].unpacker.size) for i in FAST_IDS}
# per message of the dialect: its header's last three bytes (the 24-bit id), and its CRC_EXTRA as a byte
_ID_BYTES = {i: (i.to_bytes(3, "little"), bytes((cls.crc_extra,))) for i, cls in mav.mavlink_map.items()}
_ZEROS = bytes(255)


def _crc(body: bytes, crc_extra: bytes) -> int:
    return mcrf4xx(crc_extra, mcrf4xx(body, 0xFFFF))


def _flat(cls, fields) -> list:
    """The payload's values in wire order, arrays spread out; ``fields`` maps each field name to its value."""
    values = []
    for name, count in zip(cls.ordered_fieldnames, cls.array_lengths):
        if count:
            values.extend(fields[name])
        else:
            values.append(fields[name])
    return values


def frame(msg_id: int, payload: bytes, seq: int, sysid: int, compid: int) -> bytes:
    """One unsigned MAVLink 2 frame of message ``msg_id`` with its full-size ``payload`` (the generated
    ``unpacker``'s layout): byte for byte what pymavlink's ``pack`` makes."""
    payload = payload.rstrip(b"\x00") or b"\x00"
    id_bytes, crc_extra = _ID_BYTES[msg_id]
    body = bytes((len(payload), 0, 0, seq & 0xFF, sysid, compid)) + id_bytes + payload   # the CRC's span
    crc = mcrf4xx(crc_extra, mcrf4xx(body, 0xFFFF))
    return b"\xfd" + body + bytes((crc & 0xFF, crc >> 8))


def pack_fields(msg_id: int, fields, seq: int, sysid: int, compid: int) -> bytes:
    """One unsigned MAVLink 2 frame of message ``msg_id`` with ``fields`` (name -> value, sequences for arrays,
    as the generated constructor takes them): byte for byte what pymavlink's ``pack`` makes."""
    cls = mav.mavlink_map[msg_id]
    return frame(msg_id, cls.unpacker.pack(*_flat(cls, fields)), seq, sysid, compid)


def pack(message, seq: int, sysid: int, compid: int) -> bytes:
    """One unsigned MAVLink 2 frame of ``message`` (a generated message object of the dialect)."""
    return pack_fields(message.id, _Attributes(message), seq, sysid, compid)


class _Attributes:
    """A message object's fields by name."""

    def __init__(self, message):
        self.message = message

    def __getitem__(self, name):
        return getattr(self.message, name)


def split(data: bytes) -> list[tuple[int, tuple, bytes]] | None:
    """(message id, header (incompat, compat, len, seq, sysid, compid), payload zero-padded to its full size) per
    frame, or None when the fast path does not apply (see the module docstring)."""
    frames, pos, size = [], 0, len(data)
    while pos < size:
        if size - pos < _HEADER_LEN + _CRC_LEN or data[pos] != mav.PROTOCOL_MARKER_V2:
            return None
        magic, mlen, incompat, compat, seq, sysid, compid, low, high = _HEADER.unpack_from(data, pos)
        msg_id = low | high << 16
        end = pos + _HEADER_LEN + mlen
        fast = _FAST.get(msg_id)
        if fast is None or incompat or end + _CRC_LEN > size:
            return None
        crc_extra, full = fast
        if _CRC.unpack_from(data, end)[0] != _crc(data[pos + 1:end], crc_extra):
            return None
        payload = data[pos + _HEADER_LEN:end]
        payload = payload[:full] if mlen >= full else payload + bytes(full - mlen)
        frames.append((msg_id, (incompat, compat, mlen, seq, sysid, compid), payload))
        pos = end + _CRC_LEN
    return frames


def payloads(data: bytes) -> tuple[tuple[int, ...], bytes] | None:
    """The message ids of the frames of ``data`` and their payloads, each zero-padded to its full size (as
    pymavlink pads a payload whose trailing zeros were trimmed), joined in order; None when :func:`split` is.
    A fixed layout then reads the whole packet with one ``struct.Struct``."""
    ids, parts, pos, size = [], [], 0, len(data)
    while pos < size:
        if size - pos < _HEADER_LEN + _CRC_LEN or data[pos] != mav.PROTOCOL_MARKER_V2 or data[pos + 2]:
            return None   # cut short, not a MAVLink 2 frame, or signed (incompat flags)
        mlen = data[pos + 1]
        msg_id = data[pos + 7] | data[pos + 8] << 8 | data[pos + 9] << 16
        end = pos + _HEADER_LEN + mlen
        fast = _FAST.get(msg_id)
        if fast is None or end + _CRC_LEN > size:
            return None
        crc_extra, full = fast
        if data[end] | data[end + 1] << 8 != mcrf4xx(crc_extra, mcrf4xx(data[pos + 1:end], 0xFFFF)):
            return None
        if mlen >= full:
            parts.append(data[pos + _HEADER_LEN:pos + _HEADER_LEN + full])
        else:
            parts += (data[pos + _HEADER_LEN:end], _ZEROS[:full - mlen])
        ids.append(msg_id)
        pos = end + _CRC_LEN
    return tuple(ids), b"".join(parts)


def _frame_bytes(data: bytes):
    """Each frame's own bytes, for a packet that :func:`split` accepted."""
    pos = 0
    while pos < len(data):
        end = pos + _HEADER_LEN + data[pos + 1] + _CRC_LEN
        yield data[pos:end]
        pos = end


def record(msg_id: int, payload: bytes) -> dict:
    """The fields of one full-size payload by name: numbers, and tuples for arrays (pymavlink's values)."""
    values = mav.mavlink_map[msg_id].unpacker.unpack(payload)
    return {name: values[key] for name, key in _KEYS[msg_id]}


def record_of(message) -> dict:
    """The same record from a pymavlink message object (the general path's messages)."""
    return {name: tuple(value) if isinstance(value, list) else value
            for name, value in ((name, getattr(message, name)) for name in message.fieldnames)}


def parse(data: bytes) -> list | None:
    """The frames of ``data`` as pymavlink message objects, or None when the fast path does not apply."""
    frames = split(data)
    if frames is None:
        return None
    messages = []
    for (msg_id, (incompat, compat, mlen, seq, sysid, compid), payload), frame in zip(frames, _frame_bytes(data)):
        cls = mav.mavlink_map[msg_id]
        values = cls.unpacker.unpack(payload)
        message = cls(*[values[start] if count == 1 else list(values[start:start + count])
                        for start, count in _LAYOUTS[msg_id]])
        message._signed = False
        message._header = mav.MAVLink_header(msg_id, incompat, compat, mlen, seq, sysid, compid)
        message._msgbuf = bytearray(frame)
        message._payload = message._msgbuf[6:-_CRC_LEN]
        message._crc = _CRC.unpack_from(frame, len(frame) - _CRC_LEN)[0]
        messages.append(message)
    return messages


def spans(data: bytes):
    """Each whole MAVLink frame of ``data`` (version 2, signed or not, or version 1), in order, up to the first
    bytes that are not one (a tlog keeps frames only)."""
    pos, size = 0, len(data)
    while pos + 3 <= size:
        if data[pos] == mav.PROTOCOL_MARKER_V2:
            end = pos + _HEADER_LEN + data[pos + 1] + _CRC_LEN + (mav.MAVLINK_SIGNATURE_BLOCK_LEN
                                                                  if data[pos + 2] & mav.MAVLINK_IFLAG_SIGNED else 0)
        elif data[pos] == mav.PROTOCOL_MARKER_V1:
            end = pos + 6 + data[pos + 1] + _CRC_LEN
        else:
            return
        if end > size:
            return
        yield data[pos:end]
        pos = end
