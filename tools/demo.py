#!/usr/bin/env python3
"""`make demo`: one failure case flown closed loop in-process with MOIC and with MPCA, side by side.

Until the allocator daemon lands this is the in-process loop of sim_client (DESIGN.md §2): the same
simulator, flight controller, predictor and allocators the daemon will serve, without the transport.
"""
from __future__ import annotations

import argparse
import math
import sys

from service.allocator import Allocator
from sim_client.loop import run, scenario_vehicle
from sim_client.scenarios import SCENARIO_IDS, get_scenario


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenario", default="T2-6", choices=SCENARIO_IDS,
                        help="paper case (default: %(default)s, right tail locked at -1.5 deg)")
    parser.add_argument("--duration", type=float, default=None, help="seconds (default: the whole 50 s)")
    args = parser.parse_args(argv)

    scenario = get_scenario(args.scenario)
    vehicle = scenario_vehicle(scenario)
    print(f"{scenario.id}: {scenario.description}")
    print(f"{'allocator':<10} {'pitch MSE (rad/s)²':>19} {'pitch max (deg/s)':>18} {'roll max (deg/s)':>17} "
          f"{'yaw max (deg/s)':>16} {'unstable':>9} {'step p50/p99 (ms)':>18} {'wall (s)':>9}")
    metrics = {}
    for method in ("moic", "mpca"):
        result = run(scenario, Allocator(vehicle, method), duration_s=args.duration, vehicle=vehicle)
        m = metrics[method] = result.metrics
        print(f"{method:<10} {m.pitch_mse:>19.3e} {math.degrees(m.pitch_max_error):>18.3f} "
              f"{math.degrees(m.roll_max_error):>17.3f} {math.degrees(m.yaw_max_error):>16.3f} "
              f"{'yes' if m.unstable else 'no':>9} {m.compute_p50_ms:>8.3f}/{m.compute_p99_ms:<9.3f} "
              f"{result.wall_time_s:>9.2f}")
    ratio = metrics["moic"].pitch_mse / max(metrics["mpca"].pitch_mse, 1e-300)
    print(f"MOIC/MPCA pitch-rate MSE ratio: {ratio:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
