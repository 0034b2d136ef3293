"""What the allocator is told differs from the truth: allocator-link wrappers (deterministic, no I/O, no clock).

In the built-in cases the simulator's actuators and effectiveness match the allocator's model exactly, so MPCA's
tracking QP starts every step with zero model error. A campaign perturbs three things, without touching the loop
(``mpca.sim_client.loop``), which keeps flying the truth:

- **Actuator model** (``model_zeta_error``, ``model_omega_n_error``): the allocator is built from
  :func:`~.cases.model_vehicle` (ζ and ωn scaled by 1 + e) while the loop flies the truth's.
- **Effectiveness** (``effectiveness_error``): :class:`EffectivenessErrorLink` tells the allocator
  G' = G·diag(f), column j scaled by f_j (:func:`~.cases.column_factors`).
- **Transport delay** (``delay_steps``): :class:`CommandDelayLink` applies the command computed d steps earlier.

The intercept. The loop's demand is already intercept-corrected, y_des = ω̇_des − f − ε with
ε = g(δ_k) − G_t δ_k (eq. 3-4; G_t is G with the LOSS columns scaled by s_j = 1 − loss fraction). Reading chosen:
the identification that reports the wrong slope G'_t = G' diag(s) still fits the measured acceleration at the
operating point, G'_t δ_k + ε' = g(δ_k), as any on-line estimator does where it is; so
ε' = ε − (G'_t − G_t) δ_k and the allocator receives

    y_des' = y_des + (G'_t − G_t) δ_k = y_des + G diag(s ∘ (f − 1)) δ_k,

and every preview step the same shift (the predictor holds ε over the horizon, docs/design.md §3). The demand
carries all this needs: the healthy G and the measured δ_k (``actuator_state``); the failures in force are those
``set_failure`` passed on. The alternative, leaving y_des as it is, would add to the slope error an acceleration
bias (G'_t − G_t)δ_k that the PID's integrator must remove: two errors in one axis. A demand without
``actuator_state`` gets G' only.

The delay holds the measured deflection of the first step (the trimmed start) until the first command arrives, so
the truth's actuators see u(k − d). The allocator is not told: its own prediction assumes none. The compute time,
status and saturation of each result stay those of the step that computed it.
"""
from __future__ import annotations

from collections import deque
from dataclasses import replace

import numpy as np

from mpca.schemas.contract import AllocationResult, Demand, Failure, FailureKind
from mpca.sim_client.aero import effectiveness_scale

__all__ = ["perturbed_demand", "EffectivenessErrorLink", "CommandDelayLink"]


def perturbed_demand(demand: Demand, factors: np.ndarray, loss_scale: np.ndarray) -> Demand:
    """The demand the allocator receives when its G is off by ``factors`` per column (reading in the docstring).

    ``loss_scale``: s_j = 1 − loss fraction of the LOSS failures in force (1 elsewhere).
    """
    G = np.asarray(demand.effectiveness, dtype=float)
    told = G * factors
    if demand.actuator_state is None:
        return replace(demand, effectiveness=told)
    delta = np.asarray(demand.actuator_state, dtype=float)[:G.shape[1]]
    shift = (G * (loss_scale * (factors - 1.0))) @ delta
    preview = None if demand.preview is None else np.asarray(demand.preview, dtype=float) + shift
    return replace(demand, effectiveness=told, y_des=np.asarray(demand.y_des, dtype=float) + shift, preview=preview)


class EffectivenessErrorLink:
    """An allocator link that tells ``inner`` the effectiveness scaled by ``factors`` per column, and the demand
    shifted so that the told model fits the measured acceleration at δ_k (module docstring)."""

    def __init__(self, inner, factors: np.ndarray):
        self.inner = inner
        self.factors = np.asarray(factors, dtype=float)
        self._failures: dict[int, Failure] = {}
        self._loss_scale = np.ones(self.factors.shape[0])

    def set_failure(self, failure: Failure) -> None:
        if failure.kind == FailureKind.NONE:
            self._failures.pop(failure.surface, None)
        else:
            self._failures[failure.surface] = failure
        self._loss_scale = effectiveness_scale(self._failures, self.factors.shape[0])
        self.inner.set_failure(failure)

    def step(self, demand: Demand) -> AllocationResult:
        return self.inner.step(perturbed_demand(demand, self.factors, self._loss_scale))


class CommandDelayLink:
    """An allocator link whose commands reach the actuators ``steps`` steps late (u(k − d) applied at k); before
    the first one arrives, the deflection measured at the first step is held."""

    def __init__(self, inner, steps: int):
        if steps < 1:
            raise ValueError(f"steps = {steps!r}: a delay is at least one step")
        self.inner = inner
        self.steps = int(steps)
        self._queue: deque[np.ndarray] = deque()

    def set_failure(self, failure: Failure) -> None:
        self.inner.set_failure(failure)

    def step(self, demand: Demand) -> AllocationResult:
        result = self.inner.step(demand)
        command = np.asarray(result.command_rad, dtype=float)
        if not self._queue:
            held = command if demand.actuator_state is None else np.asarray(demand.actuator_state)[:command.size]
            self._queue.extend(np.array(held, dtype=float) for _ in range(self.steps))
        self._queue.append(command.copy())
        return replace(result, command_rad=self._queue.popleft())
