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

from mpca.schemas.contract import (AXES, MAX_PREVIEW_STEPS, AllocationResult, Demand, Failure, Method,
                                   RejectCause)
from mpca.schemas.vehicle import DEFAULT_VEHICLE, Vehicle, load_vehicle

from .allocation.method import AllocationMethod
from .allocation.moic import MOIC
from .allocation.mpca import MPCA
from .allocation.pinv import PseudoInverse
from .allocation.settings import MOICSettings, MPCASettings, PinvSettings, WLSSettings, settings_from_mapping
from .allocation.wls import WLS

# Method -> (allocator, its settings type). MPCA is the paper's; MOIC its static baseline (eq. 5); pinv and wls
# the static peers (PX4's weighted pseudo-inverse with redistribution, Härkegård's active-set WLS).
METHODS = {Method.MPCA: (MPCA, MPCASettings), Method.MOIC: (MOIC, MOICSettings),
           Method.PINV: (PseudoInverse, PinvSettings), Method.WLS: (WLS, WLSSettings)}
METHOD_LABELS = tuple(method.label for method in METHODS)   # "mpca", "moic", "pinv", "wls": what a CLI offers


class DemandError(ValueError):
    """A demand that does not fit the vehicle: wrong shape or a value that is not finite. ``cause`` is the
    :class:`~mpca.schemas.contract.RejectCause` the daemon counts it under."""

    def __init__(self, message: str, cause: RejectCause = RejectCause.BAD_DIMENSION):
        super().__init__(message)
        self.cause = cause


def _checked_array(value, shape: tuple, name: str, allow_fewer_rows: bool = False) -> np.ndarray:
    try:
        raw = np.asarray(value)
        if np.iscomplexobj(raw):
            raise DemandError(f"{name}: complex values are not accelerations, angles or rates", RejectCause.OTHER)
        array = raw.astype(float)
    except (TypeError, ValueError) as err:
        if isinstance(err, DemandError):
            raise
        raise DemandError(f"{name}: not an array of numbers ({err})", RejectCause.OTHER) from None
    rows_ok = array.ndim == len(shape) and (array.shape[0] <= shape[0] if allow_fewer_rows
                                             else array.shape[0] == shape[0])
    if not rows_ok or array.shape[1:] != shape[1:]:
        expected = f"(≤{shape[0]}, {', '.join(map(str, shape[1:]))})" if allow_fewer_rows else str(shape)
        raise DemandError(f"{name}: expected shape {expected} but found {array.shape}")
    if not np.all(np.isfinite(array)):
        raise DemandError(f"{name}: contains a value that is not finite", RejectCause.NOT_FINITE)
    return array


def check_demand(demand: Demand, m: int, preview_rows: int = MAX_PREVIEW_STEPS) -> Demand:
    """The demand with float arrays of the right shapes for m surfaces, or :class:`DemandError` naming the
    field. ``preview`` may hold fewer than ``preview_rows`` rows."""
    return replace(
        demand,
        y_des=_checked_array(demand.y_des, (AXES,), "y_des"),
        effectiveness=_checked_array(demand.effectiveness, (AXES, m), "effectiveness"),
        preview=None if demand.preview is None else _checked_array(
            demand.preview, (preview_rows, AXES), "preview", allow_fewer_rows=True),
        actuator_state=None if demand.actuator_state is None else _checked_array(
            demand.actuator_state, (2 * m,), "actuator_state"))


def build_method(vehicle: Vehicle, method: str | Method, settings=None) -> AllocationMethod:
    """The allocation method named ``method`` (a :class:`Method` or its label) for ``vehicle``, with ``settings``:
    its settings dataclass, a (nested) mapping of them (unknown keys refused by name), or None for the defaults."""
    try:
        key = method if isinstance(method, Method) else Method.from_name(method)
        core, settings_type = METHODS[key]
    except (ValueError, KeyError):
        raise ValueError(f"unknown method {method!r}; expected one of {sorted(METHOD_LABELS)}") from None
    if settings is None:
        settings = settings_type()
    elif isinstance(settings, dict):
        settings = settings_from_mapping(settings_type, settings)
    return core(vehicle, settings)


class Allocator:
    """One vehicle's allocator: MPCA (default), MOIC or a static peer (pinv, wls), behind one ``step``."""

    def __init__(self, vehicle: Vehicle, method: str = "mpca", settings=None):
        """
        Parameters
        ----------
        vehicle : the vehicle (``mpca.schemas.vehicle.load_vehicle``): surfaces, limits, actuators.
        method : ``"mpca"`` (default), ``"moic"``, ``"pinv"`` or ``"wls"``.
        settings : the method's settings dataclass (``mpca.service.allocation.settings``), a mapping of its
            fields (unknown keys are refused by name), or None for the documented defaults.
        """
        self.core = build_method(vehicle, method, settings)
        self.vehicle, self.method, self.settings = vehicle, self.core.method, self.core.settings

    @classmethod
    def from_vehicle_file(cls, path: str | Path = DEFAULT_VEHICLE, method: str = "mpca", settings=None):
        """The allocator for the vehicle file at ``path`` (raises ``VehicleFileError`` naming key and value)."""
        return cls(load_vehicle(path), method, settings)

    def check(self, demand: Demand) -> Demand:
        """The demand with arrays of the right shapes, or :class:`DemandError`."""
        return check_demand(demand, self.vehicle.m, max(getattr(self.settings, "horizon", 0), MAX_PREVIEW_STEPS))

    def step(self, demand: Demand) -> AllocationResult:
        """Allocate one sample.

        Parameters
        ----------
        demand : y_des (3,) rad/s², G (3, m) rad/s² per rad, optional preview (≤ 10, 3) and measured [δ; δ̇].

        Returns
        -------
        AllocationResult
            The command (rad), the unallocated acceleration, saturation bits, solver status and iterations,
            and the compute time (s).

        Raises
        ------
        DemandError
            The demand does not fit the vehicle (wrong shape, not finite); nothing changes.
        """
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
