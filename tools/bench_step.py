#!/usr/bin/env python3
"""Per-step compute time of MPCA (OSQP), MPCA (LCP: Lemke's method for the tracking QP), MPCA (cvxpy reference),
MOIC (HiGHS) and the static peers (weighted pseudo-inverse, active-set WLS) on one step sequence.

The sequence is recorded from a closed-loop run of a paper scenario (default T2-6: right tail locked,
ζ = 0.7, ωn = 12/8/5 rad/s), every demand with its effectiveness, preview and measured actuator state, and
the failure reports; each path then replays exactly those inputs in this one process. ``--sequence generated``
replays the harsh offline-verification sequence instead (jumps, saturation, every failure kind).

``mpca_osqp`` is the production MPCA: each QP first tries its unconstrained solution (exact where no
constraint is active, no iteration) and goes to OSQP otherwise; ``mpca_iterative`` is the same MPCA with every QP
sent to OSQP (``unconstrained_first = False``, the behaviour before), the baseline of that path.

Timing is the allocator's step alone (perf_counter around ``step``), with the garbage collector off during
the timed call and run between calls, as the daemon does; ``prepare()`` is called after each step, untimed by
it, as the daemon does once its answer is out (MPCA writes a refresh of G there), and reported apart. The cvxpy path rebuilds and re-solves its problems
every step (Clarabel at 1e-10) and is timed on every ``--reference-every``-th step, its state synchronised
from the OSQP path first so that both solve the same problems. The LCP path is timed on every step, its state
likewise handed over from an OSQP twin before each step, so that only the tracking back end differs: it reports
Lemke's pivots and the largest command difference to the OSQP twin (production OSQP tolerance, so up to ~1e-4 rad;
``tests/test_lcp.py`` shows the equality to 1e-6 rad against tight OSQP). ``--allocators`` picks the paths
(default all). Prints p50/p99/p99.9 and the ratios; ``--json`` writes ``{"mpca_osqp": {"p50_ms", "p99_ms",
"p999_ms", "max_ms", "steps", ...}, "mpca_lcp": {..., "max_pivots", "pivots_p50", "pivots_p99",
"max_command_diff_vs_osqp_rad", "starts"}, "mpca_cvxpy": {...}, "moic": {...}, "pinv": {...}, "wls": {...},
"ratios": {...}, "sequence": {...}}`` (only the paths run).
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
import mpca.service  # noqa: E402,F401  (first: one BLAS thread, as in the daemon)
import numpy as np  # noqa: E402
from step_sequences import generate_steps, replay  # noqa: E402

from mpca.service.allocation.moic import MOIC  # noqa: E402
from mpca.service.allocation.mpca import MPCA  # noqa: E402
from mpca.service.allocation.pinv import PseudoInverse  # noqa: E402
from mpca.service.allocation.settings import LcpSettings, LcpWarmStart, MPCASettings  # noqa: E402
from mpca.service.allocation.wls import WLS  # noqa: E402
from mpca.schemas.vehicle import DEFAULT_VEHICLE, load_vehicle  # noqa: E402

PATHS = ("mpca_osqp", "mpca_iterative", "mpca_lcp", "mpca_cvxpy", "moic", "pinv", "wls")
ITERATIVE = MPCASettings(unconstrained_first=False)   # every QP to its back end: the baseline of the exact path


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
    from mpca.service.allocator import Allocator
    from mpca.sim_client.loop import run, scenario_vehicle
    from mpca.sim_client.scenarios import get_scenario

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
    """Per-step seconds and iteration counts of ``make()``'s allocator over ``events``, and the seconds of each
    ``prepare()`` called after a step, untimed by the step as in the daemon (MPCA writes a noted refresh of G)."""
    allocator, times, iterations, prepares = make(), [], [], []
    gc.collect()
    for kind, item in events:
        if kind == "reset":
            allocator = make()
        elif kind == "failure":
            allocator.set_failure(item)
        else:
            timed_step(allocator, item, times, iterations)
            start = time.perf_counter()
            allocator.prepare()
            prepares.append(time.perf_counter() - start)
    return np.array(times), np.array(iterations), np.array(prepares)


def reference_replay(vehicle, events, every: int):
    """Time the cvxpy path on every ``every``-th demand, its state handed over from an OSQP twin that steps
    (untimed) through every demand, so that both paths solve the same problems."""
    from mpca.service.allocation.reference import ReferenceSolver  # offline only: never on the step path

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


def lcp_replay(vehicle, events, warm_start: LcpWarmStart):
    """Time MPCA with the tracking QP on Lemke's method on every demand, its state handed over from an OSQP twin
    before each step (so that only the tracking back end differs). Returns (times, MPCA iterations, pivots,
    command differences to the twin in rad, Counter of the warm starts used)."""
    from collections import Counter
    settings = MPCASettings(tracking_solver="lcp", lcp=LcpSettings(warm_start=warm_start), unconstrained_first=False)

    def pair():
        return MPCA(vehicle), MPCA(vehicle, settings)

    (twin, lcp), times, iterations, pivots, diffs, starts = pair(), [], [], [], [], Counter()
    for kind, item in events:
        if kind == "reset":
            twin, lcp = pair()
        elif kind == "failure":
            twin.set_failure(item)
            lcp.set_failure(item)
        else:
            lcp.state = copy.deepcopy(twin.state)
            timed_step(lcp, item, times, iterations)
            pivots.append(lcp.last_tracking.iterations if lcp.last_tracking is not None else 0)
            starts[lcp.tracking_solver.last_start] += 1
            command = lcp.state.last_command.copy()
            diffs.append(float(np.max(np.abs(twin.step(item).command_rad - command))))
    return np.array(times), np.array(iterations), np.array(pivots), np.array(diffs), starts


def stats(times: np.ndarray, iterations: np.ndarray, prepares: np.ndarray | None = None) -> dict:
    ms = times * 1e3
    report = {"p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)),
              "p999_ms": float(np.percentile(ms, 99.9)), "max_ms": float(ms.max()), "steps": int(ms.size),
              "iterations_p50": float(np.median(iterations)), "iterations_max": int(iterations.max()),
              "share_without_iterations": float(np.mean(iterations == 0))}
    if prepares is not None:
        report |= {"prepare_p99_ms": float(np.percentile(prepares, 99) * 1e3),
                   "prepare_max_ms": float(prepares.max() * 1e3)}
    return report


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
    parser.add_argument("--allocators", default=",".join(PATHS), metavar="NAME,NAME,...",
                        help=f"paths to time, comma-separated, from {', '.join(PATHS)} (default: all)")
    parser.add_argument("--lcp-warm-start", choices=[w.value for w in LcpWarmStart],
                        default=LcpSettings().warm_start.value,
                        help="Lemke's starting basis for mpca_lcp (default: %(default)s)")
    parser.add_argument("--json", metavar="FILE", help="write the results as JSON")
    args = parser.parse_args(argv)
    paths = [p.strip() for p in args.allocators.split(",") if p.strip()]
    unknown = [p for p in paths if p not in PATHS]
    if unknown or not paths:
        parser.error(f"--allocators: unknown {', '.join(unknown) or '(none given)'}; known: {', '.join(PATHS)}")
    paths = [p for p in PATHS if p in paths]

    base = load_vehicle(args.vehicle)
    if args.sequence == "closed-loop":
        vehicle, events = record_closed_loop(args.scenario, base, args.duration)
        sequence = {"kind": "closed-loop", "scenario": args.scenario}
    else:
        vehicle, events = base, generated_events(base, args.steps_per_segment)
        sequence = {"kind": "generated", "steps_per_segment": args.steps_per_segment}
    sequence["steps"] = sum(1 for kind, _ in events if kind == "demand")

    report = {}
    makers = {"mpca_osqp": lambda: MPCA(vehicle), "mpca_iterative": lambda: MPCA(vehicle, ITERATIVE),
              "moic": lambda: MOIC(vehicle),
              "pinv": lambda: PseudoInverse(vehicle), "wls": lambda: WLS(vehicle)}
    for name in paths:
        if name in makers:
            report[name] = stats(*timed_replay(makers[name], events))
        elif name == "mpca_cvxpy":
            report[name] = stats(*reference_replay(vehicle, events, args.reference_every))
        else:
            times, iterations, pivots, diffs, starts = lcp_replay(vehicle, events, LcpWarmStart(args.lcp_warm_start))
            report[name] = stats(times, iterations) | {
                "max_pivots": int(pivots.max()), "pivots_p50": float(np.median(pivots)),
                "pivots_p99": float(np.percentile(pivots, 99)), "pivots_mean": float(pivots.mean()),
                "max_command_diff_vs_osqp_rad": float(diffs.max()), "warm_start": args.lcp_warm_start,
                "starts": dict(sorted(starts.items()))}
    report["sequence"] = sequence
    report["machine"] = {"python": platform.python_version(),
                         "processor": platform.processor() or platform.machine()}
    ratios = {}
    for a, b, key in (("mpca_osqp", "mpca_iterative", "osqp_over_iterative"),
                      ("mpca_cvxpy", "mpca_osqp", "cvxpy_over_osqp"), ("mpca_lcp", "mpca_osqp", "lcp_over_osqp"),
                      ("mpca_osqp", "moic", "mpca_osqp_over_moic"), ("pinv", "moic", "pinv_over_moic"),
                      ("wls", "moic", "wls_over_moic")):
        if a in report and b in report:
            ratios[f"{key}_p50"] = report[a]["p50_ms"] / report[b]["p50_ms"]
            ratios[f"{key}_p99"] = report[a]["p99_ms"] / report[b]["p99_ms"]
    report["ratios"] = ratios

    print(f"sequence: {sequence}")
    print(f"{'path':<15} {'steps':>6} {'p50 ms':>8} {'p99 ms':>8} {'p99.9 ms':>9} {'max ms':>8} {'iter p50':>9} "
          f"{'iter max':>9}")
    for name in paths:
        r = report[name]
        print(f"{name:<15} {r['steps']:>6} {r['p50_ms']:>8.3f} {r['p99_ms']:>8.3f} {r['p999_ms']:>9.3f} "
              f"{r['max_ms']:>8.3f} {r['iterations_p50']:>9.0f} {r['iterations_max']:>9d}")
    for name in ("mpca_osqp", "mpca_iterative"):
        if name in report:
            r = report[name]
            print(f"{name}: {100 * r['share_without_iterations']:.1f} % of steps answered by the unconstrained "
                  f"solution; prepare() after a step p99 {r['prepare_p99_ms']:.3f} ms, max {r['prepare_max_ms']:.3f} ms")
    if "mpca_lcp" in report:
        r = report["mpca_lcp"]
        print(f"mpca_lcp: Lemke pivots p50 {r['pivots_p50']:g}, p99 {r['pivots_p99']:g}, max {r['max_pivots']} "
              f"(mean {r['pivots_mean']:.2f}; warm start {r['warm_start']}: {r['starts']}); "
              f"max |command − OSQP twin| {r['max_command_diff_vs_osqp_rad']:.2e} rad "
              f"({np.degrees(r['max_command_diff_vs_osqp_rad']):.2e} deg)")
    if ratios:
        print("ratios: " + ", ".join(f"{k} {v:.2f}" for k, v in ratios.items()))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
