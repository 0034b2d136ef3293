"""The step path's own MAVLink 2 framing (schemas/frames.py) against pymavlink's: the same bytes out, the same
messages in, and pymavlink's verdict wherever the fast path steps aside."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mpca.schemas import frames, wire
from mpca.schemas import mavlink_mpca as mav
from mpca.schemas.contract import Demand, Failure, FailureKind, Method, StatusFlags

M = 6
RNG = np.random.default_rng(11)


def random_demand(state: bool = True, preview_rows: int = 10) -> Demand:
    return Demand(y_des=RNG.normal(0, 0.5, 3), effectiveness=RNG.normal(0, 20, (3, M)),
                  preview=RNG.normal(0, 0.5, (preview_rows, 3)) if preview_rows else None,
                  actuator_state=RNG.normal(0, 0.1, 2 * M) if state else None, sequence=int(RNG.integers(0, 2**32)))


def pymavlink_pack(message, seq: int, sysid: int, compid: int) -> bytes:
    packer = mav.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    packer.seq = seq
    return message.pack(packer)


def pymavlink_parse(data: bytes) -> list:
    parser = mav.MAVLink(None)
    parser.robust_parsing = True
    return parser.parse_buffer(data) or []


def fields(message) -> dict:
    return {name: getattr(message, name) for name in message.fieldnames}


@pytest.mark.parametrize("state, rows", [(True, 10), (False, 3), (True, 0)])
def test_a_demand_bundle_packs_and_parses_as_pymavlink_does(state, rows):
    for _ in range(20):
        packet = wire.encode_demand(random_demand(state, rows), run_id=int(RNG.integers(0, 2**32)),
                                    time_usec=int(RNG.integers(0, 2**63)), lockstep=bool(RNG.integers(2)))
        slow = pymavlink_parse(packet)
        assert b"".join(pymavlink_pack(m, m.get_seq(), m.get_srcSystem(), m.get_srcComponent()) for m in slow) \
            == packet
        fast = frames.parse(packet)
        assert [type(m) for m in fast] == [type(m) for m in slow]
        for a, b in zip(fast, slow):
            assert fields(a) == fields(b)
            assert (a.get_seq(), a.get_srcSystem(), a.get_srcComponent()) == \
                (b.get_seq(), b.get_srcSystem(), b.get_srcComponent())
            assert a.get_msgbuf() == b.get_msgbuf()


def test_the_answer_failure_and_status_frames_are_pymavlinks_bytes():
    report = wire.CommandsReport(time_usec=123, run_id=7, sequence=300, command_rad=tuple(RNG.normal(0, 0.1, M)),
                                 unallocated=tuple(RNG.normal(0, 0.01, 3)), saturation=(0, 1, 2, 4, 8, 5),
                                 method=Method.WLS, status_flags=StatusFlags.FALLBACK, iterations=17,
                                 compute_time_us=812)
    packets = [wire.encode_commands(report),
               wire.encode_failure(Failure(3, FailureKind.LOSS, 0.0, 0.25), run_id=9, time_usec=5, link_seq=3),
               wire.encode_status(wire.StatusReport(time_usec=99, steps=5, received=6, answered=5, rejected=1,
                                                    stage_p50_us=(1, 2, 3, 4), stage_p99_us=(5, 6, 7, 8)))]
    for packet in packets:
        (slow,) = pymavlink_parse(packet)
        assert pymavlink_pack(slow, slow.get_seq(), slow.get_srcSystem(), slow.get_srcComponent()) == packet
        (fast,) = frames.parse(packet)
        assert fields(fast) == fields(slow)


def corrupted(packet: bytes, at: int) -> bytes:
    return packet[:at] + bytes([packet[at] ^ 0x5A]) + packet[at + 1:]


def test_what_the_fast_path_does_not_take_gets_pymavlinks_verdict():
    packet = wire.encode_demand(random_demand(), run_id=1, time_usec=20_000)
    heartbeat = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)
    cases = {"bad crc": corrupted(packet, 40), "cut short": packet[:-5], "stray byte": packet + b"\x00",
             "not ours": pymavlink_pack(heartbeat, 0, 255, 190), "garbage": bytes(RNG.integers(0, 256, 64))}
    for name, data in cases.items():
        assert frames.parse(data) is None, name
        try:
            expected = ("ok", wire.decode_demand(wire.parse_packet(data), M))
        except wire.WireError as err:
            expected = ("rejected", err.cause)
        try:
            got = ("ok", wire.decode_demand_packet(data, M))
        except wire.WireError as err:
            got = ("rejected", err.cause)
        assert got[0] == expected[0] == "rejected" and got[1] is expected[1], name


def test_the_fast_demand_decoder_equals_the_general_one_bit_for_bit():
    for _ in range(50):
        packet = wire.encode_demand(random_demand(bool(RNG.integers(2)), int(RNG.integers(0, 11))),
                                    run_id=2, time_usec=40_000, new_run=bool(RNG.integers(2)))
        fast = wire.decode_demand_packet(packet, M)
        slow = wire.decode_demand(pymavlink_parse(packet), M)   # pymavlink's messages, the general decoder
        assert (fast.run_id, fast.sequence, fast.time_usec, fast.new_run, fast.lockstep, fast.theta) == \
            (slow.run_id, slow.sequence, slow.time_usec, slow.new_run, slow.lockstep, slow.theta)
        for name in ("y_des", "effectiveness", "preview", "actuator_state"):
            a, b = getattr(fast.demand, name), getattr(slow.demand, name)
            assert (a is None and b is None) or (a.dtype == b.dtype == np.float64 and np.array_equal(a, b))


# ------------------------------------------------------------------ the step path's encoders and answer decoder

F32_MAX = float(np.finfo(np.float32).max)
# NaN (quiet, signalling, negative), infinities, beyond float32 (-> inf), just beyond F32_MAX yet rounding to it
# in numpy's cast, the smallest subnormal, -0.0
ODD = np.array([np.nan, -np.nan, np.frombuffer(b"\x01\x00\x00\x00\x00\x00\xf0\x7f", "<f8")[0], np.inf, -np.inf,
                1e39, -3.5e38, F32_MAX * (1 + 2**-30), -F32_MAX, 1e-45, -0.0])


def odd(shape) -> np.ndarray:
    """Normal values with, now and then, the ODD ones in random places."""
    values = RNG.normal(0, 10, shape)
    hits = RNG.random(shape) < 0.15
    values[hits] = RNG.choice(ODD, int(hits.sum()))
    return values


def f32_list(values, size: int) -> list:
    """``values`` cast to float32 by numpy, flattened and zero-padded to ``size``, as Python floats."""
    out = np.zeros(size, np.float32)
    with np.errstate(over="ignore", invalid="ignore"):   # beyond float32: inf; a signalling NaN: quiet
        flat = np.asarray(values, np.float64).astype(np.float32).ravel()
    out[:flat.size] = flat
    return out.tolist()


def reference_bundle(d: Demand, run_id: int, seq: int, time_usec: int, theta, flags: int, mask: int) -> bytes:
    """The demand bundle as pymavlink's message objects pack it (values cast to float32 by numpy first)."""
    m = d.effectiveness.shape[1]
    g = np.zeros((3, 8))
    g[:, :m] = d.effectiveness
    frames_ = [mav.MAVLink_mpca_effectiveness_message(time_usec, run_id, seq, m, f32_list(theta, 3), f32_list(g, 24))]
    if d.actuator_state is not None:
        frames_.append(mav.MAVLink_mpca_actuator_state_message(time_usec, run_id, seq, m,
                                                               f32_list(d.actuator_state[:m], 8),
                                                               f32_list(d.actuator_state[m:], 8)))
    n = 0 if d.preview is None else len(d.preview)
    frames_.append(mav.MAVLink_mpca_demand_message(time_usec, run_id, seq, flags, n, f32_list(d.y_des, 3),
                                                   f32_list(d.preview if n else [], 30), mask))
    return b"".join(pymavlink_pack(f, seq % 256, wire.SIM_SYSID, wire.SIM_COMPID) for f in frames_)


def test_the_demand_encoder_writes_pymavlinks_bytes_for_any_values():
    for _ in range(300):
        m, n, state = int(RNG.integers(1, 9)), int(RNG.integers(0, 11)), bool(RNG.integers(2))
        d = Demand(y_des=odd(3), effectiveness=odd((3, m)), preview=odd((n, 3)) if n else None,
                   actuator_state=odd(2 * m) if state else None)
        run_id, seq, t_us = (int(RNG.integers(0, 2**32)), int(RNG.integers(0, 2**32)), int(RNG.integers(0, 2**63)))
        theta, mask = odd(3), int(RNG.integers(0, 256))
        new_run, lockstep = bool(RNG.integers(2)), bool(RNG.integers(2))
        flags = (wire.DemandFlags.NEW_RUN * new_run) | (wire.DemandFlags.LOCKSTEP * lockstep) | \
            (wire.DemandFlags.HAS_ACTUATOR_STATE * state)
        packet = wire.encode_demand(d, run_id=run_id, sequence=seq, time_usec=t_us, theta=theta, new_run=new_run,
                                    lockstep=lockstep, failure_mask=mask)
        assert packet == reference_bundle(d, run_id, seq, t_us, theta, int(flags), mask)


def reference_commands(report: wire.CommandsReport) -> bytes:
    """The answer as pymavlink's message object packs it; values beyond float32's range as ±inf."""
    def f32(values):
        return [v if abs(v) <= F32_MAX or v != v else float(np.copysign(np.inf, v)) for v in map(float, values)]
    m = len(report.command_rad)
    message = mav.MAVLink_mpca_surface_commands_message(
        report.time_usec, report.run_id, report.sequence, m, f32(report.command_rad) + [0.0] * (8 - m),
        f32(report.unallocated), [int(s) for s in report.saturation] + [0] * (8 - m), int(report.method),
        int(report.status_flags), report.iterations, report.compute_time_us)
    return pymavlink_pack(message, report.sequence % 256, wire.ALLOCATOR_SYSID, wire.ALLOCATOR_COMPID)


def random_report(m: int) -> wire.CommandsReport:
    return wire.CommandsReport(time_usec=int(RNG.integers(0, 2**63)), run_id=int(RNG.integers(0, 2**32)),
                               sequence=int(RNG.integers(0, 2**32)), command_rad=odd(m), unallocated=odd(3),
                               saturation=RNG.integers(0, 16, m).astype(np.uint8),
                               method=Method(int(RNG.choice([int(x) for x in Method]))),
                               status_flags=StatusFlags(int(RNG.integers(0, 2**16)) & sum(map(int, StatusFlags))),
                               iterations=int(RNG.integers(0, 2**16)), compute_time_us=int(RNG.integers(0, 2**32)))


def test_the_answer_encoder_writes_pymavlinks_bytes_for_any_values():
    for _ in range(300):
        report = random_report(int(RNG.integers(1, 9)))
        assert wire.encode_commands(report) == reference_commands(report)


def plain(value):
    """A decoded value as comparable Python data: dataclasses field by field, arrays with their dtype."""
    if dataclasses.is_dataclass(value):
        return tuple((f.name, plain(getattr(value, f.name))) for f in dataclasses.fields(value))
    return (value.dtype.str, value.shape, value.tolist()) if isinstance(value, np.ndarray) else value


def verdict(decode, *args):
    try:
        decoded = decode(*args)
    except wire.WireError as err:
        return "rejected", err.cause, str(err)
    return "ok", plain(decoded)


def test_the_answer_decoder_gives_the_general_paths_verdicts():
    """decode_commands_packet (the frame read straight from its bytes) against decode_commands of parse_packet,
    on good answers, corrupted ones, and well-formed frames with every kind of bad content."""
    good = [wire.encode_commands(dataclasses.replace(random_report(M), command_rad=RNG.normal(0, 0.1, M),
                                                     unallocated=RNG.normal(0, 0.1, 3))) for _ in range(5)]
    cases = list(good)
    for packet in good:
        cases += [corrupted(packet, int(RNG.integers(len(packet)))), packet[:int(RNG.integers(len(packet)))],
                  packet + packet, packet + b"\x01"]
    message = pymavlink_parse(good[0])[0]
    base = {name: getattr(message, name) for name in message.fieldnames}
    for change in ({"surface_count": 0}, {"surface_count": 9}, {"surface_count": M - 1}, {"method": 9},
                   {"command": [np.nan] + base["command"][1:]}, {"unallocated": [0.0, np.inf, 0.0]},
                   {"command": base["command"][:M] + [0.5] * (8 - M)}, {"saturation": base["saturation"][:M] + [1, 0]},
                   {"saturation": [16] + base["saturation"][1:]}, {"status_flags": 0x8000}):
        cases.append(pymavlink_pack(mav.MAVLink_mpca_surface_commands_message(**(base | change)), 0, 1, 1))
    cases += [wire.encode_demand(random_demand(), run_id=1, time_usec=0),
              wire.encode_status(wire.StatusReport(time_usec=1))]
    outcomes = set()
    for packet in cases:
        for m in (None, M):
            fast = verdict(wire.decode_commands_packet, packet, m)
            slow = verdict(lambda data, m: wire.decode_commands(wire.parse_packet(data)[0], m), packet, m)
            assert fast == slow, packet
            outcomes.add(fast[1] if fast[0] == "rejected" else "ok")
    assert {"ok", wire.RejectCause.BAD_CRC, wire.RejectCause.INCOMPLETE, wire.RejectCause.BAD_DIMENSION,
            wire.RejectCause.NOT_FINITE, wire.RejectCause.OTHER} <= outcomes


def test_the_fast_demand_decoder_names_what_the_general_one_names():
    """Well-formed bundles with bad content: the same cause and the same message, read straight from the bytes
    or through pymavlink's messages."""
    eff, act, dem = pymavlink_parse(wire.encode_demand(random_demand(), run_id=3, time_usec=60_000))
    fields = [{name: getattr(msg, name) for name in msg.fieldnames} for msg in (eff, act, dem)]
    changes = [(0, {"surface_count": M - 1}), (1, {"surface_count": M + 1}), (2, {"preview_count": 11}),
               (0, {"theta": [0.0, np.nan, 0.0]}), (0, {"effectiveness": [np.inf] + fields[0]["effectiveness"][1:]}),
               (2, {"y_des": [0.0, 0.0, -np.inf]}), (2, {"preview": fields[2]["preview"][:29] + [np.nan]}),
               (1, {"position": [np.nan] * 8}), (1, {"rate": fields[1]["rate"][:7] + [np.inf]}),
               (0, {"effectiveness": fields[0]["effectiveness"][:7] + [1.0] + fields[0]["effectiveness"][8:]}),
               (2, {"preview_count": 9}), (2, {"failure_mask": 1 << M}), (1, {"position": fields[1]["position"][:7] + [1.0]}),
               (1, {"rate": fields[1]["rate"][:M] + [-1.0, 0.0]}), (2, {"flags": 0x80}), (2, {"flags": 0}),
               (1, {"sequence": 5}), (0, {"run_id": 4}), (2, {})]
    causes = set()
    for index, change in changes:
        parts = [dict(f) for f in fields]
        parts[index].update(change)
        packet = b"".join(pymavlink_pack(cls(**values), 0, 1, 25) for cls, values in zip(
            (mav.MAVLink_mpca_effectiveness_message, mav.MAVLink_mpca_actuator_state_message,
             mav.MAVLink_mpca_demand_message), parts))
        fast = verdict(wire.decode_demand_packet, packet, M)
        slow = verdict(wire.decode_demand, pymavlink_parse(packet), M)
        assert fast == slow and (fast[0] == "rejected") == bool(change), change
        causes.add(fast[1] if fast[0] == "rejected" else "ok")
    assert {"ok", wire.RejectCause.BAD_DIMENSION, wire.RejectCause.NOT_FINITE, wire.RejectCause.UNKNOWN_SURFACE,
            wire.RejectCause.OTHER, wire.RejectCause.INCOMPLETE} <= causes


# ------------------------------------------------------------------ the one-struct readers of the step path

def layout(value):
    """``plain`` with each array's strides and its base's shape too: the fast reader makes the same arrays."""
    if dataclasses.is_dataclass(value):
        return tuple((f.name, layout(getattr(value, f.name))) for f in dataclasses.fields(value))
    if isinstance(value, np.ndarray):
        return (value.dtype.str, value.shape, value.strides, None if value.base is None else value.base.shape,
                value.flags.writeable, value.tolist())
    return value


def general_demand(packet: bytes, m: int):
    """The reference verdict on a demand packet: pymavlink's path (parse_packet, then decode_demand)."""
    return verdict(lambda data: wire.decode_demand(wire.parse_packet(data), m), packet)


def test_random_bundles_read_at_once_give_the_general_paths_verdicts():
    """Bundles of any shape with NaN, ±inf, values beyond float32 (sent as inf), subnormals and -0.0 in random
    places: a bundle the general path accepts is read by the fast reader into the same arrays (values, dtype,
    layout); one it rejects is not, and decode_demand_packet names the general path's cause and message."""
    taken = rejected = 0
    for _ in range(400):
        m, n, state = int(RNG.integers(1, 9)), int(RNG.integers(0, 11)), bool(RNG.integers(2))
        clean = RNG.random() < 0.5
        values = (lambda shape: RNG.normal(0, 10, shape)) if clean else odd
        d = Demand(y_des=values(3), effectiveness=values((3, m)), preview=values((n, 3)) if n else None,
                   actuator_state=values(2 * m) if state else None)
        packet = wire.encode_demand(d, run_id=int(RNG.integers(0, 2**32)), sequence=int(RNG.integers(0, 2**32)),
                                    time_usec=int(RNG.integers(0, 2**63)), theta=values(3),
                                    new_run=bool(RNG.integers(2)), lockstep=bool(RNG.integers(2)),
                                    failure_mask=int(RNG.integers(0, 1 << m)))
        for vehicle_m in (m, m % 8 + 1):
            expected = general_demand(packet, vehicle_m)
            fast = wire._valid_bundle(packet, vehicle_m)
            assert (fast is not None) == (expected[0] == "ok")
            assert verdict(wire.decode_demand_packet, packet, vehicle_m) == expected
            if fast is not None:
                taken += 1
                assert layout(fast) == layout(wire.decode_demand(pymavlink_parse(packet), vehicle_m))
            else:
                rejected += 1
    assert taken > 100 and rejected > 100, (taken, rejected)


def test_cut_and_corrupted_bundles_get_the_general_paths_verdicts():
    good = [wire.encode_demand(random_demand(state, rows), run_id=5, time_usec=80_000, lockstep=True,
                               failure_mask=int(RNG.integers(0, 1 << M)))
            for state, rows in ((True, 10), (False, 4), (True, 0), (False, 0))]
    for packet in good:
        assert wire._valid_bundle(packet, M) is not None
        cases = [packet[:cut] for cut in range(0, len(packet), 7)] + [packet + b"\x00", packet + packet]
        cases += [corrupted(packet, int(RNG.integers(len(packet)))) for _ in range(40)]
        frames_ = list(frames.spans(packet))
        cases += [b"".join(reversed(frames_)), frames_[0] + frames_[-1] if len(frames_) == 3 else frames_[0]]
        for data in cases:
            assert verdict(wire.decode_demand_packet, data, M) == general_demand(data, M), data


def test_minus_zero_padding_reads_as_zero_on_both_paths():
    eff, act, dem = pymavlink_parse(wire.encode_demand(random_demand(), run_id=3, time_usec=60_000))
    fields_ = [{name: getattr(msg, name) for name in msg.fieldnames} for msg in (eff, act, dem)]
    fields_[0]["effectiveness"] = [(-0.0 if i % 8 >= M else v) for i, v in enumerate(fields_[0]["effectiveness"])]
    fields_[1]["rate"] = fields_[1]["rate"][:M] + [-0.0] * (8 - M)
    packet = b"".join(pymavlink_pack(cls(**values), 0, 1, 25) for cls, values in zip(
        (mav.MAVLink_mpca_effectiveness_message, mav.MAVLink_mpca_actuator_state_message,
         mav.MAVLink_mpca_demand_message), fields_))
    assert wire._valid_bundle(packet, M) is not None
    assert verdict(wire.decode_demand_packet, packet, M) == general_demand(packet, M)


def test_random_answers_read_at_once_give_the_general_paths_verdicts():
    """Answers with odd values (NaN, ±inf, beyond float32, subnormals, -0.0): the packet server's encoding from
    the outcome's fields is pymavlink's bytes, and the fast reader takes exactly the answers the general path
    accepts, with the same report."""
    from mpca.service.monitor import StepOutcome
    from mpca.service.packets import PacketServer
    taken = 0
    for _ in range(300):
        report = random_report(int(RNG.integers(1, 9)))
        if RNG.random() < 0.5:
            report = dataclasses.replace(report, command_rad=RNG.normal(0, 0.1, len(report.command_rad)),
                                         unallocated=RNG.normal(0, 0.1, 3))
        outcome = StepOutcome(report.run_id, report.sequence, report.time_usec, report.command_rad, report.unallocated,
                              report.saturation, report.method, report.status_flags, report.iterations,
                              report.compute_time_us * 1e-6)
        packet = PacketServer.commands_packet(outcome)
        if int(outcome.compute_time_s * 1e6) == report.compute_time_us:
            assert packet == reference_commands(report)
        for m in (None, len(report.command_rad), len(report.command_rad) % 8 + 1):
            expected = verdict(lambda data, m: wire.decode_commands(pymavlink_parse(data)[0], m), packet, m)
            fast = wire._valid_commands(frames.payloads(packet)[1], m)
            assert (fast is not None) == (expected[0] == "ok")
            assert verdict(wire.decode_commands_packet, packet, m) == expected
            taken += fast is not None
    assert taken > 100


def test_the_answer_encoder_checks_what_it_did():
    good = dict(time_usec=1, run_id=2, sequence=3, command_rad=np.zeros(M), unallocated=np.zeros(3),
                saturation=np.zeros(M, np.uint8), method=Method.MPCA)
    for change, match in (({"method": 9}, "Method"), ({"method": [1]}, "Method"), ({"sequence": 2**32}, "sequence"),
                          ({"run_id": -1}, "run_id"), ({"time_usec": True}, "time_usec"),
                          ({"iterations": 2**16}, "iterations"), ({"status_flags": 2**16}, "status_flags"),
                          ({"saturation": [0, 0, 0, 0, 0, 16]}, "saturation"),
                          ({"unallocated": np.zeros(2)}, "unallocated"),
                          ({"command_rad": np.zeros(9)}, "command_rad")):
        with pytest.raises(ValueError, match=match):
            wire.encode_commands(wire.CommandsReport(**(good | change)))
    assert wire.encode_commands(wire.CommandsReport(**(good | {"time_usec": np.uint64(1)}))) == \
        wire.encode_commands(wire.CommandsReport(**good))


def test_the_endpoints_bundle_check_and_decode_read_the_frames_once(monkeypatch):
    one, other = (wire.encode_demand(random_demand(), run_id=run, time_usec=0) for run in (1, 2))
    reads = []
    payloads = frames.payloads
    monkeypatch.setattr(frames, "payloads", lambda data: reads.append(data) or payloads(data))
    assert wire.is_demand_bundle(one)
    assert wire.decode_demand_packet(one, M).run_id == 1 and reads == [one]
    assert wire.decode_demand_packet(other, M).run_id == 2 and reads == [one, other]   # not the kept read
    assert not wire.is_demand_bundle(one[:-1]) and wire.decode_demand_packet(other, M).run_id == 2
