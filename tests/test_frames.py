"""The step path's own MAVLink 2 framing (schemas/frames.py) against pymavlink's: the same bytes out, the same
messages in, and pymavlink's verdict wherever the fast path steps aside."""
from __future__ import annotations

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
