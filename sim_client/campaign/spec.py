"""Campaign files (``schemas/campaigns/*.toml``): read and validate them into a :class:`CampaignSpec`.

Checked like scenario files: unknown keys are refused, and every error names the key and the value. Layout::

    [campaign]
    name = "tail-locks"              # optional (default: the file's stem): names the rows and the output folder
    description = "..."              # optional
    vehicle = "../vehicles/x40a.toml"  # optional, relative to this file (default: the default vehicle file)
    allocators = ["mpca", "moic"]    # required: in-process methods (mpca, moic, pinv, wls), each flies every case
    duration_s = 20.0                # optional (default 50)
    seed = 1                         # optional (default 0): the seed of the random samples

    [grid]                           # optional: a list per axis; every combination is a case
    failure_surface = ["right_tail", "left_flap"]
    lock_position_deg = [-6.0, 0.0, 6.0]

    [random]                         # optional: `samples` draws, each crossed with every grid point
    samples = 100
    zeta = { min = 0.4, max = 0.9 }  # uniform on [min, max] (integers on min..max for delay_steps)
    failure_kind = ["locked", "loss", "floating"]   # a list: one of them, each equally likely (repeat to weight)

The axes (:data:`AXES`; an axis given nowhere takes its default, a one-value list fixes it):

=====================  ==========================================================================  =============
axis                   meaning                                                                     default
=====================  ==========================================================================  =============
zeta                   ζ of every actuator of the flown (truth) vehicle                             vehicle file
omega_n_wing_rad_s     ωn of the wing flaps (likewise ``_tail_``, ``_body_``), rad/s, truth         vehicle file
failure_surface        a surface name of the vehicle, or ``"none"``                                 ``"none"``
failure_kind           ``locked`` | ``loss`` | ``floating``                                        ``locked``
failure_time_s         when the surface fails (0: from the start, trimmed, as the paper's tables)   0
lock_position_deg      locked: where, deg (clipped to the surface's limits), or ``"in_place"``       ``in_place``
loss_fraction          loss: the share of effectiveness lost, 0 < f ≤ 1                            required
effectiveness_error    relative spread s of the G the allocator is told: column j scaled by        0
                       1 + s·u_j, u_j uniform on [−1, 1] from the case's seed (0 ≤ s ≤ 1)
model_zeta_error       the allocator's actuator model: ζ_model = ζ·(1 + e) (e > −1)                 0
model_omega_n_error    ωn_model = ωn·(1 + e) for every group (e > −1)                               0
delay_steps            transport delay of the command, in steps of T_s (≥ 0)                        0
=====================  ==========================================================================  =============

How a case is built from these (and why) is in :mod:`mpca.sim_client.campaign.cases` and
:mod:`mpca.sim_client.campaign.perturb`.
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

from mpca.schemas.vehicle import DEFAULT_VEHICLE
from mpca.service.allocator import METHOD_LABELS

__all__ = ["CampaignFileError", "Axis", "AXES", "Uniform", "Choice", "CampaignSpec", "parse_campaign",
           "load_campaign_file", "IN_PLACE", "NO_FAILURE", "FAILURE_KINDS"]

IN_PLACE = "in_place"     # lock_position_deg: the surface locks where it is at the failure time
NO_FAILURE = "none"       # failure_surface: the case flies healthy
FAILURE_KINDS = ("locked", "loss", "floating")
DEFAULT_DURATION_S = 50.0


class CampaignFileError(ValueError):
    """A campaign file that cannot be used; the message names the key and the offending value."""


@dataclass(frozen=True)
class Axis:
    """One dispersion axis: its value type, the check of one value, and its default.

    ``kind``: ``float``, ``int`` or ``str``. ``low``/``high``: the open (``low_open``) or closed bounds of a number.
    ``words``: the strings a ``str`` axis takes (None: any surface name, checked against the vehicle), or the one
    word a number axis also accepts (``in_place``). ``default`` None: the vehicle's own value, or required.
    """

    kind: str
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    words: tuple[str, ...] | None = ()
    default: object = None

    def check(self, value, where: str):
        """The value normalised (an int of a float axis becomes a float), or CampaignFileError naming it."""
        if isinstance(value, str):
            if self.words is None or value in self.words:
                return value
            expected = (f"one of {list(self.words)}" if self.kind == "str"
                        else f"a number or {self.words[0]!r}" if self.words else "a number")
            raise CampaignFileError(f"{where} = {value!r}: expected {expected}")
        if self.kind == "str" or isinstance(value, bool) or not isinstance(value, (int, float)):
            raise CampaignFileError(f"{where} = {value!r}: expected {'a string' if self.kind == 'str' else 'a number'}")
        if self.kind == "int" and not isinstance(value, int):
            raise CampaignFileError(f"{where} = {value!r}: expected an integer")
        if not math.isfinite(value):
            raise CampaignFileError(f"{where} = {value!r}: expected a finite number")
        low_bad = self.low is not None and (value <= self.low if self.low_open else value < self.low)
        if low_bad or (self.high is not None and value > self.high):
            low = "" if self.low is None else f"{'>' if self.low_open else '≥'} {self.low:g}"
            high = "" if self.high is None else f"≤ {self.high:g}"
            raise CampaignFileError(f"{where} = {value!r}: must be {' and '.join(s for s in (low, high) if s)}")
        return int(value) if self.kind == "int" else float(value)


AXES: dict[str, Axis] = {
    "zeta": Axis("float", 0.0, low_open=True),
    "omega_n_wing_rad_s": Axis("float", 0.0, low_open=True),
    "omega_n_tail_rad_s": Axis("float", 0.0, low_open=True),
    "omega_n_body_rad_s": Axis("float", 0.0, low_open=True),
    "failure_surface": Axis("str", words=None, default=NO_FAILURE),
    "failure_kind": Axis("str", words=FAILURE_KINDS, default="locked"),
    "failure_time_s": Axis("float", 0.0, default=0.0),
    "lock_position_deg": Axis("float", words=(IN_PLACE,), default=IN_PLACE),
    "loss_fraction": Axis("float", 0.0, 1.0, low_open=True),
    "effectiveness_error": Axis("float", 0.0, 1.0, default=0.0),
    "model_zeta_error": Axis("float", -1.0, low_open=True, default=0.0),
    "model_omega_n_error": Axis("float", -1.0, low_open=True, default=0.0),
    "delay_steps": Axis("int", 0, default=0),
}


@dataclass(frozen=True)
class Uniform:
    """A random axis drawn uniformly on [low, high] (integers low..high on an ``int`` axis)."""

    low: float
    high: float


@dataclass(frozen=True)
class Choice:
    """A random axis drawn from ``values``, each equally likely."""

    values: tuple


@dataclass(frozen=True)
class CampaignSpec:
    """A validated campaign file. ``grid`` and ``random`` map axis names to values, in the file's order."""

    name: str
    description: str
    vehicle_path: Path
    allocators: tuple[str, ...]
    duration_s: float
    seed: int
    grid: dict[str, tuple]
    samples: int
    random: dict[str, Uniform | Choice]
    source: str = "<campaign>"


def _refuse_unknown(table: dict, allowed, where: str) -> None:
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise CampaignFileError(f"{where}: unknown key(s) {unknown}; expected {sorted(allowed)}")


def _table(data: dict, key: str, where: str) -> dict:
    value = data.get(key, {})
    if not isinstance(value, dict):
        raise CampaignFileError(f"{where}.{key} = {value!r}: expected a table [{key}]")
    return value


def _grid(table: dict, where: str) -> dict[str, tuple]:
    _refuse_unknown(table, AXES, where)
    grid = {}
    for axis, values in table.items():
        if not isinstance(values, list) or not values:
            raise CampaignFileError(f"{where}.{axis} = {values!r}: expected a non-empty list of values")
        grid[axis] = tuple(AXES[axis].check(v, f"{where}.{axis}[{i}]") for i, v in enumerate(values))
    return grid


def _distribution(axis: str, value, where: str) -> Uniform | Choice:
    spec = AXES[axis]
    if isinstance(value, list):
        if not value:
            raise CampaignFileError(f"{where} = []: expected a non-empty list of values")
        return Choice(tuple(spec.check(v, f"{where}[{i}]") for i, v in enumerate(value)))
    if not isinstance(value, dict) or spec.kind == "str":
        expected = "a list of values" if spec.kind == "str" else "{ min = ..., max = ... } or a list of values"
        raise CampaignFileError(f"{where} = {value!r}: expected {expected}")
    _refuse_unknown(value, {"min", "max"}, where)
    for key in ("min", "max"):
        if key not in value:
            raise CampaignFileError(f"{where}.{key}: missing")
    low, high = (spec.check(value[k], f"{where}.{k}") for k in ("min", "max"))
    if isinstance(low, str) or isinstance(high, str) or not low <= high:
        raise CampaignFileError(f"{where} = {value!r}: expected numbers with min ≤ max")
    return Uniform(low, high)


def _random(table: dict, where: str) -> tuple[int, dict]:
    _refuse_unknown(table, {"samples", *AXES}, where)
    samples = table.get("samples")
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
        raise CampaignFileError(f"{where}.samples = {samples!r}: expected an integer ≥ 1")
    draws = {axis: _distribution(axis, v, f"{where}.{axis}") for axis, v in table.items() if axis != "samples"}
    return samples, draws


def _head(head: dict, where: str, base_dir: Path) -> dict:
    _refuse_unknown(head, {"name", "description", "vehicle", "allocators", "duration_s", "seed"}, where)
    for key in ("name", "description", "vehicle"):
        if key in head and (not isinstance(head[key], str) or (key != "description" and not head[key])):
            raise CampaignFileError(f"{where}.{key} = {head[key]!r}: expected a non-empty string")
    allocators = head.get("allocators")
    if (not isinstance(allocators, list) or not allocators
            or not all(isinstance(a, str) and a in METHOD_LABELS for a in allocators)
            or len(set(allocators)) != len(allocators)):
        raise CampaignFileError(f"{where}.allocators = {allocators!r}: expected a list of distinct methods "
                                f"from {list(METHOD_LABELS)}")
    duration = head.get("duration_s", DEFAULT_DURATION_S)
    if isinstance(duration, bool) or not isinstance(duration, (int, float)) or not 0 < duration < math.inf:
        raise CampaignFileError(f"{where}.duration_s = {duration!r}: expected a number > 0")
    seed = head.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise CampaignFileError(f"{where}.seed = {seed!r}: expected an integer ≥ 0")
    vehicle = base_dir / head["vehicle"] if "vehicle" in head else DEFAULT_VEHICLE
    return {"description": head.get("description", ""), "vehicle_path": vehicle, "allocators": tuple(allocators),
            "duration_s": float(duration), "seed": seed}


def parse_campaign(data: dict, source: str = "<campaign>", default_name: str = "campaign",
                   base_dir: Path = Path(".")) -> CampaignSpec:
    """Validate a parsed campaign table (layout in the module docstring). Surface names, lock positions and
    failure times are checked against the vehicle when the cases are built (:func:`cases.expand`)."""
    _refuse_unknown(data, {"campaign", "grid", "random"}, source)
    if "campaign" not in data:
        raise CampaignFileError(f"{source}: missing table [campaign]")
    head = _table(data, "campaign", source)
    fields = _head(head, f"{source}: campaign", base_dir)
    grid = _grid(_table(data, "grid", source), f"{source}: grid")
    samples, draws = _random(_table(data, "random", source), f"{source}: random") if "random" in data else (0, {})
    both = sorted(set(grid) & set(draws))
    if both:
        raise CampaignFileError(f"{source}: axis {both[0]!r} is in both [grid] and [random]: give it in one")
    return CampaignSpec(name=head.get("name", default_name), grid=grid, samples=samples, random=draws,
                        source=source, **fields)


def load_campaign_file(path: str | Path) -> CampaignSpec:
    """Read and validate a campaign TOML file; raise :class:`CampaignFileError` naming key and value."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CampaignFileError(f"{path}: no such campaign file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise CampaignFileError(f"{path}: cannot be read: {err}") from None
    except tomllib.TOMLDecodeError as err:
        raise CampaignFileError(f"{path}: not valid TOML: {err}") from None
    return parse_campaign(data, str(path), default_name=path.stem, base_dir=path.resolve().parent)
