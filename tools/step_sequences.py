"""Generated step sequences for offline verification and benchmarks (shared by verify_offline and bench_step).

Six segments, each a run of demands with the effectiveness drifting as θ would (±5 %, and q̄ ±20 %):

- ``nominal``: demands made by a smooth deflection path inside half the limits (reachable);
- ``saturated``: the same shape at 1.5× the limits (positions and rates saturate);
- ``infeasible_target``: random jumps across the whole range every 15 steps (the target cannot meet them);
- ``locked``, ``loss``, ``floating``: nominal demands with the right tail locked at −1.5 deg, the left flap at
  50 % effectiveness, the body flap floating (its measured position wanders on its own).

The actuator state between steps follows the allocator's linear model (eq. 7) driven by the allocator's own
command, so every segment is a closed actuator loop; previews are the sequence's own future demands.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mpca.service.allocation.actuator import ActuatorModel
from mpca.schemas.contract import SAMPLE_PERIOD_S, Demand, Failure, FailureKind

SEGMENTS = ("nominal", "saturated", "infeasible_target", "locked", "loss", "floating")
PREVIEW_STEPS = 10
FLOATING_SURFACE, LOCKED_SURFACE, LOSS_SURFACE = 4, 2, 1


@dataclass(frozen=True)
class RecordedStep:
    segment: str
    index: int               # step within its segment
    demand: Demand           # actuator_state left empty: the replay fills it
    failure: Failure | None  # reported to the allocator before this step


def _deflection_path(vehicle, steps: int, scale: float, jumps: bool, rng) -> np.ndarray:
    centre = 0.5 * (vehicle.upper_rad + vehicle.lower_rad)
    half = 0.5 * (vehicle.upper_rad - vehicle.lower_rad)
    if jumps:
        levels = rng.uniform(-1.0, 1.0, size=(steps // 15 + 1, vehicle.m))
        return centre + scale * half * np.repeat(levels, 15, axis=0)[:steps]
    t = np.arange(steps) * SAMPLE_PERIOD_S
    freq = rng.uniform(0.2, 1.5, size=(3, vehicle.m))
    phase = rng.uniform(0, 2 * math.pi, size=(3, vehicle.m))
    wave = np.sin(2 * math.pi * freq[None] * t[:, None, None] + phase[None]).mean(axis=1)
    return centre + scale * half * wave


def generate_steps(vehicle, steps_per_segment: int = 200, seed: int = 0) -> list[RecordedStep]:
    """The six segments in order; ``steps_per_segment × 6`` steps in all, deterministic for a seed."""
    rng = np.random.default_rng(seed)
    g_nominal = vehicle.effectiveness()
    failures = {"locked": Failure(LOCKED_SURFACE, FailureKind.LOCKED, position_rad=math.radians(-1.5)),
                "loss": Failure(LOSS_SURFACE, FailureKind.LOSS, loss_fraction=0.5),
                "floating": Failure(FLOATING_SURFACE, FailureKind.FLOATING)}
    steps: list[RecordedStep] = []
    for segment in SEGMENTS:
        n = steps_per_segment + PREVIEW_STEPS
        scale = {"saturated": 1.5, "infeasible_target": 1.0}.get(segment, 0.5)
        path = _deflection_path(vehicle, n, scale, segment == "infeasible_target", rng)
        t = np.arange(n) * SAMPLE_PERIOD_S
        drift = 1.0 + 0.05 * np.sin(2 * math.pi * 0.1 * t[:, None, None] + rng.uniform(0, 6, (1, 3, vehicle.m)))
        qbar = 1.0 + 0.2 * np.sin(2 * math.pi * 0.05 * t)
        g = g_nominal[None] * drift * qbar[:, None, None]
        y = np.einsum("kij,kj->ki", g, path)
        for k in range(steps_per_segment):
            demand = Demand(y_des=y[k], effectiveness=g[k], preview=y[k + 1:k + 1 + PREVIEW_STEPS], sequence=k)
            steps.append(RecordedStep(segment, k, demand, failures.get(segment) if k == 0 else None))
    return steps


def floating_position(vehicle, k: int) -> tuple[float, float]:
    """Where the floating surface trails at step k (rad, rad/s): a slow wander with the flow."""
    amplitude, omega = math.radians(4.0), 2 * math.pi * 0.3
    return vehicle.preferred_rad[FLOATING_SURFACE] + amplitude * math.sin(omega * k * SAMPLE_PERIOD_S), \
        amplitude * omega * math.cos(omega * k * SAMPLE_PERIOD_S)


def replay(vehicle, steps: list[RecordedStep], allocate, dt_s: float = SAMPLE_PERIOD_S):
    """Drive ``allocate(step, demand) -> command`` through ``steps`` with the actuator state closed on the
    linear model; failures are handed over in ``step.failure``. Each segment (``step.index == 0``) restarts
    at the preferred deflections at rest: ``allocate`` should start a fresh allocator there too."""
    model = ActuatorModel.from_vehicle(vehicle, dt_s)
    x = None
    for step in steps:
        if step.index == 0:
            x = np.concatenate([vehicle.preferred_rad, np.zeros(vehicle.m)])
        if step.segment == "floating":
            x[FLOATING_SURFACE], x[vehicle.m + FLOATING_SURFACE] = floating_position(vehicle, step.index)
        demand = Demand(y_des=step.demand.y_des, effectiveness=step.demand.effectiveness,
                        preview=step.demand.preview, actuator_state=x.copy(), sequence=step.demand.sequence)
        command = allocate(step, demand)
        x = model.predict(x, command)
        if step.segment == "locked":
            x[LOCKED_SURFACE], x[vehicle.m + LOCKED_SURFACE] = math.radians(-1.5), 0.0
