"""What every allocation method offers the step path (``mpca.service.monitor``) and the public API
(``mpca.service.allocator``): MPCA, MOIC and the static peers all follow :class:`AllocationMethod`.
"""
from __future__ import annotations

from typing import Protocol

import numpy as np

from mpca.schemas.contract import AllocationResult, Demand, Failure


class AllocationMethod(Protocol):
    """One allocator for one vehicle; ``method`` is its ``mpca.schemas.contract.Method`` label."""

    method: str

    def step(self, demand: Demand) -> AllocationResult:
        """Allocate one checked demand: the command within the limits in force, and what came with it."""

    def set_failure(self, failure: Failure) -> None:
        """Take a failure report (``FailureKind.NONE`` clears one) into account from the next step on."""

    def reset(self) -> None:
        """Start afresh (a new run); reported failures stay in force."""

    def follow(self, command_rad: np.ndarray) -> None:
        """The command sent this step came from another method of the fallback chain: a method whose next
        step depends on the last command (a static allocator's rate box) starts from this one."""

    def prepare(self) -> None:
        """Set the solvers up now, so that the next step pays no set-up cost."""

    def set_time_limit(self, seconds: float | None) -> None:
        """The wall-clock time one step may take inside the solvers (None: the configured default)."""

    def diagnostics(self) -> tuple[np.ndarray | None, tuple[int, ...] | None]:
        """What the last step planned, for telemetry: the output expected one step ahead (rad/s²) and the
        iterations per stage of the method; (None, None) where the method has no such thing."""
