"""Running one closed-loop case in-process and reporting it: shared by ``mpca-sim`` and ``tools/reproduce_tables.py``.

:func:`run_case` builds the allocator the way the loop requires (``Allocator(scenario_vehicle(scenario, base),
method)``), wraps it in a :class:`RecordingLink` that keeps the per-step solver status, iteration count and
saturation flags (the loop's :class:`~mpca.sim_client.loop.RunResult` keeps the command and the method, not those), runs
:func:`mpca.sim_client.loop.run` and returns a :class:`CaseReport`.

JSON layout of a run (:meth:`CaseReport.to_json`), rates in rad/s, MSE in (rad/s)², times in ms unless named
``_s``::

    {"scenario": "T1-3", "allocator": "mpca", "fdm": "analytic", "duration_s": 50.0, "predict_flow_angles": false,
     "mse": ..., "max_err": ..., "roll_max": ..., "yaw_max": ..., "roll_mse": ..., "yaw_mse": ...,
     "unstable": false, "unstable_time_s": null,
     "compute_p50_ms": ..., "compute_p99_ms": ..., "call_p50_ms": ..., "call_p99_ms": ...,
     "wall_s": ..., "steps": 2500,
     "solver": {"status_counts": {"SOLVED": 2500}, "held_steps": 0, "iterations_p50": ..., "iterations_max": ...},
     "saturation": {"position_steps": {"right_flap": 0, ...}, "rate_steps": {...}},
     "chatter": {"overall": {"travel_ratio": ..., "command_travel_deg": ..., "deflection_travel_deg": ...,
                             "max_jump_deg": ..., "reversal_share": ..., "reversal_worst_surface": ...,
                             "high_frequency_share": ...},
                 "surfaces": {"right_flap": {the same but the worst surface}, ...}}}

``mse``/``max_err`` are the pitch-rate MSE and max error of ω_m − ω; ``roll_max``/``yaw_max`` the roll and yaw
rate max errors; "unstable" means a body rate left ±3 rad/s (the run stops there and the metrics cover the steps
before). ``held_steps`` counts steps where the solver gave no usable answer and the allocator held its last
command (status FAILED). ``chatter`` measures how smooth the commands are against the surfaces' motion
(:mod:`mpca.sim_client.chatter`: command/deflection travel, largest step-to-step jump in deg, share of steps that reverse
the command by > 0.1 deg, share of the command's variation above 5 Hz; null where undefined, e.g. the travel ratio of
a surface that does not move). Non-finite numbers are written as null, so the file is strict JSON.
"""
from __future__ import annotations

import contextlib
import ctypes
import math
import os
import sys
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from mpca.schemas.contract import SAMPLE_PERIOD_S, AllocationResult, Demand, Failure, Saturation, SolveStatus
from mpca.service.allocator import METHOD_LABELS, Allocator
from mpca.schemas.vehicle import Vehicle, load_vehicle
from mpca.sim_client.chatter import chatter_metrics
from mpca.sim_client.fdm import has_flow_model, make_fdm
from mpca.sim_client.loop import ACTUATOR_SUBSTEPS, LINK_HOLDS, RunResult, run
from mpca.sim_client.scenarios import Scenario, scenario_vehicle

__all__ = ["IN_PROCESS_ALLOCATORS", "RecordingLink", "CaseReport", "run_case", "load_base_vehicle",
           "native_stdout_to_stderr", "deg", "finite_or_none"]

IN_PROCESS_ALLOCATORS = METHOD_LABELS   # the methods ``Allocator`` runs in-process


def deg(x: float) -> float:
    """rad → deg (also rad/s → deg/s)."""
    return math.degrees(x)


def finite_or_none(x):
    """A float for JSON: None for NaN/inf (strict JSON has neither)."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


@contextlib.contextmanager
def native_stdout_to_stderr():
    """Send what native code prints on file descriptor 1 to stderr while inside.

    highspy prints its banner ("Running HiGHS …") from C++ on the first ``Highs()`` of a process, before any
    option can silence it; that would mix into a summary or a Markdown table on stdout. Nothing is discarded.
    C stdio buffers fd 1 when it is not a terminal, so the C buffer is flushed before fd 1 is restored.
    """
    try:
        sys.stdout.flush()
        saved = os.dup(1)
    except (OSError, ValueError):  # no real fd 1 (e.g. captured stdout): nothing to redirect
        yield
        return
    try:
        os.dup2(2, 1)
        yield
    finally:
        try:
            sys.stdout.flush()
        except ValueError:
            pass
        _flush_c_stdio()
        os.dup2(saved, 1)
        os.close(saved)


def _flush_c_stdio() -> None:
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):  # no C library symbols to reach (not POSIX): nothing buffered we can flush
        pass


class RecordingLink:
    """An :class:`~mpca.sim_client.loop.AllocatorLink` that forwards to ``inner`` and records each step's diagnostics.

    The first step runs inside :func:`native_stdout_to_stderr`, since the solvers are set up lazily on it.
    """

    def __init__(self, inner):
        self.inner = inner
        self.status: list[int] = []
        self.iterations: list[int] = []
        self.saturation: list[np.ndarray] = []
        self.link_holds: dict[str, int] = {}   # steps the transport held the last command, by reason

    def step(self, demand: Demand) -> AllocationResult:
        if self.status:
            result = self.inner.step(demand)
        else:  # solvers set up lazily on the first step (HiGHS prints its banner then)
            with native_stdout_to_stderr():
                result = self.inner.step(demand)
        if result.method in LINK_HOLDS:   # the transport held the last command: not the solver's doing
            self.link_holds[result.method] = self.link_holds.get(result.method, 0) + 1
            self.saturation.append(np.zeros(len(result.command_rad), dtype=np.uint8))
            return result
        self.status.append(int(result.status))
        self.iterations.append(int(result.iterations))
        self.saturation.append(np.asarray(result.saturation, dtype=np.uint8))
        return result

    def set_failure(self, failure: Failure) -> None:
        self.inner.set_failure(failure)

    def summary(self, surface_names: list[str]) -> tuple[dict, dict]:
        """(solver, saturation) summaries for the JSON report."""
        counts = Counter(SolveStatus(s).name for s in self.status)
        its = np.asarray(self.iterations, dtype=float)
        solver = {"status_counts": dict(sorted(counts.items())),
                  "held_steps": counts.get(SolveStatus.FAILED.name, 0), "link_holds": dict(self.link_holds),
                  "iterations_p50": finite_or_none(np.percentile(its, 50)) if its.size else None,
                  "iterations_max": int(its.max()) if its.size else None}
        m = len(surface_names)
        sat = np.array([s if s.shape == (m,) else np.zeros(m, np.uint8) for s in self.saturation],
                       dtype=np.uint8).reshape(-1, m)
        pos = (sat & (Saturation.POSITION_UPPER | Saturation.POSITION_LOWER)) != 0
        rate = (sat & (Saturation.RATE_UPPER | Saturation.RATE_LOWER)) != 0
        saturation = {"position_steps": dict(zip(surface_names, map(int, pos.sum(axis=0)))),
                      "rate_steps": dict(zip(surface_names, map(int, rate.sum(axis=0))))}
        return solver, saturation


@dataclass
class CaseReport:
    """One run: the loop's result, the allocator's diagnostics, and how it was run."""

    scenario: Scenario
    allocator: str
    duration_s: float
    predict_flow_angles: bool
    result: RunResult
    surface_names: list[str]
    surface_limits_rad: list[tuple[float, float]]
    solver: dict = field(default_factory=dict)
    saturation: dict = field(default_factory=dict)
    fdm: str = "analytic"          # the truth vehicle's model (mpca.sim_client.fdm.FDM_NAMES)
    fdm_start: str = ""            # how it started, in words (JSBSim: the trim), for the summary

    @property
    def wall_s(self) -> float:
        return self.result.wall_time_s

    @property
    def steps(self) -> int:
        return self.result.metrics.steps

    def to_json(self) -> dict:
        """The run's metrics object (layout in the module docstring)."""
        m = self.result.metrics
        out = {"scenario": self.scenario.id, "allocator": self.allocator, "fdm": self.fdm,
               "duration_s": self.duration_s,
               "predict_flow_angles": self.predict_flow_angles,
               "mse": m.pitch_mse, "max_err": m.pitch_max_error, "roll_max": m.roll_max_error,
               "yaw_max": m.yaw_max_error, "roll_mse": m.roll_mse, "yaw_mse": m.yaw_mse,
               "unstable": m.unstable, "unstable_time_s": m.unstable_time_s,
               "compute_p50_ms": m.compute_p50_ms, "compute_p99_ms": m.compute_p99_ms,
               "call_p50_ms": m.call_p50_ms, "call_p99_ms": m.call_p99_ms,
               "wall_s": self.wall_s, "steps": self.steps,
               "solver": self.solver, "saturation": self.saturation, "chatter": self.chatter()}
        return {k: (finite_or_none(v) if isinstance(v, float) else v) for k, v in out.items()}

    def chatter(self) -> dict:
        """The run's command smoothness (``mpca.sim_client.chatter.chatter_metrics``), floats finite or None."""
        out = chatter_metrics(self.result.command, self.result.deflection, self.surface_names)

        def clean(d: dict) -> dict:
            return {k: finite_or_none(v) if isinstance(v, float) else v for k, v in d.items()}
        return {"overall": clean(out["overall"]), "surfaces": {n: clean(d) for n, d in out["surfaces"].items()}}

    def series(self) -> dict:
        """The arrays the plots need (picklable): t, rate error ω_m − ω, deflection, command (rad, rad/s)."""
        r = self.result
        return {"t": r.t, "error": r.omega_m - r.omega, "deflection": r.deflection, "command": r.command,
                "surface_names": self.surface_names, "limits_rad": self.surface_limits_rad}


def run_case(scenario: Scenario, method: str, duration_s: float | None = None, base_vehicle: Vehicle | None = None,
             predict_flow_angles: bool | None = None, progress: Callable[[float, float], None] | None = None,
             link=None, telemetry=None, settings=None, fdm: str = "analytic") -> CaseReport:
    """Run one case in closed loop and report it (what ``mpca-sim`` and ``tools/reproduce_tables.py`` run).

    Parameters
    ----------
    scenario : the case (``mpca.sim_client.scenarios.get_scenario("T2-6")`` or a scenario file).
    method : the in-process allocator, one of :data:`IN_PROCESS_ALLOCATORS`; with ``link``, only a label.
    duration_s : simulated seconds; None: the scenario's own duration.
    base_vehicle : the vehicle the scenario modifies; None: the default vehicle file.
    predict_flow_angles : let the predictor propagate α and β along the horizon (the paper holds them); None:
        propagate them where the FDM has a flow model (the analytic one), hold them on JSBSim.
    progress : called as ``progress(t_s, duration_s)`` once per simulated second.
    link : an allocator link built for the scenario's vehicle (Zenoh, MAVLink, the wire link) instead of the
        in-process allocator.
    telemetry : a ``mpca.sim_client.telemetry.Telemetry`` (any ``loop.StepObserver``) fed as the run goes; the
        caller opens and closes it.
    settings : the in-process allocator's settings (dataclass or mapping, as ``Allocator`` takes them, e.g.
        ``MPCASettings(tracking_solver="lcp")``); None: the defaults.
    fdm : the truth vehicle's model, ``analytic`` or ``jsbsim`` (the vehicle file's ``[jsbsim]`` aircraft).

    Returns
    -------
    CaseReport
        The run's metrics and arrays (``result``), solver statuses and saturation counts; ``to_json()`` gives
        the layout of the module docstring.
    """
    if link is None and method not in IN_PROCESS_ALLOCATORS:
        raise ValueError(f"unknown allocator {method!r}; expected one of {IN_PROCESS_ALLOCATORS}")
    base = load_vehicle() if base_vehicle is None else base_vehicle
    vehicle = scenario_vehicle(scenario, base)
    with native_stdout_to_stderr():
        link = RecordingLink(Allocator(vehicle, method, settings) if link is None else link)
    duration = scenario.duration_s if duration_s is None else float(duration_s)
    model = make_fdm(fdm, vehicle, SAMPLE_PERIOD_S, ACTUATOR_SUBSTEPS)
    if predict_flow_angles is None:
        predict_flow_angles = has_flow_model(model)
    try:
        result = run(scenario, link, duration_s=duration, vehicle=base, progress=progress,
                     predict_flow_angles=predict_flow_angles, observer=telemetry, fdm=model)
        start = getattr(model, "start_summary", lambda: "")()
    finally:
        model.close()
    names = [s.name for s in vehicle.surfaces]
    solver, saturation = link.summary(names)
    return CaseReport(scenario=scenario, allocator=method, duration_s=duration,
                      predict_flow_angles=predict_flow_angles, result=result, surface_names=names,
                      surface_limits_rad=[(s.min_rad, s.max_rad) for s in vehicle.surfaces],
                      solver=solver, saturation=saturation, fdm=fdm, fdm_start=start)


def load_base_vehicle(path: str | Path | None) -> Vehicle:
    """The base vehicle: the file at ``path``, or the default one (raises VehicleFileError)."""
    return load_vehicle() if path is None else load_vehicle(path)
