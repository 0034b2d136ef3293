#!/usr/bin/env python3
"""Per-step compute time of MPCA (OSQP), MPCA (cvxpy reference) and MOIC (HiGHS) on one step sequence.

The sequence is recorded from a closed-loop run of a paper scenario (default T2-6: right tail locked,
ζ = 0.7, ωn = 12/8/5 rad/s), every demand with its effectiveness, preview and measured actuator state, and
the failure reports; each path then replays exactly those inputs in this one process. ``--sequence generated``
replays the harsh offline-verification sequence instead (jumps, saturation, every failure kind).

Timing is the allocator's step alone (perf_counter around ``step``), with the garbage collector off during
the timed call and run between calls, as the daemon does. The cvxpy path rebuilds and re-solves its problems
every step (Clarabel at 1e-10) and is timed on every ``--reference-every``-th step, its state synchronised
from the OSQP path first so that both solve the same problems. Prints p50/p99/p99.9 and the ratios;
``--json`` writes ``{"mpca_osqp": {"p50_ms", "p99_ms", "p999_ms", "max_ms", "steps", ...}, "mpca_cvxpy": {...},
"moic": {...}, "ratios": {...}, "sequence": {...}}``.
"""
from __future__ import annotations

import argparse
import copy
import gc
import json
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import service  # noqa: E402,F401  (first: one BLAS thread, as in the daemon)
import numpy as np  # noqa: E402
from step_sequences import generate_steps, replay  # noqa: E402

from service.allocation.moic import MOIC  # noqa: E402
from service.allocation.mpca import MPCA  # noqa: E402
from service.vehicle import DEFAULT_VEHICLE, load_vehicle  # noqa: E402


class Recorder:
    """An allocator link that records every failure report and demand on its way to the real allocator."""

    def __init__(self, inner):
        self.inner, self.events = inner, []

    def step(self, demand):
        self.events.append(("demand", demand))
        return self.inner.step(demand)

    def set_failure(self, failure):
        self.events.append(("failure", failure))
        self.inner.set_failure(failure)


def record_closed_loop(scenario_id: str, base_vehicle, duration_s: float | None):
    """(vehicle, events) of a closed-loop MPCA run of a paper scenario."""
    from service.allocator import Allocator
    from sim_client.loop import run, scenario_vehicle
    from sim_client.scenarios import get_scenario

    scenario = get_scenario(scenario_id)
    vehicle = scenario_vehicle(scenario, base_vehicle)
    recorder = Recorder(Allocator(vehicle, "mpca"))
    run(scenario, recorder, duration_s=duration_s, vehicle=vehicle)
    return vehicle, recorder.events


def generated_events(vehicle, steps_per_segment: int):
    """The offline-verification sequence as events, actuator states closed on MPCA's own commands."""
    events = []
    mpca = {}

    def allocate(step, demand):
        if step.index == 0:
            mpca["a"] = MPCA(vehicle)
            events.append(("reset", None))
        if step.failure is not None:
            events.append(("failure", step.failure))
            mpca["a"].set_failure(step.failure)
        events.append(("demand", demand))
        return mpca["a"].step(demand).command_rad

    replay(vehicle, generate_steps(vehicle, steps_per_segment), allocate)
    return events


def timed_step(allocator, demand, times: list, iterations: list):
    """One step with the collector off, as on the daemon's step path."""
    gc.disable()
    start = time.perf_counter()
    result = allocator.step(demand)
    times.append(time.perf_counter() - start)
    gc.enable()
    iterations.append(result.iterations)


def timed_replay(make, events):
    """Per-step seconds and iteration counts of ``make()``'s allocator over ``events``."""
    allocator, times, iterations = make(), [], []
    gc.collect()
    for kind, item in events:
        if kind == "reset":
            allocator = make()
        elif kind == "failure":
            allocator.set_failure(item)
        else:
            timed_step(allocator, item, times, iterations)
    return np.array(times), np.array(iterations)


def reference_replay(vehicle, events, every: int):
    """Time the cvxpy path on every ``every``-th demand, its state handed over from an OSQP twin that steps
    (untimed) through every demand, so that both paths solve the same problems."""
    from service.allocation.reference import ReferenceSolver  # offline only: never on the step path

    def pair():
        return MPCA(vehicle), MPCA(vehicle, solver_factory=ReferenceSolver)

    (twin, reference), times, iterations, k = pair(), [], [], 0
    for kind, item in events:
        if kind == "reset":
            twin, reference = pair()
        elif kind == "failure":
            twin.set_failure(item)
        else:
            if k % every == 0:
                reference.state = copy.deepcopy(twin.state)
                timed_step(reference, item, times, iterations)
            twin.step(item)
            k += 1
    return np.array(times), np.array(iterations)


def stats(times: np.ndarray, iterations: np.ndarray) -> dict:
    ms = times * 1e3
    return {"p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)),
            "p999_ms": float(np.percentile(ms, 99.9)), "max_ms": float(ms.max()), "steps": int(ms.size),
            "iterations_p50": float(np.median(iterations)), "iterations_max": int(iterations.max())}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--vehicle", default=str(DEFAULT_VEHICLE), help="vehicle file (default: %(default)s)")
    parser.add_argument("--sequence", choices=("closed-loop", "generated"), default="closed-loop",
                        help="recorded closed-loop scenario or the generated verification sequence "
                             "(default: %(default)s)")
    parser.add_argument("--scenario", default="T2-6", help="scenario recorded for closed-loop (default: %(default)s)")
    parser.add_argument("--duration", type=float, default=None, help="seconds of the scenario (default: all, 50 s)")
    parser.add_argument("--steps-per-segment", type=int, default=200,
                        help="for --sequence generated: steps per segment, six segments (default: %(default)s)")
    parser.add_argument("--reference-every", type=int, default=10,
                        help="time the cvxpy path on every N-th step (default: %(default)s)")
    parser.add_argument("--json", metavar="FILE", help="write the results as JSON")
    args = parser.parse_args(argv)

    base = load_vehicle(args.vehicle)
    if args.sequence == "closed-loop":
        vehicle, events = record_closed_loop(args.scenario, base, args.duration)
        sequence = {"kind": "closed-loop", "scenario": args.scenario}
    else:
        vehicle, events = base, generated_events(base, args.steps_per_segment)
        sequence = {"kind": "generated", "steps_per_segment": args.steps_per_segment}
    sequence["steps"] = sum(1 for kind, _ in events if kind == "demand")

    osqp_times, osqp_iters = timed_replay(lambda: MPCA(vehicle), events)
    moic_times, moic_iters = timed_replay(lambda: MOIC(vehicle), events)
    reference_times, reference_iters = reference_replay(vehicle, events, args.reference_every)

    report = {"mpca_osqp": stats(osqp_times, osqp_iters), "mpca_cvxpy": stats(reference_times, reference_iters),
              "moic": stats(moic_times, moic_iters), "sequence": sequence,
              "machine": {"python": platform.python_version(), "processor": platform.processor() or platform.machine()}}
    report["ratios"] = {
        "cvxpy_over_osqp_p50": report["mpca_cvxpy"]["p50_ms"] / report["mpca_osqp"]["p50_ms"],
        "cvxpy_over_osqp_p99": report["mpca_cvxpy"]["p99_ms"] / report["mpca_osqp"]["p99_ms"],
        "mpca_osqp_over_moic_p50": report["mpca_osqp"]["p50_ms"] / report["moic"]["p50_ms"]}

    print(f"sequence: {sequence}")
    print(f"{'path':<12} {'steps':>6} {'p50 ms':>8} {'p99 ms':>8} {'p99.9 ms':>9} {'max ms':>8} {'iter p50':>9}")
    for name in ("mpca_osqp", "mpca_cvxpy", "moic"):
        r = report[name]
        print(f"{name:<12} {r['steps']:>6} {r['p50_ms']:>8.3f} {r['p99_ms']:>8.3f} {r['p999_ms']:>9.3f} "
              f"{r['max_ms']:>8.3f} {r['iterations_p50']:>9.0f}")
    ratios = report["ratios"]
    print(f"cvxpy / OSQP: {ratios['cvxpy_over_osqp_p50']:.0f}x at p50, {ratios['cvxpy_over_osqp_p99']:.0f}x at p99; "
          f"MPCA (OSQP) / MOIC at p50: {ratios['mpca_osqp_over_moic_p50']:.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
