"""The allocator's public API: build from a vehicle file and settings, then ``step`` once per sample.

::

    alloc = Allocator.from_vehicle_file("schemas/vehicles/x40a.toml", method="mpca")
    result = alloc.step(Demand(y_des=y, effectiveness=G, preview=r, actuator_state=x))
    result.command_rad, result.unallocated, result.saturation, result.status, result.compute_time_s

This is the thin shell around the pure algorithms of ``mpca.service.allocation``: it checks every demand at the
boundary (:class:`DemandError` names what is wrong), times the step with a monotonic clock, and checks that
the command it returns is finite (the allocators themselves project it onto the limits in force).
"""
from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from .allocation.moic import MOIC
from .allocation.mpca import MPCA
from .allocation.pinv import PseudoInverse
from .allocation.settings import MOICSettings, MPCASettings, PinvSettings, WLSSettings, settings_from_mapping
from .allocation.wls import WLS
from mpca.schemas.contract import AllocationResult, Demand, Failure
from mpca.schemas.vehicle import DEFAULT_VEHICLE, Vehicle, load_vehicle

# name -> (allocator, its settings type). MPCA is the paper's; MOIC its static baseline (eq. 5); pinv and wls
# the static peers (PX4's weighted pseudo-inverse with redistribution, Härkegård's active-set WLS).
METHODS = {"mpca": (MPCA, MPCASettings), "moic": (MOIC, MOICSettings), "pinv": (PseudoInverse, PinvSettings),
           "wls": (WLS, WLSSettings)}
MAX_PREVIEW_STEPS = 10  # the demand message carries up to N = 10 preview steps (DESIGN.md §5)


class DemandError(ValueError):
    """A demand that does not fit the vehicle: wrong shape or a value that is not finite."""


def _checked_array(value, shape: tuple, name: str, allow_fewer_rows: bool = False) -> np.ndarray:
    try:
        raw = np.asarray(value)
        if np.iscomplexobj(raw):
            raise DemandError(f"{name}: complex values are not accelerations, angles or rates")
        array = raw.astype(float)
    except (TypeError, ValueError) as err:
        if isinstance(err, DemandError):
            raise
        raise DemandError(f"{name}: not an array of numbers ({err})") from None
    rows_ok = array.ndim == len(shape) and (array.shape[0] <= shape[0] if allow_fewer_rows
                                             else array.shape[0] == shape[0])
    if not rows_ok or array.shape[1:] != shape[1:]:
        expected = f"(≤{shape[0]}, {', '.join(map(str, shape[1:]))})" if allow_fewer_rows else str(shape)
        raise DemandError(f"{name}: expected shape {expected} but found {array.shape}")
    if not np.all(np.isfinite(array)):
        raise DemandError(f"{name}: contains a value that is not finite")
    return array


class Allocator:
    """One vehicle's allocator: MPCA (default), MOIC or a static peer (pinv, wls), behind one ``step``."""

    def __init__(self, vehicle: Vehicle, method: str = "mpca", settings=None):
        if method not in METHODS:
            raise ValueError(f"unknown method {method!r}; expected one of {sorted(METHODS)}")
        core, settings_type = METHODS[method]
        if settings is None:
            settings = settings_type()
        elif isinstance(settings, dict):
            settings = settings_from_mapping(settings_type, settings)
        self.vehicle, self.method, self.settings = vehicle, method, settings
        self.horizon = settings.horizon if method == "mpca" else 0
        self.core = core(vehicle, settings)

    @classmethod
    def from_vehicle_file(cls, path: str | Path = DEFAULT_VEHICLE, method: str = "mpca", settings=None):
        return cls(load_vehicle(path), method, settings)

    def check(self, demand: Demand) -> Demand:
        """The demand with arrays of the right shapes, or :class:`DemandError`."""
        m = self.vehicle.m
        return replace(
            demand,
            y_des=_checked_array(demand.y_des, (3,), "y_des"),
            effectiveness=_checked_array(demand.effectiveness, (3, m), "effectiveness"),
            preview=None if demand.preview is None else _checked_array(
                demand.preview, (max(self.horizon, MAX_PREVIEW_STEPS), 3), "preview", allow_fewer_rows=True),
            actuator_state=None if demand.actuator_state is None else _checked_array(
                demand.actuator_state, (2 * m,), "actuator_state"))

    def step(self, demand: Demand) -> AllocationResult:
        """Allocate one sample; raises :class:`DemandError` for a demand that does not fit (nothing changes)."""
        demand = self.check(demand)
        start = time.perf_counter()
        result = self.core.step(demand)
        elapsed = time.perf_counter() - start
        if not np.all(np.isfinite(result.command_rad)):
            raise RuntimeError(f"{self.method} produced a command that is not finite: {result.command_rad}")
        return replace(result, compute_time_s=elapsed)

    def set_failure(self, failure: Failure) -> None:
        """Report a surface failure (or its end, with ``FailureKind.NONE``); takes effect at the next step."""
        self.core.set_failure(failure)

    def reset(self) -> None:
        """Forget the past (a new run)."""
        self.core.reset()
