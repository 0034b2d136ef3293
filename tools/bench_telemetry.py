#!/usr/bin/env python3
"""What Rerun telemetry costs the closed loop: the in-process 50 s run with logging off and on, alternated.

Each round runs the case once without telemetry and once with ``--rerun save=`` (a temporary .rrd; or
``--mode serve=PORT``, which buffers in a 127.0.0.1 server and needs no viewer). Wall time with telemetry
counts from opening the sink to closing it (the file's footer written), so it includes everything logging
adds. Prints the median wall time of each, their ratio (the target is at most 1.5), the per-step cost of
``Telemetry.step`` on the loop's thread (p50/p99/max) and the background sender's total time. ``--json``
writes ``{"off_s": [...], "on_s": [...], "median_off_s", "median_on_s", "ratio", "step_p50_us",
"step_p99_us", "step_max_us", "send_s", "batches", "rrd_bytes"}``.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import mpca.service  # noqa: E402,F401  (first: one BLAS thread, as in the daemon)
from mpca.sim_client.report import load_base_vehicle, run_case  # noqa: E402
from mpca.sim_client.scenarios import get_scenario, scenario_vehicle  # noqa: E402
from mpca.sim_client.telemetry import Telemetry, parse_rerun_mode  # noqa: E402

TARGET_RATIO = 1.5


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenario", default="T2-6", help="case to fly (default: %(default)s, a failure case)")
    parser.add_argument("--allocator", default="mpca", choices=("mpca", "moic"))
    parser.add_argument("--duration", type=float, default=50.0, help="simulated seconds (default: %(default)s)")
    parser.add_argument("--rounds", type=int, default=3, help="off/on pairs (default: %(default)s)")
    parser.add_argument("--mode", default="save", help="save (a temporary file) or serve=PORT (default: save)")
    parser.add_argument("--json", type=Path, metavar="OUT.json")
    args = parser.parse_args(argv)

    scenario, base = get_scenario(args.scenario), load_base_vehicle(None)
    vehicle = scenario_vehicle(scenario, base)
    run_case(scenario, args.allocator, 1.0, base)   # warm up: imports, solver set-up code paths
    off, on, last = [], [], None
    with tempfile.TemporaryDirectory() as tmp:
        rrd = Path(tmp) / "bench.rrd"
        mode = parse_rerun_mode(f"save={rrd}" if args.mode == "save" else args.mode)
        for _ in range(args.rounds):
            t0 = time.perf_counter()
            run_case(scenario, args.allocator, args.duration, base)
            off.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            telemetry = Telemetry(mode, vehicle, scenario_id=scenario.id, allocator=args.allocator)
            rep = run_case(scenario, args.allocator, args.duration, base, telemetry=telemetry)
            telemetry.close(rep.result)
            on.append(time.perf_counter() - t0)
            if mode.kind == "serve":
                telemetry.shutdown()
            last = telemetry
        size = rrd.stat().st_size if rrd.exists() else None
    p50, p99, mx = last.stats.step_percentiles_us()
    med_off, med_on = statistics.median(off), statistics.median(on)
    out = {"scenario": scenario.id, "allocator": args.allocator, "duration_s": args.duration, "mode": str(mode.kind),
           "off_s": off, "on_s": on, "median_off_s": med_off, "median_on_s": med_on, "ratio": med_on / med_off,
           "step_p50_us": p50, "step_p99_us": p99, "step_max_us": mx, "send_s": last.stats.send_time_s,
           "batches": last.stats.batches, "steps": last.stats.steps, "rrd_bytes": size}
    print(f"{scenario.id} {args.allocator}, {args.duration:g} s simulated ({last.stats.steps} steps), "
          f"{args.rounds} rounds, telemetry {mode.kind}")
    print(f"wall, logging off   median {med_off:.3f} s   ({', '.join(f'{x:.3f}' for x in off)})")
    print(f"wall, logging on    median {med_on:.3f} s   ({', '.join(f'{x:.3f}' for x in on)})")
    print(f"ratio on/off        {out['ratio']:.3f}   (target <= {TARGET_RATIO})")
    print(f"per step (loop)     p50 {p50:.1f} us   p99 {p99:.1f} us   max {mx:.1f} us")
    print(f"sender thread       {last.stats.batches} batches, {last.stats.send_time_s * 1e3:.0f} ms in all"
          + (f"; file {size / 1e6:.2f} MB" if size else ""))
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0 if out["ratio"] <= TARGET_RATIO else 1


if __name__ == "__main__":
    sys.exit(main())
