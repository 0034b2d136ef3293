#!/usr/bin/env python3
"""Demand→command latency over Zenoh on loopback, lockstep and real time, beside the in-process step.

Starts ``mpca-allocator`` (a real process, peer to peer on 127.0.0.1) and flies a paper scenario through it
twice: lockstep (the simulator waits for every command) and real time (50 Hz wall clock). The latency is
taken in the simulator from putting the demand bundle to receiving its command (both clocks in the simulator's
process). In the same run, the in-process wire link (codec + deadline monitor, no transport) gives the step time
without Zenoh. Prints p50/p99/p99.9; ``--json`` writes ``{"lockstep": {"p50_ms", "p99_ms", "p999_ms", "steps",
...}, "realtime": {..., "deadline_misses", "late"}, "inprocess_step": {...}}``.
"""
from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from mpca.service.zenoh_session import open_session  # noqa: E402  (first: it sets BLAS to one thread before numpy)
import numpy as np  # noqa: E402
from mpca.sim_client.loop import run, scenario_vehicle  # noqa: E402
from mpca.sim_client.scenarios import get_scenario  # noqa: E402
from mpca.sim_client.wire_link import WireLink  # noqa: E402
from mpca.sim_client.zenoh_link import ZenohLink  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def percentiles(seconds) -> dict:
    ms = np.asarray(seconds) * 1e3
    return {"p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)),
            "p999_ms": float(np.percentile(ms, 99.9)), "max_ms": float(ms.max()), "steps": int(ms.size)}


class TimedLink:
    """Wall time of each ``step`` of an in-process link."""

    def __init__(self, inner):
        self.inner, self.times = inner, []

    def step(self, demand):
        start = time.perf_counter()
        result = self.inner.step(demand)
        self.times.append(time.perf_counter() - start)
        return result

    def set_failure(self, failure):
        self.inner.set_failure(failure)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenario", default="T2-6", help="paper case (default: %(default)s)")
    parser.add_argument("--lockstep-duration", type=float, default=50.0, help="s (default: %(default)s)")
    parser.add_argument("--realtime-duration", type=float, default=50.0, help="s (default: %(default)s)")
    parser.add_argument("--json", metavar="FILE", help="write the results as JSON")
    args = parser.parse_args(argv)

    scenario = get_scenario(args.scenario)
    vehicle = scenario_vehicle(scenario)
    groups = {s.group: s.omega_n_rad_s for s in vehicle.surfaces}
    actuators = f"{vehicle.surfaces[0].zeta:g},{groups['wing']:g},{groups['tail']:g},{groups['body']:g}"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    daemon = subprocess.Popen([sys.executable, "-m", "mpca.service.cli", "--listen", endpoint, "--id", "bench",
                               "--actuators", actuators, "--log-level", "WARNING"], cwd=ROOT)
    report = {"scenario": args.scenario}
    session = open_session("peer", connect=[endpoint])
    try:
        for clock, duration in (("lockstep", args.lockstep_duration), ("realtime", args.realtime_duration)):
            link = ZenohLink(session, vehicle, "bench", clock=clock)
            if not link.wait_for_allocator(15.0):
                raise SystemExit("bench_loop: the allocator did not come up")
            result = run(scenario, link, vehicle=vehicle, duration_s=duration)
            report[clock] = percentiles(link.stats.latencies_s) | {
                "late": link.stats.late, "lost": link.stats.lost, "deadline_misses": link.stats.deadline_misses,
                "fallbacks": link.stats.fallbacks, "wall_s": result.wall_time_s}
            link.close()
    finally:
        session.close()
        daemon.terminate()
        daemon.wait(10)
    timed = TimedLink(WireLink(vehicle))
    run(scenario, timed, vehicle=vehicle, duration_s=args.lockstep_duration)
    report["inprocess_step"] = percentiles(timed.times)

    print(f"scenario {args.scenario}; demand->command latency over Zenoh on loopback, in-process step beside it")
    print(f"{'path':<16} {'steps':>6} {'p50 ms':>8} {'p99 ms':>8} {'p99.9 ms':>9} {'max ms':>8}  notes")
    for name in ("lockstep", "realtime", "inprocess_step"):
        r = report[name]
        notes = "" if name == "inprocess_step" else (f"late {r['late']}, lost {r['lost']}, deadline misses "
                                                     f"{r['deadline_misses']}, fallbacks {r['fallbacks']}")
        print(f"{name:<16} {r['steps']:>6} {r['p50_ms']:>8.3f} {r['p99_ms']:>8.3f} {r['p999_ms']:>9.3f} "
              f"{r['max_ms']:>8.3f}  {notes}")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
