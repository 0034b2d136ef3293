#!/usr/bin/env python3
"""What the in-process wire step costs over the allocator step, and where: each codec stage, in one process.

Records a closed-loop MPCA run of a paper scenario (``bench_step.record_closed_loop``, default T2-6) and replays
its events (demands and failure reports), in this one process:

- ``allocator``: ``Allocator(vehicle, "mpca").step`` alone, on the recorded demands and on the same demands
  rounded to the wire's float32 (encoded and decoded beforehand, untimed): the rounding alone changes OSQP's
  iterations, so the second is the step the wire link's allocator takes;
- ``wire``: ``WireLink.step``, the daemon's per-packet path without a transport (encode the demand bundle,
  ``PacketServer.demand``: decode, checks, the deadline monitor's step; ``PacketServer.commands_packet``; parse and
  decode the answer);
- ``wire - allocator, paired``: per step, ``WireLink.step`` minus the allocator's step on the same demand in
  float32, the two timed back to back in alternating order (``paired_replay``): the wire's own cost, which the
  difference of the two separate replays' p50 above shows only when the machine keeps its speed between them;
- the codec stages of that step, timed one by one in a replay of their own: ``encode demand``
  (``wire.encode_demand``), ``decode demand`` (``wire.decode_demand_packet``), ``encode answer``
  (``PacketServer.commands_packet``), ``decode answer`` (``wire.decode_commands_packet``; for a revision without it,
  ``wire.decode_commands`` of ``wire.parse_packet``, as the wire link did then).

``--baseline REV`` also loads ``schemas/wire.py``, ``schemas/frames.py`` and ``service/packets.py`` as they are at
git revision REV (beside the current ones, sharing the contract and the generated codec) and times the wire step
and the stages with them too, interleaved with the current codec's, so that both see the same machine; the rest
(monitor, allocator, the wire link) is the current code. Each timed call runs with the garbage collector off, as
on the daemon's step path. The machine's speed is printed next to the numbers: ``sum(range(1000))``, best of 5
(``python -m timeit`` measures the same).
Prints p50/p99 in µs; ``--json FILE`` writes them.
"""
from __future__ import annotations

import argparse
import gc
import importlib
import json
import subprocess
import sys
import tempfile
import time
import timeit
import types
from contextlib import contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tools"))
import mpca.service  # noqa: E402,F401  (first: one BLAS thread, as in the daemon)
import numpy as np  # noqa: E402
from bench_step import record_closed_loop  # noqa: E402

from mpca.schemas import wire  # noqa: E402
from mpca.schemas.contract import SAMPLE_PERIOD_S  # noqa: E402
from mpca.schemas.vehicle import DEFAULT_VEHICLE, load_vehicle  # noqa: E402
from mpca.service import packets  # noqa: E402
from mpca.service.allocator import Allocator  # noqa: E402
from mpca.sim_client import wire_link  # noqa: E402
from mpca.sim_client.wire_link import WireLink  # noqa: E402

STAGES = ("encode demand", "decode demand", "encode answer", "decode answer")


def load_codec(rev: str):
    """``wire`` as at git revision ``rev`` (its wire.py and frames.py; contract and generated codec shared)."""
    name = "mpca_codec_" + rev.replace("/", "_").replace("-", "_").replace("~", "_").replace("^", "_")
    package = types.ModuleType(name)
    for shared in ("contract", "mavlink_mpca"):
        module = importlib.import_module(f"mpca.schemas.{shared}")
        sys.modules[f"{name}.{shared}"] = module
        setattr(package, shared, module)
    with tempfile.TemporaryDirectory() as folder:
        for file in ("wire.py", "frames.py"):
            source = subprocess.run(["git", "show", f"{rev}:schemas/{file}"], cwd=ROOT, check=True,
                                    capture_output=True).stdout
            (Path(folder) / file).write_bytes(source)
        package.__path__ = [folder]
        sys.modules[name] = package
        codec = with_answer_decoder(importlib.import_module(f"{name}.wire"))
    codec.packets = load_packets(rev, codec)
    return codec


def load_packets(rev: str, codec):
    """``service/packets.py`` as at git revision ``rev`` (the packet server, whose demand and answer handling
    belong to the step's codec cost), on ``codec``; the monitor is the current one."""
    module = types.ModuleType(f"mpca.service.packets_{codec.__name__.split('.')[0]}")
    module.__package__ = "mpca.service"
    source = subprocess.run(["git", "show", f"{rev}:service/packets.py"], cwd=ROOT, check=True,
                            capture_output=True).stdout
    exec(compile(source, f"{rev}:service/packets.py", "exec"), module.__dict__)
    module.wire = codec
    return module


def with_answer_decoder(codec):
    """``codec`` with ``decode_commands_packet`` and ``encode_commands_fields``: a revision before them decodes as
    the wire link did then, and encodes as the packet server did then (a ``CommandsReport``, then
    ``encode_commands``)."""
    if not hasattr(codec, "decode_commands_packet"):
        codec.decode_commands_packet = lambda data, m=None: codec.decode_commands(codec.parse_packet(data)[0], m)
    if not hasattr(codec, "encode_commands_fields"):
        def encode_commands_fields(time_usec, run_id, sequence, command_rad, unallocated, saturation, method,
                                   status_flags=0, iterations=0, compute_time_us=0):
            return codec.encode_commands(codec.CommandsReport(
                time_usec=time_usec, run_id=run_id, sequence=sequence, command_rad=command_rad,
                unallocated=unallocated, saturation=saturation, method=int(method), status_flags=int(status_flags),
                iterations=iterations, compute_time_us=compute_time_us))
        codec.encode_commands_fields = encode_commands_fields
    return codec


@contextmanager
def codec_in_use(codec):
    """The wire link and the packet server on ``codec`` (a ``wire`` module) for the duration."""
    saved = packets.wire, wire_link.wire, wire_link.PacketServer
    packets.wire = wire_link.wire = codec
    wire_link.PacketServer = getattr(codec, "packets", packets).PacketServer
    try:
        yield
    finally:
        packets.wire, wire_link.wire, wire_link.PacketServer = saved


def timed(fn, *args):
    """(seconds, result) of one call with the collector off."""
    gc.disable()
    start = time.perf_counter()
    result = fn(*args)
    elapsed = time.perf_counter() - start
    gc.enable()
    return elapsed, result


def replay(link, events, times: list) -> None:
    """Step ``link`` through ``events``, appending each step's seconds to ``times``."""
    gc.collect()
    for kind, item in events:
        if kind == "failure":
            link.set_failure(item)
        else:
            times.append(timed(link.step, item)[0])


def paired_replay(codec, vehicle, events, rounded, out: list) -> None:
    """``WireLink.step`` on ``codec`` and ``Allocator(vehicle, "mpca").step`` on the same demand rounded to the
    wire's float32 (``rounded``), step by step, in alternating order, appending each step's difference (s) to
    ``out``: the wire's own cost, with the machine's drift between two replays cancelled (the shared machine's
    speed moves by tens of percent within seconds)."""
    gc.collect()
    allocator = Allocator(vehicle, "mpca")
    with codec_in_use(codec):
        link = WireLink(vehicle)
        for k, ((kind, item), (_, same)) in enumerate(zip(events, rounded)):
            if kind == "failure":
                link.set_failure(item)
                allocator.set_failure(item)
            elif k % 2:
                out.append(timed(link.step, item)[0] - timed(allocator.step, same)[0])
            else:
                out.append(-timed(allocator.step, same)[0] + timed(link.step, item)[0])


def stage_replay(codec, vehicle, events, out: dict) -> None:
    """``WireLink.step``'s stages one by one on ``codec`` through ``events``: each stage's seconds appended to
    ``out[stage]`` (the packet server's own step, between decode and encode, untimed)."""
    gc.collect()
    with codec_in_use(codec):
        link = WireLink(vehicle)
        server, m = link.server, vehicle.m
        for kind, item in events:
            if kind == "failure":
                link.set_failure(item)
                continue
            link.sequence += 1
            seq = link.sequence
            elapsed, packet = timed(lambda: codec.encode_demand(
                item, run_id=link.run_id, sequence=seq, time_usec=round(seq * SAMPLE_PERIOD_S * 1e6),
                new_run=seq == 0, lockstep=True, failure_mask=link.failure_mask))
            out["encode demand"].append(elapsed)
            out["decode demand"].append(timed(codec.decode_demand_packet, packet, m)[0])
            outcome = server.demand(packet, time.perf_counter())
            elapsed, answer = timed(server.commands_packet, outcome)
            out["encode answer"].append(elapsed)
            out["decode answer"].append(timed(codec.decode_commands_packet, answer)[0])


def calibration_us() -> float:
    """``sum(range(1000))``, best of 5 runs of 2000 loops, in µs (≈22 µs at this machine's fast moments)."""
    return min(timeit.repeat("sum(range(1000))", number=2000, repeat=5)) / 2000 * 1e6


def summary(seconds) -> dict:
    us = np.asarray(seconds) * 1e6
    return {"p50_us": float(np.percentile(us, 50)), "p99_us": float(np.percentile(us, 99)), "n": int(us.size)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    parser.add_argument("--scenario", default="T2-6", help="paper case recorded (default: %(default)s)")
    parser.add_argument("--duration", type=float, default=20.0, help="s of it (default: %(default)s)")
    parser.add_argument("--rounds", type=int, default=2, help="interleaved replays of each path (default: %(default)s)")
    parser.add_argument("--baseline", metavar="REV", help="also time wire.py/frames.py of git revision REV")
    parser.add_argument("--json", metavar="FILE", help="write the results as JSON")
    args = parser.parse_args(argv)

    vehicle, events = record_closed_loop(args.scenario, load_vehicle(DEFAULT_VEHICLE), args.duration)
    codecs = {"current": with_answer_decoder(wire)} | ({f"baseline {args.baseline}": load_codec(args.baseline)} if args.baseline else {})
    rounded = [(kind, item if kind == "failure" else wire.decode_demand_packet(
        wire.encode_demand(item, run_id=1, time_usec=0), vehicle.m).demand) for kind, item in events]
    calibration = [calibration_us()]
    allocator, allocator_f32 = [], []
    wire_step = {name: [] for name in codecs}
    paired = {name: [] for name in codecs}
    stages = {name: {stage: [] for stage in STAGES} for name in codecs}
    for _ in range(args.rounds):
        replay(Allocator(vehicle, "mpca"), events, allocator)
        replay(Allocator(vehicle, "mpca"), rounded, allocator_f32)
        for name, codec in codecs.items():
            with codec_in_use(codec):
                replay(WireLink(vehicle), events, wire_step[name])
            stage_replay(codec, vehicle, events, stages[name])
            paired_replay(codec, vehicle, events, rounded, paired[name])
        calibration.append(calibration_us())

    report = {"scenario": args.scenario, "duration_s": args.duration, "rounds": args.rounds,
              "calibration_sum_range_1000_us": calibration, "allocator_step": summary(allocator),
              "allocator_step_float32_demands": summary(allocator_f32),
              "codecs": {name: {"wire_step": summary(wire_step[name]),
                                "wire_minus_allocator_paired": summary(paired[name]),
                                "stages": {stage: summary(stages[name][stage]) for stage in STAGES}}
                         for name in codecs}}
    for name, r in report["codecs"].items():
        r["wire_minus_allocator_p50_us"] = r["wire_step"]["p50_us"] - report["allocator_step"]["p50_us"]
        r["wire_minus_allocator_float32_p50_us"] = (r["wire_step"]["p50_us"]
                                                    - report["allocator_step_float32_demands"]["p50_us"])

    print(f"{args.scenario}, {args.duration:g} s, {args.rounds} rounds; calibration sum(range(1000)): "
          + ", ".join(f"{c:.1f}" for c in calibration) + " us")
    print(f"{'path':<40} {'p50 us':>8} {'p99 us':>8} {'n':>6}")
    rows = [("allocator step", report["allocator_step"]),
            ("allocator step, float32 demands", report["allocator_step_float32_demands"])]
    for name, r in report["codecs"].items():
        rows += [(f"{name}: wire step", r["wire_step"])] + [(f"{name}: {s}", r["stages"][s]) for s in STAGES]
        rows.append((f"{name}: wire - allocator, paired", r["wire_minus_allocator_paired"]))
    for label, r in rows:
        print(f"{label:<40} {r['p50_us']:>8.1f} {r['p99_us']:>8.1f} {r['n']:>6}")
    for name, r in report["codecs"].items():
        print(f"{name}: wire step - allocator step at p50: {r['wire_minus_allocator_p50_us']:.1f} us "
              f"(- the allocator step on float32 demands: {r['wire_minus_allocator_float32_p50_us']:.1f} us)")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
