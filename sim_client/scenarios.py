"""Test scenarios: the paper's Tables 1 and 2 (docs/design.md §3), custom scenario files, and the paper's own numbers.

Built-in ids: ``T1-1`` … ``T1-6`` (Table 1, nominal) and ``T2-1`` … ``T2-8`` (Table 2, failures), each with one ζ
for every actuator and a natural frequency per group (W = wing flaps, T = tails, B = body flap and speed brake).
T2-1..4: right flap (surface 0) locked at 0 deg; T2-5..8: right tail (surface 2) locked at −1.5 deg (the table's
reading, docs/design.md §3).

Failure time: the paper does not give one; it models the lock by shrinking the surface's limits for the run, so
the table scenarios fail at t = 0 and the run starts trimmed with the failed surface already at its lock position
(see ``mpca.sim_client.loop``). A custom file can fail any surface at any time ("the right tail locks mid-flight").

Custom scenario file (TOML; unknown keys are refused, errors name the key and the value)::

    [scenario]
    id = "tail-lock-demo"          # optional (default: the file's stem)
    description = "..."            # optional
    duration_s = 50.0              # optional (default 50)
    base = "T1-1"                  # optional: take ζ and ωn from a built-in scenario

    [actuators]                    # required without base; with base, any key given overrides it
    zeta = 0.7
    omega_n_wing_rad_s = 20.0
    omega_n_tail_rad_s = 12.0
    omega_n_body_rad_s = 10.0

    [[failure]]                    # any number, at most one per surface
    surface = "right_tail"         # a surface name of the vehicle, or its 0-based index
    kind = "locked"                # locked | loss | floating
    time_s = 20.0                  # 0 ≤ time_s ≤ duration_s
    position_deg = -1.5            # locked only; omitted: the surface locks where it is at time_s
    loss_fraction = 0.5            # loss only, required: 0 < loss_fraction ≤ 1
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

from mpca.schemas.contract import Failure, FailureKind
from mpca.schemas.vehicle import Vehicle, load_vehicle

LOCK_IN_PLACE = math.nan  # Failure.position_rad for a LOCKED surface that stays where it is at the failure time


class ScenarioFileError(ValueError):
    """A scenario file that cannot be used; the message names the key and the offending value."""


@dataclass(frozen=True)
class Scenario:
    """One closed-loop case: actuator ζ, ωn per group (rad/s), failures as (time_s, Failure), duration."""

    id: str
    zeta: float
    omega_n_wing: float
    omega_n_tail: float
    omega_n_body: float
    failures: tuple[tuple[float, Failure], ...] = ()
    duration_s: float = 50.0
    description: str = ""

    @property
    def omega_n(self) -> dict[str, float]:
        """ωn per surface group, as ``Vehicle.with_actuators`` takes it."""
        return {"wing": self.omega_n_wing, "tail": self.omega_n_tail, "body": self.omega_n_body}


def scenario_vehicle(scenario: Scenario, base_vehicle: Vehicle | None = None) -> Vehicle:
    """The vehicle a scenario runs: ``base_vehicle`` (default: the default vehicle file) with its actuators.

    Build the allocator from this same vehicle. Idempotent: applying it to its own result changes nothing.
    """
    base = load_vehicle() if base_vehicle is None else base_vehicle
    return base.with_actuators(scenario.zeta, scenario.omega_n)


_ACT = {  # (ζ; ωn W, T, B), paper Tables 1 and 2
    "a": (0.7, 20.0, 12.0, 10.0),
    "b": (0.7, 12.0, 8.0, 5.0),
    "c": (0.7, 10.0, 8.0, 5.0),
    "d": (0.5, 20.0, 12.0, 10.0),
    "e": (0.5, 12.0, 8.0, 5.0),
    "f": (0.5, 10.0, 8.0, 5.0),
}
_FLAP_LOCK = Failure(surface=0, kind=FailureKind.LOCKED, position_rad=0.0)
_TAIL_LOCK = Failure(surface=2, kind=FailureKind.LOCKED, position_rad=math.radians(-1.5))


def _make(sid: str, act: str, failure: Failure | None, text: str) -> Scenario:
    z, w, t, b = _ACT[act]
    fails = () if failure is None else ((0.0, failure),)
    desc = f"paper {text}: zeta {z}, omega_n W {w:g} T {t:g} B {b:g} rad/s"
    if failure is not None:
        desc += (", right flap locked at 0 deg from t = 0" if failure.surface == 0
                 else ", right tail locked at -1.5 deg from t = 0")
    return Scenario(id=sid, zeta=z, omega_n_wing=w, omega_n_tail=t, omega_n_body=b, failures=fails, description=desc)


SCENARIOS: dict[str, Scenario] = {
    s.id: s for s in (
        *(_make(f"T1-{i + 1}", a, None, f"Table 1 case {i + 1}") for i, a in enumerate("abcdef")),
        *(_make(f"T2-{i + 1}", a, _FLAP_LOCK, f"Table 2 case {i + 1}") for i, a in enumerate("abde")),
        *(_make(f"T2-{i + 5}", a, _TAIL_LOCK, f"Table 2 case {i + 5}") for i, a in enumerate("abde")),
    )
}
SCENARIO_IDS: tuple[str, ...] = tuple(SCENARIOS)


def get_scenario(scenario_id: str) -> Scenario:
    """A built-in scenario by id (``T1-1`` … ``T2-8``); KeyError naming the known ids otherwise."""
    try:
        return SCENARIOS[scenario_id]
    except KeyError:
        raise KeyError(f"unknown scenario {scenario_id!r}; known: {', '.join(SCENARIO_IDS)}") from None


# ---- the paper's own numbers (Tables 1 and 2), for the comparison table -------------------------------------------
@dataclass(frozen=True)
class PaperResult:
    """Pitch-rate max error and MSE as printed in the paper (units not stated there; compare ratios only).

    ``None`` with ``moic_unstable`` for Table 2 case 4 (printed "unstable"). Note: in the paper √MSE exceeds the
    max error in every row, so its "MSE" cannot be a plain mean of squared errors of the same signal: use the
    MOIC/MPCA ratios (docs/design.md §3), not the values.
    """

    mpca_max_error: float
    moic_max_error: float | None
    mpca_mse: float
    moic_mse: float | None
    moic_unstable: bool = False


PAPER_RESULTS: dict[str, PaperResult] = {
    "T1-1": PaperResult(1.81e-2, 6.26e-2, 3.07e-3, 1.32e-2),
    "T1-2": PaperResult(2.51e-2, 7.46e-2, 5.03e-3, 1.53e-2),
    "T1-3": PaperResult(3.14e-2, 7.46e-2, 5.63e-3, 2.53e-2),
    "T1-4": PaperResult(1.80e-2, 5.64e-2, 3.20e-3, 1.22e-2),
    "T1-5": PaperResult(3.43e-2, 7.44e-2, 5.66e-3, 2.47e-2),
    "T1-6": PaperResult(3.52e-2, 7.99e-2, 5.70e-3, 2.92e-2),
    "T2-1": PaperResult(2.09e-2, 6.26e-2, 3.8e-3, 1.32e-2),
    "T2-2": PaperResult(2.96e-2, 7.46e-2, 6.40e-3, 1.53e-2),
    "T2-3": PaperResult(2.10e-2, 5.64e-2, 3.90e-3, 1.22e-2),
    "T2-4": PaperResult(5.36e-2, None, 7.60e-3, None, moic_unstable=True),
    "T2-5": PaperResult(2.31e-2, 6.72e-2, 5.5e-3, 1.58e-2),
    "T2-6": PaperResult(4.18e-2, 4.07e-1, 1.23e-2, 1.12e-1),
    "T2-7": PaperResult(2.27e-2, 6.16e-1, 5.4e-3, 1.80e-1),
    "T2-8": PaperResult(6.08e-2, 2.53, 1.50e-2, 7.07e-1),
}


# ---- custom scenario files -----------------------------------------------------------------------------------------
_SCENARIO_KEYS = {"id", "description", "duration_s", "base"}
_ACTUATOR_KEYS = ("zeta", "omega_n_wing_rad_s", "omega_n_tail_rad_s", "omega_n_body_rad_s")
_FAILURE_KEYS = {"surface", "kind", "time_s", "position_deg", "loss_fraction"}
_KINDS = {"locked": FailureKind.LOCKED, "loss": FailureKind.LOSS, "floating": FailureKind.FLOATING}


def _number(table: dict, key: str, where: str, positive: bool = False) -> float:
    value = table[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ScenarioFileError(f"{where}.{key} = {value!r}: expected a finite number")
    if positive and value <= 0:
        raise ScenarioFileError(f"{where}.{key} = {value!r}: must be > 0")
    return float(value)


def _refuse_unknown(table: dict, allowed, where: str) -> None:
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise ScenarioFileError(f"{where}: unknown key(s) {unknown}; expected {sorted(allowed)}")


def _failure(table: dict, where: str, vehicle: Vehicle, duration: float) -> tuple[float, Failure]:
    if not isinstance(table, dict):
        raise ScenarioFileError(f"{where} = {table!r}: expected a table ([[failure]])")
    _refuse_unknown(table, _FAILURE_KEYS, where)
    for key in ("surface", "kind", "time_s"):
        if key not in table:
            raise ScenarioFileError(f"{where}.{key}: missing")
    names = [s.name for s in vehicle.surfaces]
    surface = table["surface"]
    if isinstance(surface, str):
        if surface not in names:
            raise ScenarioFileError(f"{where}.surface = {surface!r}: not a surface of {vehicle.name}; known: {names}")
        index = names.index(surface)
    elif isinstance(surface, int) and not isinstance(surface, bool):
        if not 0 <= surface < vehicle.m:
            raise ScenarioFileError(f"{where}.surface = {surface!r}: index outside 0..{vehicle.m - 1}")
        index = surface
    else:
        raise ScenarioFileError(f"{where}.surface = {surface!r}: expected a surface name or a 0-based index")
    kind_name = table["kind"]
    if kind_name not in _KINDS:
        raise ScenarioFileError(f"{where}.kind = {kind_name!r}: expected one of {sorted(_KINDS)}")
    kind = _KINDS[kind_name]
    time_s = _number(table, "time_s", where)
    if not 0.0 <= time_s <= duration:
        raise ScenarioFileError(f"{where}.time_s = {table['time_s']!r}: outside [0, duration_s = {duration:g}]")
    if "position_deg" in table and kind != FailureKind.LOCKED:
        raise ScenarioFileError(f"{where}.position_deg = {table['position_deg']!r}: only for kind = \"locked\"")
    if "loss_fraction" in table and kind != FailureKind.LOSS:
        raise ScenarioFileError(f"{where}.loss_fraction = {table['loss_fraction']!r}: only for kind = \"loss\"")
    position, loss = 0.0, 0.0
    if kind == FailureKind.LOCKED:
        position = LOCK_IN_PLACE
        if "position_deg" in table:
            deg = _number(table, "position_deg", where)
            s = vehicle.surfaces[index]
            if not s.min_rad <= math.radians(deg) <= s.max_rad:
                raise ScenarioFileError(f"{where}.position_deg = {table['position_deg']!r}: outside {s.name}'s "
                                        f"limits [{math.degrees(s.min_rad):g}, {math.degrees(s.max_rad):g}] deg")
            position = math.radians(deg)
    if kind == FailureKind.LOSS:
        if "loss_fraction" not in table:
            raise ScenarioFileError(f"{where}.loss_fraction: missing (required for kind = \"loss\")")
        loss = _number(table, "loss_fraction", where)
        if not 0.0 < loss <= 1.0:
            raise ScenarioFileError(f"{where}.loss_fraction = {table['loss_fraction']!r}: expected 0 < f ≤ 1")
    return time_s, Failure(surface=index, kind=kind, position_rad=position, loss_fraction=loss)


def parse_scenario(data: dict, source: str = "<scenario>", default_id: str = "custom",
                   vehicle: Vehicle | None = None) -> Scenario:
    """Validate a parsed scenario table (layout in the module docstring) and build a :class:`Scenario`."""
    vehicle = load_vehicle() if vehicle is None else vehicle
    _refuse_unknown(data, {"scenario", "actuators", "failure"}, source)
    head = data.get("scenario", {})
    if not isinstance(head, dict):
        raise ScenarioFileError(f"{source}: scenario = {head!r}: expected a table [scenario]")
    _refuse_unknown(head, _SCENARIO_KEYS, f"{source}: scenario")
    for key in ("id", "description", "base"):
        if key in head and (not isinstance(head[key], str) or (key != "description" and not head[key])):
            raise ScenarioFileError(f"{source}: scenario.{key} = {head[key]!r}: expected a non-empty string")
    duration = _number(head, "duration_s", f"{source}: scenario", positive=True) if "duration_s" in head else 50.0
    values: dict[str, float] = {}
    if "base" in head:
        if head["base"] not in SCENARIOS:
            raise ScenarioFileError(f"{source}: scenario.base = {head['base']!r}: not a built-in scenario; "
                                    f"known: {', '.join(SCENARIO_IDS)}")
        b = SCENARIOS[head["base"]]
        values = dict(zip(_ACTUATOR_KEYS, (b.zeta, b.omega_n_wing, b.omega_n_tail, b.omega_n_body)))
    act = data.get("actuators", {})
    if not isinstance(act, dict):
        raise ScenarioFileError(f"{source}: actuators = {act!r}: expected a table [actuators]")
    _refuse_unknown(act, _ACTUATOR_KEYS, f"{source}: actuators")
    for key in _ACTUATOR_KEYS:
        if key in act:
            values[key] = _number(act, key, f"{source}: actuators", positive=True)
        elif key not in values:
            raise ScenarioFileError(f"{source}: actuators.{key}: missing (give it, or scenario.base)")
    raw = data.get("failure", [])
    if not isinstance(raw, list):
        raise ScenarioFileError(f"{source}: failure = {raw!r}: expected an array of tables [[failure]]")
    failures = tuple(_failure(t, f"{source}: failure[{i}]", vehicle, duration) for i, t in enumerate(raw))
    surfaces = [f.surface for _, f in failures]
    if len(set(surfaces)) != len(surfaces):
        raise ScenarioFileError(f"{source}: failure.surface repeats: {surfaces}; at most one failure per surface")
    return Scenario(id=head.get("id", default_id), zeta=values["zeta"], omega_n_wing=values["omega_n_wing_rad_s"],
                    omega_n_tail=values["omega_n_tail_rad_s"], omega_n_body=values["omega_n_body_rad_s"],
                    failures=tuple(sorted(failures, key=lambda tf: tf[0])), duration_s=duration,
                    description=head.get("description", ""))


def load_scenario_file(path: str | Path, vehicle: Vehicle | None = None) -> Scenario:
    """Read and validate a custom scenario TOML file; raise :class:`ScenarioFileError` naming key and value.

    Surface names and lock positions are checked against ``vehicle`` (default: the default vehicle file).
    """
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ScenarioFileError(f"{path}: no such scenario file") from None
    except tomllib.TOMLDecodeError as err:
        raise ScenarioFileError(f"{path}: not valid TOML: {err}") from None
    return parse_scenario(data, str(path), default_id=path.stem, vehicle=vehicle)
