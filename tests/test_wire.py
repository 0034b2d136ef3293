"""mpca.schemas.wire: round trips to float32 precision, every rejection cause from real malformed frames, and a seeded
fuzz of 10,000 packets that raises nothing but WireError."""
import random
import struct

import numpy as np
import pytest

from mpca.schemas import wire
from mpca.schemas import mavlink_mpca as mav
from mpca.schemas.wire import RejectCause, WireError
from mpca.schemas.contract import Demand, Failure, FailureKind

M = 6


def f32(x):
    return np.asarray(x, dtype=np.float32).astype(np.float64)


def make_demand(m=M, preview=True, state=True, seed=0, sequence=41):
    rng = np.random.default_rng(seed)
    return Demand(y_des=rng.normal(size=3), effectiveness=rng.normal(size=(3, m)) * 20,
                  preview=rng.normal(size=(10, 3)) if preview else None,
                  actuator_state=rng.normal(size=2 * m) * 0.1 if state else None, sequence=sequence)


def bundle(demand=None, **kw):
    kw = {"run_id": 7, "time_usec": 1_000_000, **kw}
    return wire.encode_demand(demand if demand is not None else make_demand(), **kw)


def rejects(cause, fn, *args):
    with pytest.raises(WireError) as err:
        fn(*args)
    assert err.value.cause is cause, str(err.value)
    assert isinstance(err.value, ValueError) and err.value.cause.name in str(err.value)
    return err.value


def frame(msg_id, payload, crc_extra=0, sysid=1, compid=25, seq=0):
    """A hand-built MAVLink 2 frame (for ids or contents the encoders will not produce)."""
    header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, seq, sysid, compid, msg_id & 0xFFFF, msg_id >> 16)
    crc = mav.x25crc(header[1:] + payload + bytes([crc_extra]))
    return header + payload + struct.pack("<H", crc.crc)


def pack(msg):
    return msg.pack(mav.MAVLink(None, srcSystem=1, srcComponent=25))


# ------------------------------------------------------------------------------------------------ round trips

@pytest.mark.parametrize("preview", [True, False])
@pytest.mark.parametrize("state", [True, False])
def test_demand_round_trip_to_float32(preview, state):
    d = make_demand(preview=preview, state=state)
    packet = wire.encode_demand(d, run_id=7, sequence=41, time_usec=123_456_789, theta=(0.35, 0.1, 7500.0),
                                new_run=True, lockstep=preview)
    messages = wire.parse_packet(packet)
    assert [m.get_type() for m in messages] == ["MPCA_EFFECTIVENESS"] + ["MPCA_ACTUATOR_STATE"] * state + \
        ["MPCA_DEMAND"]
    assert wire.classify(messages) is wire.PacketKind.DEMAND
    got = wire.decode_demand(messages, M)
    assert (got.run_id, got.sequence, got.time_usec, got.new_run, got.lockstep) == (7, 41, 123_456_789, True, preview)
    np.testing.assert_array_equal(got.theta, f32([0.35, 0.1, 7500.0]))
    out = got.demand
    assert out.sequence == 41
    np.testing.assert_array_equal(out.y_des, f32(d.y_des))
    np.testing.assert_array_equal(out.effectiveness, f32(d.effectiveness))
    assert out.effectiveness.shape == (3, M)
    if preview:
        np.testing.assert_array_equal(out.preview, f32(d.preview))
    else:
        assert out.preview is None
    if state:
        np.testing.assert_array_equal(out.actuator_state, f32(d.actuator_state))
    else:
        assert out.actuator_state is None
    for frame_msg in messages:
        assert (frame_msg.get_srcSystem(), frame_msg.get_srcComponent()) == (wire.SIM_SYSID, wire.SIM_COMPID)
        assert frame_msg.get_seq() == 41


@pytest.mark.parametrize("m, n", [(1, 1), (8, 10), (6, 3)])
def test_demand_round_trip_at_the_edges(m, n):
    d = make_demand(m=m)
    d = Demand(d.y_des, d.effectiveness, d.preview[:n], d.actuator_state, sequence=2**32 - 1)
    got = wire.decode_demand(wire.parse_packet(bundle(d, run_id=2**32 - 1, time_usec=2**64 - 1)), m)
    assert (got.run_id, got.sequence, got.time_usec, got.new_run, got.lockstep) == (2**32 - 1, 2**32 - 1, 2**64 - 1,
                                                                                    False, False)
    np.testing.assert_array_equal(got.demand.preview, f32(d.preview))
    np.testing.assert_array_equal(got.demand.actuator_state, f32(d.actuator_state))


def test_the_sequence_keyword_overrides_the_demands():
    got = wire.decode_demand(wire.parse_packet(bundle(make_demand(sequence=3), sequence=99)), M)
    assert got.sequence == got.demand.sequence == 99


@pytest.mark.parametrize("failure", [Failure(0, FailureKind.LOCKED, position_rad=-0.0261799),
                                     Failure(5, FailureKind.LOSS, loss_fraction=0.4),
                                     Failure(3, FailureKind.FLOATING), Failure(2, FailureKind.NONE)])
def test_failure_round_trip(failure):
    messages = wire.parse_packet(wire.encode_failure(failure, run_id=11, time_usec=5_000))
    assert wire.classify(messages) is wire.PacketKind.FAILURE
    run_id, got = wire.decode_failure(messages[0], M)
    assert run_id == 11
    assert got == Failure(failure.surface, failure.kind, float(np.float32(failure.position_rad)),
                          float(np.float32(failure.loss_fraction)))
    assert isinstance(got.kind, FailureKind)


def test_commands_round_trip():
    report = wire.CommandsReport(time_usec=20_000, run_id=7, sequence=41, command_rad=np.linspace(-0.5, 0.5, M),
                                 unallocated=np.array([0.0, -0.25, 1e-3]),
                                 saturation=np.array([0, 1, 2, 4, 8, 5], dtype=np.uint8), method=wire.Method.MOIC,
                                 status_flags=wire.StatusFlags.FALLBACK | wire.StatusFlags.SATURATED,
                                 iterations=123, compute_time_us=812)
    messages = wire.parse_packet(wire.encode_commands(report))
    assert wire.classify(messages) is wire.PacketKind.COMMANDS
    assert (messages[0].get_srcSystem(), messages[0].get_srcComponent()) == (wire.ALLOCATOR_SYSID,
                                                                            wire.ALLOCATOR_COMPID)
    got = wire.decode_commands(messages[0], M)
    np.testing.assert_array_equal(got.command_rad, f32(report.command_rad))
    np.testing.assert_array_equal(got.unallocated, f32(report.unallocated))
    np.testing.assert_array_equal(got.saturation, report.saturation)
    assert (got.time_usec, got.run_id, got.sequence, got.method, got.status_flags, got.iterations,
            got.compute_time_us) == (20_000, 7, 41, wire.Method.MOIC, report.status_flags, 123, 812)
    rejects(RejectCause.BAD_DIMENSION, wire.decode_commands, messages[0], 5)


def test_status_round_trip():
    report = wire.StatusReport(time_usec=9, steps=2500, received=2510, answered=2500, rejected=10,
                               rejected_by_cause=(1, 2, 3, 0, 4, 0, 0, 0, 6), deadline_misses=1, fallbacks=3,
                               stale_holds=2, compute_p50_us=310, compute_p99_us=900, failure_mask=0b000101,
                               method=wire.Method.MPCA, active_run_id=77)
    messages = wire.parse_packet(wire.encode_status(report, link_seq=300))
    assert wire.classify(messages) is wire.PacketKind.STATUS
    assert messages[0].get_seq() == 300 % 256
    assert wire.decode_status(messages[0]) == report
    # causes from RUN_BUSY on travel in the extension, so a peer built before them still reads the first eight
    assert list(messages[0].rejected_by_cause) == [1, 2, 3, 0, 4, 0, 0, 0]
    assert list(messages[0].rejected_more_causes) == [6, 0, 0, 0]


def test_the_demand_carries_the_clients_failure_mask_as_an_extension():
    d = make_demand()
    packet = wire.decode_demand(wire.parse_packet(bundle(d, run_id=7, sequence=1, time_usec=0,
                                                            failure_mask=0b100)), M)
    assert packet.failure_mask == 0b100
    assert wire.decode_demand(wire.parse_packet(bundle(d, run_id=7, sequence=1, time_usec=0)), M).failure_mask == 0
    # a frame that ends before the extension (a peer built before it) reads as "no failures reported"
    old = wire.parse_packet(bundle(d, run_id=7, sequence=1, time_usec=0))
    assert old[-1].get_msgbuf()[1] < wire.mav.MAVLink_mpca_demand_message.unpacker.size
    rejects(RejectCause.UNKNOWN_SURFACE, wire.decode_demand,
            wire.parse_packet(bundle(d, run_id=7, sequence=1, time_usec=0, failure_mask=1 << M)), M)
    with pytest.raises(ValueError):
        bundle(d, run_id=7, time_usec=0, failure_mask=256)


def test_method_names_of_the_allocators_map_to_the_enum():
    assert [wire.Method.from_name(n) for n in ("mpca", "moic", "hold", "pinv", "wls")] == list(wire.Method)
    assert all(wire.Method.from_name(m.label) is m for m in wire.Method)
    with pytest.raises(ValueError, match="unknown method"):
        wire.Method.from_name("pseudo-inverse")


def test_classify_standard_and_mixed_packets():
    heartbeat = pack(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GENERIC, mav.MAV_AUTOPILOT_GENERIC, 0, 0,
                                                   mav.MAV_STATE_ACTIVE, 3))
    assert wire.classify(wire.parse_packet(heartbeat)) is wire.PacketKind.STANDARD
    two = wire.encode_failure(Failure(1, FailureKind.LOSS, loss_fraction=0.5), run_id=1, time_usec=0) * 2
    assert wire.classify(wire.parse_packet(two)) is wire.PacketKind.FAILURE
    rejects(RejectCause.OTHER, wire.classify, wire.parse_packet(heartbeat + bundle()))
    rejects(RejectCause.INCOMPLETE, wire.classify, [])


def test_encoders_refuse_what_the_wire_cannot_carry():
    d = make_demand()
    with pytest.raises(ValueError, match="effectiveness"):
        wire.encode_demand(Demand(d.y_des, np.zeros((3, 9))), run_id=0, time_usec=0)
    with pytest.raises(ValueError, match="preview"):
        wire.encode_demand(Demand(d.y_des, d.effectiveness, preview=np.zeros((11, 3))), run_id=0, time_usec=0)
    with pytest.raises(ValueError, match="actuator_state"):
        wire.encode_demand(Demand(d.y_des, d.effectiveness, actuator_state=np.zeros(6)), run_id=0, time_usec=0)
    with pytest.raises(ValueError, match="run_id"):
        wire.encode_demand(d, run_id=-1, time_usec=0)
    with pytest.raises(ValueError, match="sequence"):
        wire.encode_demand(d, run_id=0, sequence=2**32, time_usec=0)


# ------------------------------------------------------------------------------------------------ rejections

def test_bad_crc_from_a_flipped_payload_byte():
    packet = bytearray(bundle())
    packet[20] ^= 0x40
    rejects(RejectCause.BAD_CRC, wire.parse_packet, bytes(packet))


def test_unknown_id():
    not_in_dialect = 53009
    assert not_in_dialect not in mav.mavlink_map
    rejects(RejectCause.UNKNOWN_ID, wire.parse_packet, frame(not_in_dialect, b"\x01\x02\x03"))
    rejects(RejectCause.UNKNOWN_ID, wire.parse_packet, bundle() + frame(0x123456, b"\x00"))


def test_not_finite_values():
    d = make_demand()
    for bad in (Demand(np.array([0.0, np.nan, 0.0]), d.effectiveness, d.preview, d.actuator_state),
                Demand(d.y_des, np.where(np.eye(3, M) > 0, np.inf, d.effectiveness), d.preview, d.actuator_state),
                Demand(d.y_des, d.effectiveness, np.full((10, 3), -np.inf), d.actuator_state),
                Demand(d.y_des, d.effectiveness, d.preview, np.full(2 * M, np.nan)),
                Demand(d.y_des * 1e39, d.effectiveness)):  # beyond float32: sent as inf
        rejects(RejectCause.NOT_FINITE, wire.decode_demand, wire.parse_packet(bundle(bad)), M)
    rejects(RejectCause.NOT_FINITE, wire.decode_demand, wire.parse_packet(bundle(theta=(0.3, np.nan, 1.0))), M)
    failure = wire.parse_packet(wire.encode_failure(Failure(1, FailureKind.LOCKED, np.nan), run_id=0, time_usec=0))
    rejects(RejectCause.NOT_FINITE, wire.decode_failure, failure[0], M)


def test_wrong_surface_count():
    five = make_demand(m=5)
    rejects(RejectCause.BAD_DIMENSION, wire.decode_demand, wire.parse_packet(bundle(five)), M)
    rejects(RejectCause.BAD_DIMENSION, wire.decode_demand, wire.parse_packet(bundle()), 8)


def test_preview_count_11():
    messages = wire.parse_packet(bundle(make_demand(state=False)))
    dem = messages[-1]
    eleven = pack(mav.MAVLink_mpca_demand_message(dem.time_usec, dem.run_id, dem.sequence, 0, 11, dem.y_des,
                                                  dem.preview))
    packet = messages[0].get_msgbuf() + eleven
    rejects(RejectCause.BAD_DIMENSION, wire.decode_demand, wire.parse_packet(bytes(packet)), M)


def test_non_zero_padding_is_a_stride_error():
    d = make_demand(state=False)
    eff = wire.parse_packet(bundle(d))[0]
    dense = list(np.float32(d.effectiveness).ravel()) + [0.0] * 6  # 3x6 packed without row padding
    wrong = pack(mav.MAVLink_mpca_effectiveness_message(eff.time_usec, eff.run_id, eff.sequence, M, eff.theta,
                                                        [float(v) for v in dense]))
    packet = wrong + wire.parse_packet(bundle(d))[1].get_msgbuf()
    rejects(RejectCause.BAD_DIMENSION, wire.decode_demand, wire.parse_packet(bytes(packet)), M)


def test_failure_for_a_surface_that_does_not_exist():
    messages = wire.parse_packet(wire.encode_failure(Failure(9, FailureKind.LOCKED), run_id=0, time_usec=0))
    rejects(RejectCause.UNKNOWN_SURFACE, wire.decode_failure, messages[0], M)
    six = wire.parse_packet(wire.encode_failure(Failure(M, FailureKind.LOSS, loss_fraction=1.0), run_id=0,
                                                time_usec=0))
    rejects(RejectCause.UNKNOWN_SURFACE, wire.decode_failure, six[0], M)


def test_bad_failure_kind_or_loss_fraction():
    bad_kind = pack(mav.MAVLink_mpca_failure_message(0, 0, 1, 4, 0.0, 0.0))
    rejects(RejectCause.OTHER, wire.decode_failure, wire.parse_packet(bad_kind)[0], M)
    for fraction in (-0.1, 1.5):
        packet = wire.encode_failure(Failure(1, FailureKind.LOSS, loss_fraction=fraction), run_id=0, time_usec=0)
        rejects(RejectCause.OTHER, wire.decode_failure, wire.parse_packet(packet)[0], M)
    rejects(RejectCause.OTHER, wire.decode_failure, wire.parse_packet(bundle())[0], M)


def test_truncated_packet_and_mavlink1_frames():
    packet = bundle()
    rejects(RejectCause.INCOMPLETE, wire.parse_packet, packet[:-5])
    rejects(RejectCause.INCOMPLETE, wire.parse_packet, packet[:7])
    rejects(RejectCause.INCOMPLETE, wire.parse_packet, b"")
    rejects(RejectCause.INCOMPLETE, wire.parse_packet, packet + b"\x00\x01garbage")
    v1 = mav.MAVLink_heartbeat_message(0, 0, 0, 0, 0, 3).pack(mav.MAVLink(None, 1, 25), force_mavlink1=True)
    assert v1[0] == 0xFE
    rejects(RejectCause.INCOMPLETE, wire.parse_packet, v1)


def test_bundle_missing_parts_or_for_different_steps():
    messages = wire.parse_packet(bundle())
    eff, act, dem = messages
    rejects(RejectCause.INCOMPLETE, wire.decode_demand, [eff, act], M)
    rejects(RejectCause.INCOMPLETE, wire.decode_demand, [dem], M)
    rejects(RejectCause.INCOMPLETE, wire.decode_demand, [eff, dem], M)  # HAS_ACTUATOR_STATE set, state missing
    other_step = wire.parse_packet(bundle(sequence=42))
    rejects(RejectCause.INCOMPLETE, wire.decode_demand, [eff, act, other_step[2]], M)
    other_run = wire.parse_packet(bundle(run_id=8))
    rejects(RejectCause.INCOMPLETE, wire.decode_demand, [other_run[0], act, dem], M)
    rejects(RejectCause.OTHER, wire.decode_demand, [eff, act, dem, dem], M)
    without_state = wire.parse_packet(bundle(make_demand(state=False)))
    rejects(RejectCause.OTHER, wire.decode_demand, [without_state[0], act, without_state[1]], M)
    unknown_flag = wire.parse_packet(pack(mav.MAVLink_mpca_demand_message(
        dem.time_usec, dem.run_id, dem.sequence, dem.flags | 0x80, dem.preview_count, dem.y_des, dem.preview)))
    rejects(RejectCause.OTHER, wire.decode_demand, [eff, act, unknown_flag[0]], M)


def test_the_decoders_validate_m():
    with pytest.raises(ValueError, match="1..8"):
        wire.decode_demand(wire.parse_packet(bundle()), 9)


# ------------------------------------------------------------------------------------------------ fuzz

def dispatch(packet):
    """What a daemon does with a packet: parse, classify, decode; returns the kind or raises WireError."""
    messages = wire.parse_packet(packet)
    kind = wire.classify(messages)
    if kind is wire.PacketKind.DEMAND:
        wire.decode_demand(messages, M)
    elif kind is wire.PacketKind.FAILURE:
        for msg in messages:
            wire.decode_failure(msg, M)
    elif kind is wire.PacketKind.COMMANDS:
        wire.decode_commands(messages[0], M)
    elif kind is wire.PacketKind.STATUS:
        wire.decode_status(messages[0])
    return kind


def test_fuzz_10000_packets_raise_only_wire_errors():
    rng = random.Random(20070101)
    valid = [bundle(), bundle(make_demand(state=False, preview=False)),
             wire.encode_failure(Failure(2, FailureKind.LOCKED, 0.1), run_id=1, time_usec=3),
             wire.encode_commands(wire.CommandsReport(1, 2, 3, np.zeros(M), np.zeros(3), np.zeros(M, np.uint8),
                                                      wire.Method.MPCA)),
             wire.encode_status(wire.StatusReport(time_usec=1))]
    for packet in valid:
        dispatch(packet)
    causes, accepted_corruptions = set(), []
    for case in range(10_000):
        base = valid[case % len(valid)]
        how = case % 4
        if how == 0:    # random bytes, sometimes starting with the MAVLink 2 marker
            packet = bytes([0xFD] * rng.randrange(2)) + rng.randbytes(rng.randrange(0, 300))
        elif how == 1:  # truncation
            packet = base[:rng.randrange(0, len(base))]
        elif how == 2:  # one bit flipped
            packet = bytearray(base)
            bit = rng.randrange(8 * len(packet))
            packet[bit // 8] ^= 1 << (bit % 8)
        else:           # several random bytes overwritten, or garbage spliced in
            packet = bytearray(base)
            for _ in range(rng.randrange(1, 5)):
                packet[rng.randrange(len(packet))] = rng.randrange(256)
            if rng.random() < 0.5:
                at = rng.randrange(len(packet))
                packet[at:at] = rng.randbytes(rng.randrange(1, 20))
        try:
            dispatch(bytes(packet))
        except WireError as err:
            causes.add(err.cause)
        else:
            if how in (1, 2) and base is valid[0]:
                accepted_corruptions.append((how, bytes(packet)))
    assert not accepted_corruptions, accepted_corruptions[:3]  # no cut or flipped demand bundle gets through
    assert {RejectCause.BAD_CRC, RejectCause.UNKNOWN_ID, RejectCause.INCOMPLETE, RejectCause.OTHER} <= causes


STRUCT_CODES = {"uint8_t": "B", "int8_t": "b", "uint16_t": "H", "int16_t": "h", "uint32_t": "I", "int32_t": "i",
                "uint64_t": "Q", "int64_t": "q", "float": "f", "double": "d"}


@pytest.mark.parametrize("msg_id", sorted(i for i in mav.mavlink_map if 53000 <= i <= 53009))
def test_field_positions_find_every_field_where_pymavlink_packs_it(msg_id):
    """Each field of the dialect's own messages, given distinct values and packed by pymavlink, is read back at
    the tuple index and at the byte offset that field_positions gives (the one-struct readers rely on both)."""
    cls = mav.mavlink_map[msg_id]
    counts = dict(zip(cls.ordered_fieldnames, cls.array_lengths))   # array_lengths are in the wire order
    fields = [(name, kind, counts[name]) for name, kind in zip(cls.fieldnames, cls.fieldtypes)]
    values, counter = {}, 1
    for name, kind, count in fields:
        distinct = [float(counter + k) if kind in ("float", "double") else (counter + k) % 100 + 1
                    for k in range(max(count, 1))]
        values[name] = distinct if count else distinct[0]
        counter += max(count, 1)
    payload = cls(*values.values()).pack(mav.MAVLink(None, srcSystem=1, srcComponent=1))[10:-2]   # header, CRC
    payload += bytes(cls.unpacker.size - len(payload))                                           # trimmed zeros
    unpacked = cls.unpacker.unpack(payload)
    positions = wire.field_positions((msg_id,))
    assert len(positions) == len(cls.fieldnames)
    for name, kind, count in fields:
        index, offset = positions[msg_id, name]
        expected = values[name] if count else [values[name]]
        assert list(unpacked[index:index + len(expected)]) == expected
        assert list(struct.unpack_from(f"<{len(expected)}{STRUCT_CODES[kind]}", payload, offset)) == expected
