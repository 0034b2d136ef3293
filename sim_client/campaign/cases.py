"""The cases of a campaign: expansion of a :class:`~.spec.CampaignSpec`, canonical parameters, stable ids (pure).

A :class:`Case` is everything one flight needs besides the allocator: the vehicle (name and a digest of its file),
the duration, the truth's actuators, the failure, the errors of what the allocator is told, and a seed. It is
reproducible from these alone, and its id is the first 16 hex digits of the SHA-256 of their canonical JSON
(sorted keys, no spaces, floats as Python writes them), so a case keeps its id across runs, machines and edits of
the campaign file that leave it in the plan; ``--resume`` relies on that.

Expansion: every combination of the ``[grid]`` lists, crossed with ``samples`` random draws (sample outer, grid
point inner). Sample j draws each random axis from its own stream, ``numpy.random.default_rng([seed, j, a])``
with a the axis's index in :data:`~.spec.AXES`, so adding an axis or a sample leaves the other draws as they were
(common random numbers across campaign edits, and across the grid points of one sample). A drawn float is rounded
to :data:`DRAW_DECIMALS` decimals, so a case's parameters can be typed back. The case seed is the campaign seed
for a grid-only campaign (every grid point then sees the same effectiveness-error direction, and a grid over the
spread scales it), and for sample j the first word of ``SeedSequence([seed, j])``.

Canonical form: a healthy case (``failure_surface = "none"``) has no kind, time, lock position or loss fraction;
a lock position belongs to ``locked`` only (None = in place) and is clipped to the surface's limits; a loss
fraction belongs to ``loss`` only. Combinations that differ only in what the canonical form drops are one case.
"""
from __future__ import annotations

import hashlib
import itertools
import json
import math
from dataclasses import asdict, dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from mpca.schemas.vehicle import Surface, Vehicle
from mpca.sim_client.scenarios import Scenario, ScenarioFileError, parse_scenario

from .spec import AXES, IN_PLACE, NO_FAILURE, CampaignFileError, CampaignSpec, Choice, Uniform

__all__ = ["Case", "DRAW_DECIMALS", "expand", "vehicle_digest", "vehicle_defaults", "truth_scenario",
           "model_vehicle", "column_factors"]

DRAW_DECIMALS = 4       # random draws are rounded so that a case's parameters can be read and typed back
ID_HEX_DIGITS = 16      # 64 bits of SHA-256: no collision in any campaign a machine can fly


@dataclass(frozen=True)
class Case:
    """One closed-loop case of a campaign (the axes of :data:`~.spec.AXES`, canonical; units in the names)."""

    vehicle: str
    vehicle_digest: str
    duration_s: float
    seed: int
    zeta: float
    omega_n_wing_rad_s: float
    omega_n_tail_rad_s: float
    omega_n_body_rad_s: float
    failure_surface: str
    failure_kind: str | None
    failure_time_s: float | None
    lock_position_deg: float | None
    loss_fraction: float | None
    effectiveness_error: float
    model_zeta_error: float
    model_omega_n_error: float
    delay_steps: int

    def params(self) -> dict:
        """The parameters as a plain dict (the case is ``Case(**params)``)."""
        return asdict(self)

    def canonical_json(self) -> str:
        return json.dumps(self.params(), sort_keys=True, separators=(",", ":"))

    @cached_property
    def case_id(self) -> str:
        """Stable id: the first 16 hex digits of SHA-256 of :meth:`canonical_json`."""
        return hashlib.sha256(self.canonical_json().encode()).hexdigest()[:ID_HEX_DIGITS]


def vehicle_digest(path: str | Path) -> str:
    """The first 12 hex digits of SHA-256 of the vehicle file: a case on an edited vehicle is another case."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:12]


def vehicle_defaults(vehicle: Vehicle) -> dict:
    """The actuator axes' defaults: the vehicle file's ζ (first surface) and each group's first ωn."""
    first = {}
    for s in vehicle.surfaces:
        first.setdefault(s.group, s.omega_n_rad_s)
    fallback = vehicle.surfaces[0].omega_n_rad_s
    return {"zeta": vehicle.surfaces[0].zeta,
            **{f"omega_n_{g}_rad_s": first.get(g, fallback) for g in ("wing", "tail", "body")}}


def _limits_deg(surface: Surface) -> tuple[float, float]:
    # rounded so that radians(degrees) comes back to the file's limit exactly (the scenario check is exact)
    return round(math.degrees(surface.min_rad), 9), round(math.degrees(surface.max_rad), 9)


def _failure_fields(values: dict, vehicle: Vehicle) -> dict:
    """The canonical failure fields of one combination of axis values."""
    surface = values["failure_surface"]
    none = {"failure_kind": None, "failure_time_s": None, "lock_position_deg": None, "loss_fraction": None}
    if surface == NO_FAILURE:
        return none
    kind = values["failure_kind"]
    fields = none | {"failure_kind": kind, "failure_time_s": values["failure_time_s"]}
    if kind == "locked" and values["lock_position_deg"] != IN_PLACE:
        low, high = _limits_deg(next(s for s in vehicle.surfaces if s.name == surface))
        fields["lock_position_deg"] = min(max(values["lock_position_deg"], low), high)
    if kind == "loss":
        if values.get("loss_fraction") is None:
            raise CampaignFileError("loss_fraction: missing: give it in [grid] or [random] when failure_kind "
                                    "can be \"loss\"")
        fields["loss_fraction"] = values["loss_fraction"]
    return fields


def make_case(values: dict, vehicle: Vehicle, digest: str, duration_s: float, seed: int) -> Case:
    """The canonical case for one combination of axis values (missing axes take their defaults)."""
    full = {axis: spec.default for axis, spec in AXES.items()} | vehicle_defaults(vehicle) | values
    return Case(vehicle=vehicle.name, vehicle_digest=digest, duration_s=duration_s, seed=seed,
                zeta=full["zeta"], omega_n_wing_rad_s=full["omega_n_wing_rad_s"],
                omega_n_tail_rad_s=full["omega_n_tail_rad_s"], omega_n_body_rad_s=full["omega_n_body_rad_s"],
                failure_surface=full["failure_surface"], **_failure_fields(full, vehicle),
                effectiveness_error=full["effectiveness_error"], model_zeta_error=full["model_zeta_error"],
                model_omega_n_error=full["model_omega_n_error"], delay_steps=full["delay_steps"])


def _draw(spec: CampaignSpec, sample: int) -> tuple[int, dict]:
    """(case seed, random axis values) of sample ``sample``."""
    values = {}
    for axis, dist in spec.random.items():
        rng = np.random.default_rng([spec.seed, sample, list(AXES).index(axis)])
        if isinstance(dist, Choice):
            values[axis] = dist.values[int(rng.integers(len(dist.values)))]
        elif AXES[axis].kind == "int":
            values[axis] = int(rng.integers(dist.low, dist.high + 1))
        else:
            drawn = round(float(rng.uniform(dist.low, dist.high)), DRAW_DECIMALS)
            values[axis] = min(max(drawn, dist.low), dist.high)
    return int(np.random.SeedSequence([spec.seed, sample]).generate_state(1)[0]), values


def _check_against_vehicle(spec: CampaignSpec, vehicle: Vehicle) -> None:
    """Surface names and failure times of the file, checked where the vehicle and the duration are known."""
    names = [s.name for s in vehicle.surfaces]
    for table, axes in (("grid", spec.grid), ("random", spec.random)):
        for axis in ("failure_surface", "failure_time_s"):
            given = axes.get(axis)
            values = given if isinstance(given, tuple) else getattr(given, "values", ())
            if isinstance(given, Uniform):
                values = (given.high,)
            for value in values:
                if axis == "failure_surface" and value not in (NO_FAILURE, *names):
                    raise CampaignFileError(f"{spec.source}: {table}.{axis} = {value!r}: not a surface of "
                                            f"{vehicle.name}; known: {[NO_FAILURE, *names]}")
                if axis == "failure_time_s" and value > spec.duration_s:
                    raise CampaignFileError(f"{spec.source}: {table}.{axis} = {value!r}: after the end of the "
                                            f"flight (campaign.duration_s = {spec.duration_s:g})")


def expand(spec: CampaignSpec, vehicle: Vehicle, digest: str) -> list[Case]:
    """Every case of the campaign, in order (sample outer, grid point inner), duplicates dropped.

    Raises CampaignFileError naming the key and value when a combination cannot be flown on ``vehicle``.
    """
    _check_against_vehicle(spec, vehicle)
    draws = [_draw(spec, j) for j in range(spec.samples)] if spec.samples else [(spec.seed, {})]
    points = [dict(zip(spec.grid, combo)) for combo in itertools.product(*spec.grid.values())]
    cases: dict[str, Case] = {}
    for seed, drawn in draws:
        for point in points:
            try:
                case = make_case(point | drawn, vehicle, digest, spec.duration_s, seed)
                truth_scenario(case, vehicle)
            except (CampaignFileError, ScenarioFileError) as err:
                raise CampaignFileError(f"{spec.source}: the case {point | drawn} cannot be flown: {err}") from None
            cases.setdefault(case.case_id, case)
    return list(cases.values())


def truth_scenario(case: Case, vehicle: Vehicle) -> Scenario:
    """The flown (truth) scenario of a case, checked as a scenario file is (its id is the case id)."""
    failures = []
    if case.failure_surface != NO_FAILURE:
        failure = {"surface": case.failure_surface, "kind": case.failure_kind, "time_s": case.failure_time_s}
        if case.lock_position_deg is not None:
            failure["position_deg"] = case.lock_position_deg
        if case.loss_fraction is not None:
            failure["loss_fraction"] = case.loss_fraction
        failures.append(failure)
    data = {"scenario": {"id": case.case_id, "duration_s": case.duration_s},
            "actuators": {"zeta": case.zeta, "omega_n_wing_rad_s": case.omega_n_wing_rad_s,
                          "omega_n_tail_rad_s": case.omega_n_tail_rad_s,
                          "omega_n_body_rad_s": case.omega_n_body_rad_s},
            "failure": failures}
    return parse_scenario(data, source=f"case {case.case_id}", vehicle=vehicle)


def model_vehicle(case: Case, vehicle: Vehicle) -> Vehicle:
    """The vehicle the allocator is built from: the truth's actuators with the model errors applied.

    With no model error it is exactly ``scenario_vehicle(truth_scenario(case))``: no product by 1.0 is formed.
    """
    def modelled(value: float, error: float) -> float:
        return value * (1.0 + error) if error else value

    omega = {g: modelled(getattr(case, f"omega_n_{g}_rad_s"), case.model_omega_n_error)
             for g in ("wing", "tail", "body")}
    return vehicle.with_actuators(modelled(case.zeta, case.model_zeta_error), omega)


def column_factors(case: Case, m: int) -> np.ndarray:
    """The factor 1 + s·u_j of each column of G the allocator is told (m,): u_j uniform on [−1, 1] drawn from
    ``default_rng(case.seed)``, s the case's effectiveness_error. Ones when s = 0."""
    if not case.effectiveness_error:
        return np.ones(m)
    return 1.0 + case.effectiveness_error * np.random.default_rng(case.seed).uniform(-1.0, 1.0, m)
