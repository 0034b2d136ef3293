"""Zenoh key expressions per vehicle id (docs/design.md §5).

One allocator serves one vehicle id; many run side by side under one router::

    mpca/<id>/demand            demand bundles, simulator -> allocator
    mpca/<id>/failure           failure status, simulator -> allocator
    mpca/<id>/surfaces          surface commands, allocator -> simulator
    mpca/<id>/status            allocator status (5 Hz)
    mpca/<id>/alive/allocator   liveliness token of the allocator
    mpca/<id>/alive/sim         liveliness token of the simulator
    mpca/<id>/config            queryable: loaded vehicle and settings as JSON
    mpca/<id>/timing            queryable: where the recent steps' time went, per stage, as JSON

Samples on the data keys carry whole MAVLink 2 frames (see :mod:`mpca.schemas.wire`).
"""
from __future__ import annotations

PREFIX = "mpca"
_FORBIDDEN = frozenset("/*$#?")


def validate_vehicle_id(vehicle_id: str) -> str:
    """Return ``vehicle_id`` if it is one non-empty Zenoh chunk without wildcards; else raise ValueError.

    Forbidden: ``/`` (would add chunks), ``*`` and ``$`` (wildcards), ``#`` and ``?`` (reserved by Zenoh),
    and any whitespace or control character.
    """
    if not isinstance(vehicle_id, str):
        raise ValueError(f"vehicle id must be a str, not {type(vehicle_id).__name__}")
    if not vehicle_id:
        raise ValueError("vehicle id must not be empty")
    bad = sorted({c for c in vehicle_id if c in _FORBIDDEN or c.isspace() or not c.isprintable()})
    if bad:
        raise ValueError(f"vehicle id {vehicle_id!r} contains forbidden character(s) {bad!r}: "
                         "use letters, digits, '-', '_' or '.' (no '/', '*', '$', '#', '?', whitespace)")
    return vehicle_id


def _key(vehicle_id: str, *chunks: str) -> str:
    return "/".join((PREFIX, validate_vehicle_id(vehicle_id), *chunks))


def demand(vehicle_id: str) -> str:
    """Key of the demand bundles: ``mpca/<id>/demand``."""
    return _key(vehicle_id, "demand")


def failure(vehicle_id: str) -> str:
    """Key of the failure reports: ``mpca/<id>/failure``."""
    return _key(vehicle_id, "failure")


def surfaces(vehicle_id: str) -> str:
    """Key of the surface commands: ``mpca/<id>/surfaces``."""
    return _key(vehicle_id, "surfaces")


def status(vehicle_id: str) -> str:
    """Key of the allocator status: ``mpca/<id>/status``."""
    return _key(vehicle_id, "status")


def alive_allocator(vehicle_id: str) -> str:
    """Liveliness token of the allocator: ``mpca/<id>/alive/allocator``."""
    return _key(vehicle_id, "alive", "allocator")


def alive_sim(vehicle_id: str) -> str:
    """Liveliness token of the simulator: ``mpca/<id>/alive/sim``."""
    return _key(vehicle_id, "alive", "sim")


def config(vehicle_id: str) -> str:
    """Queryable answering with the loaded vehicle and settings as JSON: ``mpca/<id>/config``."""
    return _key(vehicle_id, "config")


def all_keys(vehicle_id: str) -> dict[str, str]:
    """Every key of one vehicle, by name (for logs and ``--help`` texts)."""
    return {f.__name__: f(vehicle_id) for f in (demand, failure, surfaces, status, alive_allocator, alive_sim, config)}


def timing(vehicle_id: str) -> str:
    """Queryable answering with the recent steps' stage times as JSON: ``mpca/<id>/timing``."""
    return _key(vehicle_id, "timing")


def recording_id(run_id: int) -> str:
    """The Rerun recording both processes of one run log into (the simulator's and the daemon's telemetry)."""
    return f"mpca-run-{run_id}"
