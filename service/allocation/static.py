"""The shell every static allocator shares (MOIC, pseudo-inverse, WLS): failures applied, the rate-limited box
of paper §II, the command projected onto it, saturation flags. A subclass only says how to allocate in the box.
"""
from __future__ import annotations

import numpy as np

from .effectiveness import FailureSet, apply_failures, validate_failure
from .limits import saturation_flags
from mpca.schemas.contract import SAMPLE_PERIOD_S, AllocationResult, Demand, Failure


def rate_limited_box(previous: np.ndarray, lower: np.ndarray, upper: np.ndarray, rate_max: np.ndarray,
                     dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """δ̄_min(k), δ̄_max(k) of paper §II; where the intersection is empty, the position limits alone."""
    box_lower = np.maximum(lower, previous - rate_max * dt_s)
    box_upper = np.minimum(upper, previous + rate_max * dt_s)
    empty = box_lower > box_upper
    return np.where(empty, lower, box_lower), np.where(empty, upper, box_upper)


class StaticAllocator:
    """An :class:`~mpca.service.allocation.method.AllocationMethod` for a static allocator. Subclasses implement
    ``_allocate(g, y, preferred, box_lower, box_upper) -> (δ, status, iterations)``."""

    method = "static"

    def __init__(self, vehicle, dt_s: float = SAMPLE_PERIOD_S):
        self.vehicle = vehicle
        self.dt_s = dt_s
        self.failures = FailureSet()
        self.previous_command = vehicle.preferred_rad.copy()

    def set_failure(self, failure: Failure) -> None:
        validate_failure(failure, self.vehicle.m)
        self.failures = self.failures.with_failure(failure)

    def reset(self, command: np.ndarray | None = None) -> None:
        """Forget the past: the next step's rate limits start from ``command`` (default: preferred)."""
        self.previous_command = (self.vehicle.preferred_rad if command is None else np.asarray(command)).copy()

    def follow(self, command_rad: np.ndarray) -> None:
        """Another method answered: the next step's rate box starts from the command that was sent."""
        self.previous_command = np.array(command_rad, dtype=float)

    def prepare(self) -> None:
        """Nothing to prepare beyond what the first step builds (a few microseconds)."""

    def set_time_limit(self, seconds: float | None) -> None:
        """A static allocation ends in a bounded number of iterations; no time limit applies."""

    def diagnostics(self) -> tuple[None, None]:
        """A static allocator plans nothing ahead."""
        return None, None

    def step(self, demand: Demand) -> AllocationResult:
        v = self.vehicle
        position = demand.actuator_state[:v.m] if demand.actuator_state is not None else self.previous_command
        g, lower, upper = apply_failures(demand.effectiveness, v.lower_rad, v.upper_rad, self.failures, position)
        box_lower, box_upper = rate_limited_box(self.previous_command, lower, upper, v.rate_max_rad_s, self.dt_s)
        preferred = np.clip(v.preferred_rad, lower, upper)
        command, status, iterations = self._allocate(g, demand.y_des, preferred, box_lower, box_upper)
        command = np.clip(command, box_lower, box_upper)
        rate_lower = np.where(box_lower > lower, box_lower, -np.inf)
        rate_upper = np.where(box_upper < upper, box_upper, np.inf)
        self.previous_command = command
        return AllocationResult(command_rad=command, unallocated=demand.y_des - g @ command,
                                saturation=saturation_flags(command, lower, upper, command, rate_lower, rate_upper),
                                status=status, iterations=iterations, method=self.method)

    def _allocate(self, g, y, preferred, box_lower, box_upper):
        raise NotImplementedError
