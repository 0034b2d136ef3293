#!/usr/bin/env python3
"""Verify the production solvers against the accurate reference, step by step.

MPCA (OSQP, production tolerance) and MOIC (HiGHS) are driven through the generated step sequence
(tools/step_sequences.py: nominal, saturated, infeasible target, locked, loss, floating). Before every step a
reference twin (the same builders, solved by cvxpy + Clarabel at 1e-10) is given the production allocator's
exact state, so both solve the same problems; the difference of their commands is the solver error alone.
Prints a table per segment and, with --json, writes::

    {"steps": int, "tolerance_deg": float, "passed": bool,
     "mpca": {"steps", "max_command_diff_deg", "p99_command_diff_deg", "max_objective_gap", "segments": {...}},
     "moic": {...}}

The objective gap is |J_osqp − J_ref| / max(1, |J_ref|) over the QPs of the step (both MPCA stages).
"""
from __future__ import annotations

import argparse
import copy
import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from step_sequences import SEGMENTS, generate_steps, replay  # noqa: E402

from mpca.service.allocation.moic import MOIC  # noqa: E402
from mpca.service.allocation.mpca import MPCA  # noqa: E402
from mpca.service.allocation.reference import ReferenceSolver  # noqa: E402
from mpca.schemas.vehicle import DEFAULT_VEHICLE, load_vehicle  # noqa: E402

TOLERANCE_DEG = 0.05  # docs/design.md §9: first command within 0.05 deg of the reference


def _gap(production: float, reference: float) -> float:
    return abs(production - reference) / max(1.0, abs(reference))


class Twin:
    """A production allocator and its reference twin, synchronised before every step."""

    def __init__(self, make_production, make_reference, sync, objectives):
        self.make_production, self.make_reference = make_production, make_reference
        self.sync, self.objectives = sync, objectives
        self.diffs: dict[str, list[float]] = {s: [] for s in SEGMENTS}
        self.gaps: dict[str, list[float]] = {s: [] for s in SEGMENTS}

    def __call__(self, step, demand):
        if step.index == 0:
            self.production, self.reference = self.make_production(), self.make_reference()
        if step.failure is not None:
            self.production.set_failure(step.failure)
        self.sync(self.production, self.reference)
        got = self.production.step(demand)
        ref = self.reference.step(demand)
        self.diffs[step.segment].append(math.degrees(float(np.max(np.abs(got.command_rad - ref.command_rad)))))
        self.gaps[step.segment].append(max(_gap(a, b) for a, b in self.objectives(self.production, self.reference)))
        return got.command_rad

    def summary(self) -> dict:
        every = [d for s in SEGMENTS for d in self.diffs[s]]
        gaps = [g for s in SEGMENTS for g in self.gaps[s]]
        segments = {s: {"steps": len(self.diffs[s]), "max_command_diff_deg": max(self.diffs[s]),
                        "max_objective_gap": max(self.gaps[s])} for s in SEGMENTS if self.diffs[s]}
        return {"steps": len(every), "max_command_diff_deg": max(every),
                "p99_command_diff_deg": float(np.percentile(every, 99)), "max_objective_gap": max(gaps),
                "segments": segments}


def mpca_twin(vehicle) -> Twin:
    def sync(production: MPCA, reference: MPCA):
        reference.state = copy.deepcopy(production.state)

    def objectives(production: MPCA, reference: MPCA):
        return [(production.last_target.objective, reference.last_target.objective),
                (production.last_tracking.objective, reference.last_tracking.objective)]

    return Twin(lambda: MPCA(vehicle), lambda: MPCA(vehicle, solver_factory=ReferenceSolver), sync, objectives)


def moic_twin(vehicle) -> Twin:
    def sync(production: MOIC, reference: MOIC):
        reference.previous_command = production.previous_command.copy()
        reference.failures = production.failures

    def objectives(production: MOIC, reference: MOIC):
        return [(production.last_solution.objective, reference.last_solution.objective)]

    return Twin(lambda: MOIC(vehicle), lambda: MOIC(vehicle, solver=ReferenceSolver()), sync, objectives)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--vehicle", default=str(DEFAULT_VEHICLE), help="vehicle file (default: %(default)s)")
    parser.add_argument("--steps-per-segment", type=int, default=200,
                        help="steps in each of the %d segments (default: %%(default)s)" % len(SEGMENTS))
    parser.add_argument("--seed", type=int, default=0, help="sequence seed (default: %(default)s)")
    parser.add_argument("--json", metavar="FILE", help="write the results as JSON")
    args = parser.parse_args(argv)

    vehicle = load_vehicle(args.vehicle)
    steps = generate_steps(vehicle, args.steps_per_segment, args.seed)
    report = {"steps": len(steps), "tolerance_deg": TOLERANCE_DEG}
    for name, twin in (("mpca", mpca_twin(vehicle)), ("moic", moic_twin(vehicle))):
        replay(vehicle, steps, twin)
        report[name] = twin.summary()
    report["passed"] = all(report[n]["max_command_diff_deg"] <= TOLERANCE_DEG for n in ("mpca", "moic"))

    print(f"{'segment':<18} {'steps':>6} {'MPCA max Δu (deg)':>18} {'MPCA gap':>10} "
          f"{'MOIC max Δu (deg)':>18} {'MOIC gap':>10}")
    for s in SEGMENTS:
        a, b = report["mpca"]["segments"][s], report["moic"]["segments"][s]
        print(f"{s:<18} {a['steps']:>6} {a['max_command_diff_deg']:>18.2e} {a['max_objective_gap']:>10.1e} "
              f"{b['max_command_diff_deg']:>18.2e} {b['max_objective_gap']:>10.1e}")
    for n in ("mpca", "moic"):
        r = report[n]
        print(f"{n.upper()}: {r['steps']} steps, max command difference {r['max_command_diff_deg']:.2e} deg "
              f"(p99 {r['p99_command_diff_deg']:.2e}), max objective gap {r['max_objective_gap']:.1e}")
    print(f"{'PASS' if report['passed'] else 'FAIL'}: tolerance {TOLERANCE_DEG} deg")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))
    return 0 if report["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
