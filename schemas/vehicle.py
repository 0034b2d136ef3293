"""Vehicle files (``schemas/vehicles/*.toml``): load, validate, and derive the allocator's numbers.

A vehicle file holds angles in degrees (keys ending ``_deg``); everything returned here is SI and radians.
Validation happens once, here, at the boundary: a bad file raises :class:`VehicleFileError` naming the key
and the value, and nothing downstream re-checks it.

Optional: a ``[jsbsim]`` section names the JSBSim aircraft the simulator flies as its truth (``mpca-sim --fdm
jsbsim``) and the trim condition; then every ``[[surface]]`` also names the JSBSim property it drives::

    [jsbsim]
    model = "f22"                      # aircraft directory of the installed jsbsim package
    altitude_m = 4572.0                # trim condition: altitude above sea level,
    airspeed_m_s = 193.0               # true airspeed, level flight, engines running
    integration_step_s = 0.005         # JSBSim's step (must divide the 0.02 s control step)

    [[surface]]
    ...
    jsbsim_property = "fcs/elevator-pos-rad"
    jsbsim_unit = "rad"                # rad | deg | norm
    jsbsim_deg_per_unit = 20.0         # norm only: the deflection (deg) a normalised position of 1 stands for

The allocator never reads these keys; without ``[jsbsim]`` no surface may carry them.
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, replace
from functools import cached_property
from pathlib import Path

import numpy as np

from .contract import MAX_SURFACES

DEFAULT_VEHICLE = Path(__file__).resolve().parent / "vehicles" / "x40a.toml"
SURFACE_GROUPS = ("wing", "tail", "body")  # the W, T, B columns of the paper's tables
JSBSIM_UNITS = ("rad", "deg", "norm")       # units of a JSBSim surface position property


class VehicleFileError(ValueError):
    """A vehicle file that cannot be used; the message names the key and the offending value."""


@dataclass(frozen=True)
class Surface:
    """One control surface with its second-order actuator (paper eq. 6)."""

    name: str
    group: str
    min_rad: float
    max_rad: float
    rate_max_rad_s: float
    preferred_rad: float
    zeta: float
    omega_n_rad_s: float
    cl_per_rad: float
    cm_per_rad: float
    cn_per_rad: float
    cm_quadratic_per_rad2: float
    jsbsim_property: str | None = None   # the JSBSim property this surface drives (vehicles with [jsbsim])
    jsbsim_unit: str | None = None       # its unit: rad | deg | norm
    jsbsim_per_rad: float = 1.0          # property units per radian of deflection


@dataclass(frozen=True)
class JSBSimModel:
    """The ``[jsbsim]`` section: which JSBSim aircraft flies as the truth, and its trim condition (SI)."""

    model: str
    altitude_m: float
    airspeed_m_s: float
    integration_step_s: float


def _surface_column(field: str) -> cached_property:
    """A cached (m,) array of one field of every surface, in the vehicle's order."""
    column = cached_property(lambda self: self._column(field))
    column.__doc__ = f"``{field}`` of every surface, (m,)"
    return column


@dataclass(frozen=True)
class Vehicle:
    """A validated vehicle: mass properties, geometry, nominal flight condition, aero, surfaces in order."""

    name: str
    description: str
    mass_kg: float
    inertia_kg_m2: np.ndarray  # (3, 3)
    span_m: float
    area_m2: float
    chord_m: float
    dynamic_pressure_pa: float
    speed_m_s: float
    alpha_rad: float
    aero: dict
    deflection_falloff_rad: float
    surfaces: tuple[Surface, ...]
    jsbsim: JSBSimModel | None = None

    @property
    def m(self) -> int:
        """Number of surfaces."""
        return len(self.surfaces)

    def _column(self, field: str) -> np.ndarray:
        column = np.array([getattr(s, field) for s in self.surfaces], dtype=float)
        column.flags.writeable = False  # cached: shared by every caller
        return column

    # per-surface columns (m,), read-only and cached
    lower_rad = _surface_column("min_rad")
    upper_rad = _surface_column("max_rad")
    rate_max_rad_s = _surface_column("rate_max_rad_s")
    preferred_rad = _surface_column("preferred_rad")
    zeta = _surface_column("zeta")
    omega_n_rad_s = _surface_column("omega_n_rad_s")

    def moment_derivatives(self, dynamic_pressure_pa: float | None = None) -> np.ndarray:
        """∂[L M N]/∂δ in N·m/rad, (3, m): q̄·S·[b·Cl_δ; c̄·Cm_δ; b·Cn_δ]."""
        qbar = self.dynamic_pressure_pa if dynamic_pressure_pa is None else dynamic_pressure_pa
        coeffs = np.vstack([self._column("cl_per_rad") * self.span_m,
                            self._column("cm_per_rad") * self.chord_m,
                            self._column("cn_per_rad") * self.span_m])
        return qbar * self.area_m2 * coeffs

    def effectiveness(self, dynamic_pressure_pa: float | None = None) -> np.ndarray:
        """Linear control effectiveness G = I⁻¹ ∂G_δ/∂δ in rad/s² per rad, (3, m) (paper eq. 1 and 3)."""
        return np.linalg.solve(self.inertia_kg_m2, self.moment_derivatives(dynamic_pressure_pa))

    def with_actuators(self, zeta: float, omega_n_rad_s: dict[str, float]) -> "Vehicle":
        """The same vehicle with every actuator's ζ and a natural frequency per group (the paper's tables)."""
        unknown = set(omega_n_rad_s) - set(SURFACE_GROUPS)
        if unknown:
            raise ValueError(f"unknown surface group(s) {sorted(unknown)}; expected {SURFACE_GROUPS}")
        surfaces = tuple(replace(s, zeta=float(zeta), omega_n_rad_s=float(omega_n_rad_s.get(s.group, s.omega_n_rad_s)))
                         for s in self.surfaces)
        return replace(self, surfaces=surfaces)


_SECTIONS = {
    "vehicle": {"name": str, "description": str},
    "mass": {"mass_kg": "positive", "ixx_kg_m2": "positive", "iyy_kg_m2": "positive", "izz_kg_m2": "positive",
             "ixz_kg_m2": "number"},
    "geometry": {"span_m": "positive", "area_m2": "positive", "chord_m": "positive"},
    "flight_condition": {"dynamic_pressure_pa": "positive", "speed_m_s": "positive", "alpha_deg": "number"},
    "aero": {k: "number" for k in ("cm_alpha", "cm_q", "cl_beta", "cl_p", "cl_r", "cn_beta", "cn_r", "cn_p",
                                   "cy_beta", "cl_alpha_lift")},
    "truth": {"deflection_falloff_deg": "positive"},
}
_SURFACE_KEYS = {"name": str, "group": str, "min_deg": "number", "max_deg": "number", "rate_max_deg_s": "positive",
                 "preferred_deg": "number", "zeta": "positive", "omega_n_rad_s": "positive", "cl_per_rad": "number",
                 "cm_per_rad": "number", "cn_per_rad": "number", "cm_quadratic_per_rad2": "number"}
_JSBSIM_KEYS = {"model": str, "altitude_m": "number", "airspeed_m_s": "positive", "integration_step_s": "positive"}
_JSBSIM_SURFACE_KEYS = {"jsbsim_property": str, "jsbsim_unit": str}
_JSBSIM_NORM_KEY = "jsbsim_deg_per_unit"


def _checked(table: dict, spec: dict, where: str) -> dict:
    """Refuse unknown and missing keys and values of the wrong kind, naming ``where.key`` and the value."""
    unknown = sorted(set(table) - set(spec))
    if unknown:
        raise VehicleFileError(f"{where}: unknown key(s) {unknown}; expected {sorted(spec)}")
    for key, kind in spec.items():
        if key not in table:
            raise VehicleFileError(f"{where}.{key}: missing")
        value = table[key]
        if kind is str:
            if not isinstance(value, str) or not value:
                raise VehicleFileError(f"{where}.{key} = {value!r}: expected a non-empty string")
            continue
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise VehicleFileError(f"{where}.{key} = {value!r}: expected a finite number")
        if kind == "positive" and value <= 0:
            raise VehicleFileError(f"{where}.{key} = {value!r}: must be > 0")
    return table


def _jsbsim_surface(table: dict, where: str, with_jsbsim: bool) -> dict:
    """The surface's JSBSim fields (``Surface`` keyword arguments); the keys are required with a [jsbsim]
    section and refused without one."""
    given = {k: table[k] for k in (*_JSBSIM_SURFACE_KEYS, _JSBSIM_NORM_KEY) if k in table}
    if not with_jsbsim:
        if given:
            raise VehicleFileError(f"{where}.{next(iter(given))} = {next(iter(given.values()))!r}: "
                                   "a JSBSim key without a [jsbsim] section")
        return {}
    spec = dict(_JSBSIM_SURFACE_KEYS)
    if given.get("jsbsim_unit") == "norm":
        spec[_JSBSIM_NORM_KEY] = "positive"
    elif _JSBSIM_NORM_KEY in given:
        raise VehicleFileError(f"{where}.{_JSBSIM_NORM_KEY} = {given[_JSBSIM_NORM_KEY]!r}: only for "
                               f'jsbsim_unit = "norm" (found {given.get("jsbsim_unit")!r})')
    t = _checked(given, spec, where)
    if t["jsbsim_unit"] not in JSBSIM_UNITS:
        raise VehicleFileError(f"{where}.jsbsim_unit = {t['jsbsim_unit']!r}: expected one of {JSBSIM_UNITS}")
    per_rad = {"rad": 1.0, "deg": math.degrees(1.0)}.get(t["jsbsim_unit"])
    if per_rad is None:
        per_rad = 1.0 / math.radians(t[_JSBSIM_NORM_KEY])
    return {"jsbsim_property": t["jsbsim_property"], "jsbsim_unit": t["jsbsim_unit"], "jsbsim_per_rad": per_rad}


def _surface(table: dict, where: str, with_jsbsim: bool = False) -> Surface:
    jsbsim = _jsbsim_surface(table, where, with_jsbsim)
    t = _checked({k: v for k, v in table.items() if k not in _JSBSIM_SURFACE_KEYS and k != _JSBSIM_NORM_KEY},
                 _SURFACE_KEYS, where)
    if t["group"] not in SURFACE_GROUPS:
        raise VehicleFileError(f"{where}.group = {t['group']!r}: expected one of {SURFACE_GROUPS}")
    if not t["min_deg"] < t["max_deg"]:
        raise VehicleFileError(f"{where}.min_deg = {t['min_deg']!r}: must be below max_deg = {t['max_deg']!r}")
    if not t["min_deg"] <= t["preferred_deg"] <= t["max_deg"]:
        raise VehicleFileError(f"{where}.preferred_deg = {t['preferred_deg']!r}: outside "
                               f"[{t['min_deg']}, {t['max_deg']}]")
    rad = math.radians
    return Surface(name=t["name"], group=t["group"], min_rad=rad(t["min_deg"]), max_rad=rad(t["max_deg"]),
                   rate_max_rad_s=rad(t["rate_max_deg_s"]), preferred_rad=rad(t["preferred_deg"]),
                   zeta=float(t["zeta"]), omega_n_rad_s=float(t["omega_n_rad_s"]),
                   cl_per_rad=float(t["cl_per_rad"]), cm_per_rad=float(t["cm_per_rad"]),
                   cn_per_rad=float(t["cn_per_rad"]), cm_quadratic_per_rad2=float(t["cm_quadratic_per_rad2"]),
                   **jsbsim)


def _jsbsim_model(data: dict, source: str) -> JSBSimModel | None:
    if "jsbsim" not in data:
        return None
    if not isinstance(data["jsbsim"], dict):
        raise VehicleFileError(f"{source}: jsbsim = {data['jsbsim']!r}: expected a table [jsbsim]")
    t = _checked(data["jsbsim"], _JSBSIM_KEYS, f"{source}: jsbsim")
    return JSBSimModel(model=t["model"], altitude_m=float(t["altitude_m"]), airspeed_m_s=float(t["airspeed_m_s"]),
                       integration_step_s=float(t["integration_step_s"]))


def parse_vehicle(data: dict, source: str = "<vehicle>") -> Vehicle:
    """Validate a parsed vehicle file and build a :class:`Vehicle` (degrees converted to radians)."""
    unknown = sorted(set(data) - set(_SECTIONS) - {"surface", "jsbsim"})
    if unknown:
        raise VehicleFileError(f"{source}: unknown section(s) {unknown}")
    sec = {}
    for name, spec in _SECTIONS.items():
        if not isinstance(data.get(name), dict):
            raise VehicleFileError(f"{source}: missing section [{name}]")
        sec[name] = _checked(data[name], spec, f"{source}: {name}")
    surfaces_raw = data.get("surface")
    if not isinstance(surfaces_raw, list) or not surfaces_raw:
        raise VehicleFileError(f"{source}: no [[surface]] entries")
    for i, entry in enumerate(surfaces_raw):
        if not isinstance(entry, dict):
            raise VehicleFileError(f"{source}: surface[{i}] = {entry!r}: expected a [[surface]] table")
    if len(surfaces_raw) > MAX_SURFACES:
        raise VehicleFileError(f"{source}: {len(surfaces_raw)} surfaces; at most {MAX_SURFACES} are supported")
    jsbsim = _jsbsim_model(data, source)
    surfaces = tuple(_surface(s, f"{source}: surface[{i}]", jsbsim is not None) for i, s in enumerate(surfaces_raw))
    names = [s.name for s in surfaces]
    if len(set(names)) != len(names):
        raise VehicleFileError(f"{source}: surface names repeat: {names}")
    props = [s.jsbsim_property for s in surfaces if s.jsbsim_property is not None]
    if len(set(props)) != len(props):
        raise VehicleFileError(f"{source}: surface jsbsim_property repeats: {props}")
    m = sec["mass"]
    inertia = np.array([[m["ixx_kg_m2"], 0.0, -m["ixz_kg_m2"]],
                        [0.0, m["iyy_kg_m2"], 0.0],
                        [-m["ixz_kg_m2"], 0.0, m["izz_kg_m2"]]], dtype=float)
    if np.any(np.linalg.eigvalsh(inertia) <= 0):
        raise VehicleFileError(f"{source}: mass.ixz_kg_m2 = {m['ixz_kg_m2']!r}: inertia not positive definite")
    fc, geo = sec["flight_condition"], sec["geometry"]
    return Vehicle(name=sec["vehicle"]["name"], description=sec["vehicle"]["description"], mass_kg=float(m["mass_kg"]),
                   inertia_kg_m2=inertia, span_m=float(geo["span_m"]), area_m2=float(geo["area_m2"]),
                   chord_m=float(geo["chord_m"]), dynamic_pressure_pa=float(fc["dynamic_pressure_pa"]),
                   speed_m_s=float(fc["speed_m_s"]), alpha_rad=math.radians(fc["alpha_deg"]),
                   aero={k: float(v) for k, v in sec["aero"].items()},
                   deflection_falloff_rad=math.radians(sec["truth"]["deflection_falloff_deg"]), surfaces=surfaces,
                   jsbsim=jsbsim)


def load_vehicle(path: str | Path = DEFAULT_VEHICLE) -> Vehicle:
    """Read and validate a vehicle TOML file; raise :class:`VehicleFileError` with the key and value at fault."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise VehicleFileError(f"{path}: no such vehicle file") from None
    except OSError as err:
        raise VehicleFileError(f"{path}: cannot be read: {err.strerror or err}") from None
    except UnicodeDecodeError as err:
        raise VehicleFileError(f"{path}: not UTF-8 text (byte {err.start}): TOML files are UTF-8") from None
    except tomllib.TOMLDecodeError as err:
        raise VehicleFileError(f"{path}: not valid TOML: {err}") from None
    return parse_vehicle(data, str(path))
