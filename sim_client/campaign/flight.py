"""One case flown by one allocator, in this process, and its result row (what a Ray task runs).

:func:`fly` builds the allocator from the case's model vehicle, wraps it in the perturbation links the case asks
for (none when it asks for none, so an unperturbed case is exactly ``run_case(scenario, method)``), and flies the
truth scenario through ``mpca.sim_client.report.run_case``. :func:`result_row` turns that into one row of the
results table: the case's parameters, the run's metrics, and how it went. A case that raises, or goes unstable, is
a result: the row says so (``status = "failed"`` and the error text; or ``unstable`` and its time).

The metrics come from ``CaseReport.to_json()`` (its documented layout): the named ones go to fixed columns
(:data:`METRIC_COLUMNS`), and every other number, flag or string it holds, nested ones flattened with ``_``
(``solver_iterations_p50``, ``saturation_rate_steps_right_tail``, and whatever a later report adds, such as
command-chatter metrics), to columns of their own (:func:`report_columns`). The whole object is kept as JSON too.
"""
from __future__ import annotations

import json
import os
import re
import socket
import time
import traceback
from datetime import datetime, timezone
from importlib import metadata

from mpca.schemas.vehicle import Vehicle
from mpca.service.allocator import Allocator
from mpca.sim_client.report import CaseReport, native_stdout_to_stderr, run_case

from .cases import Case, column_factors, model_vehicle, truth_scenario
from .perturb import CommandDelayLink, EffectivenessErrorLink

__all__ = ["build_link", "fly", "result_row", "failed_row", "report_columns", "METRIC_COLUMNS",
           "package_version"]

# to_json() key -> column: the metrics every row has (rad/s, (rad/s)², ms; see mpca.sim_client.report)
METRIC_COLUMNS = {"mse": "pitch_mse", "max_err": "pitch_max_err", "roll_mse": "roll_mse", "roll_max": "roll_max_err",
                  "yaw_mse": "yaw_mse", "yaw_max": "yaw_max_err", "unstable": "unstable",
                  "unstable_time_s": "unstable_time_s", "compute_p50_ms": "compute_p50_ms",
                  "compute_p99_ms": "compute_p99_ms", "call_p50_ms": "call_p50_ms", "call_p99_ms": "call_p99_ms",
                  "steps": "steps", "wall_s": "run_wall_s"}
_NOT_METRICS = {"scenario", "allocator", "duration_s"}  # the case's own, stored already
ERROR_TEXT_CHARS = 4000      # the traceback's tail: enough for the raising frames, small in the table


def package_version() -> str:
    try:
        return metadata.version("mpca-allocator")
    except metadata.PackageNotFoundError:   # running from a source tree that is not installed
        return "unknown"


def build_link(case: Case, method: str, vehicle: Vehicle):
    """The allocator link of a case: the allocator on the model vehicle, then the effectiveness error and the
    command delay, each only when the case has it."""
    with native_stdout_to_stderr():
        link = Allocator(model_vehicle(case, vehicle), method)
    if case.effectiveness_error:
        link = EffectivenessErrorLink(link, column_factors(case, vehicle.m))
    if case.delay_steps:
        link = CommandDelayLink(link, case.delay_steps)
    return link


def fly(case: Case, method: str, vehicle: Vehicle) -> CaseReport:
    """Fly ``case`` with the in-process allocator ``method`` on the base ``vehicle``; the report of the run."""
    return run_case(truth_scenario(case, vehicle), method, case.duration_s, vehicle,
                    link=build_link(case, method, vehicle))


def _column_name(parts: tuple[str, ...]) -> str:
    return re.sub(r"[^0-9a-z]+", "_", "_".join(parts).lower()).strip("_")


def _flatten(value, parts: tuple[str, ...], out: dict) -> None:
    if isinstance(value, dict):
        for key, item in value.items():
            _flatten(item, parts + (str(key),), out)
    elif value is None or isinstance(value, (bool, int, float, str)):
        out[_column_name(parts)] = value


def report_columns(report_json: dict) -> dict:
    """The row's metric columns from a ``CaseReport.to_json()`` object: the :data:`METRIC_COLUMNS`, then every
    other scalar it holds, nested keys joined by ``_`` (lists are left to the JSON copy)."""
    row = {column: report_json.get(key) for key, column in METRIC_COLUMNS.items()}
    extras: dict = {}
    for key, value in report_json.items():
        if key not in METRIC_COLUMNS and key not in _NOT_METRICS:
            _flatten(value, (key,), extras)
    row.update({k: v for k, v in extras.items() if k not in row})
    row["report_json"] = json.dumps(report_json, sort_keys=True)
    return row


def _identity(case: Case, method: str, campaign: str, m: int) -> dict:
    """The columns that name a run: the case, the allocator, and where and with what it ran."""
    return {"case_id": case.case_id, "allocator": method, "campaign": campaign, **case.params(),
            "effectiveness_factors": [float(f) for f in column_factors(case, m)],
            "params_json": case.canonical_json(), "package_version": package_version(),
            "host": socket.gethostname(), "pid": os.getpid(),
            "finished_at": datetime.now(timezone.utc).replace(tzinfo=None)}


def failed_row(case: Case, method: str, campaign: str, m: int, error: str, wall_s: float = 0.0) -> dict:
    """The row of a run that raised (in the case, or in the machinery around it); ``m``: the vehicle's surfaces."""
    return _identity(case, method, campaign, m) | {"status": "failed", "error": error[-ERROR_TEXT_CHARS:],
                                                   "wall_s": wall_s}


def result_row(case: Case, method: str, vehicle: Vehicle, campaign: str) -> dict:
    """Fly the case and return its row; an exception becomes a failed row with its traceback's tail."""
    start = time.perf_counter()
    try:
        report = fly(case, method, vehicle)
    except Exception:  # noqa: BLE001  (a case that raises is a result of the campaign, not its end)
        return failed_row(case, method, campaign, vehicle.m, traceback.format_exc(), time.perf_counter() - start)
    metrics = report_columns(report.to_json())
    return _identity(case, method, campaign, vehicle.m) | metrics | {"status": "ok", "error": None,
                                                          "wall_s": time.perf_counter() - start}
