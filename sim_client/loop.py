"""The closed loop, in-process (docs/design.md §1-§3): truth vehicle and actuators, controller, predictor, allocator.

The truth vehicle is a flight dynamics model behind ``mpca.sim_client.fdm.FlightDynamics``: the project's analytic
vehicle (default) or a JSBSim aircraft (``fdm="jsbsim"``). At each step k (T_s = 0.02 s, t_k = k T_s):

1. failures due by t_k are applied to the truth and reported to the allocator (``set_failure``) at once (the paper
   assumes immediate detection); a LOCKED failure with NaN position locks in place and is reported with the
   measured position;
2. the sim measures ω, α, β (``fdm.measure``) and the actuator state [δ; δ̇];
3. identification at δ_k gives the healthy G and the intercept ε (eq. 3, ``fdm.identify``);
4. the controller computes y_des(k) (eq. 4, with ``fdm.f``) and the predictor its preview y_des(k+1..k+N) (§III.C);
5. the allocator gets ``Demand(y_des, G, preview, [δ; δ̇], sequence=k)`` and answers a command;
6. the command is held over the step (ZOH) on the truth actuators (1 ms substeps) and the FDM flies the step with
   the surfaces on that trajectory (``fdm.advance``; the analytic one: RK4, default 2 substeps of 10 ms, the
   surface moment sampled from the actuator trajectory).

Initial condition: the FDM's start (analytic: ω = 0, α = α_0, β = 0; JSBSim: trimmed level flight), the reference
model at rest, surfaces at ``fdm.initial_deflection()`` (analytic: the preferred deflections, which trim the healthy
vehicle exactly, see ``mpca.sim_client.aero``; JSBSim: its trim). Failures due at t = 0 are applied first (the surface
placed at its lock position, a floating one at −α) and, with ``trim_initial`` (default), the healthy surfaces are
then re-trimmed (``fdm.trim``: minimum-norm changes) so that the run starts in equilibrium: the failure happened
before the segment, as the paper's shrunk-limits model implies.

Metrics: the error is ω_m − ω (reference-model output minus actual, rad/s), sampled at t_k. The run stops, marked
unstable, as soon as a body rate leaves ±3 rad/s or the state stops being finite.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from typing import Callable, Protocol

import numpy as np

from mpca.schemas.contract import HORIZON_STEPS, SAMPLE_PERIOD_S, AllocationResult, Demand, Failure, FailureKind
from mpca.schemas.vehicle import Vehicle
from mpca.sim_client.actuators import TruthActuators
from mpca.sim_client.aero import Identification, effectiveness_scale
from mpca.sim_client.command import rate_command
from mpca.sim_client.controller import ControlOutput, FlightController, Gains, Predictor
from mpca.sim_client.fdm import FlightDynamics, has_flow_model, initial_trim, make_fdm
from mpca.sim_client.scenarios import Scenario, scenario_vehicle

__all__ = ["AllocatorLink", "StepObserver", "Metrics", "RunResult", "run", "scenario_vehicle", "compute_metrics",
           "initial_trim", "UNSTABLE_RATE_RAD_S", "ACTUATOR_SUBSTEPS"]

UNSTABLE_RATE_RAD_S = 3.0
ACTUATOR_SUBSTEPS = 20   # truth-actuator substeps per control step (1 ms)


# AllocationResult.method of a step a transport link answered by holding the last command (transport_link.py)
LINK_HOLDS = ("late", "allocator_away", "failure_unconfirmed", "run_busy")


class AllocatorLink(Protocol):
    """What the loop needs from an allocator (in-process object, or a transport client with the same methods)."""

    def step(self, demand: Demand) -> AllocationResult:
        """Allocate one demand; ``.command_rad`` (m,) is applied, ``.compute_time_s`` recorded."""

    def set_failure(self, failure: Failure) -> None:
        """Hear of a surface failure (reconfigure from the next step on)."""


class StepObserver(Protocol):
    """Told of each failure and each recorded step as the run goes (live telemetry: ``mpca.sim_client.telemetry``).

    Arguments are the loop's own arrays (SI, rad), valid only during the call: copy what you keep.
    """

    def failure(self, t_s: float, failure: Failure) -> None:
        """A failure applied at ``t_s`` and reported to the allocator (lock position resolved)."""

    def step(self, k: int, t_s: float, omega_cmd: np.ndarray, omega_m: np.ndarray, omega: np.ndarray,
             y_des: np.ndarray, intercept: np.ndarray, control_accel: np.ndarray, command: np.ndarray,
             deflection: np.ndarray, result: AllocationResult, call_time_s: float) -> None:
        """Step k as recorded in ``RunResult`` (same values, same row), with the allocator's whole answer."""


@dataclass(frozen=True)
class Metrics:
    """Tracking metrics of one run (rad/s, (rad/s)², ms). ``steps`` is the number of recorded steps.

    ``compute_*`` are percentiles of the allocator-reported ``compute_time_s``; ``call_*`` of the wall time of the
    ``step`` call as the loop measured it (not deterministic; the only clock-dependent fields).
    """

    pitch_mse: float
    pitch_max_error: float
    roll_max_error: float
    yaw_max_error: float
    roll_mse: float
    yaw_mse: float
    unstable: bool
    unstable_time_s: float | None
    compute_p50_ms: float
    compute_p99_ms: float
    call_p50_ms: float
    call_p99_ms: float
    steps: int

    to_dict = asdict   # the metrics by name, as a run's JSON holds them


@dataclass(frozen=True)
class RunResult:
    """Metrics plus the recorded arrays, one row per step k (t_k = k T_s), units SI/rad."""

    scenario: Scenario
    metrics: Metrics
    t: np.ndarray               # (n,)
    omega_cmd: np.ndarray       # (n, 3) ω_cmd(t_k)
    omega_m: np.ndarray         # (n, 3) reference model ω_m(t_k)
    omega: np.ndarray           # (n, 3) measured ω(t_k)
    alpha: np.ndarray           # (n,)
    beta: np.ndarray            # (n,)
    y_des: np.ndarray           # (n, 3) demand sent at k (eq. 4)
    intercept: np.ndarray       # (n, 3) ε(k)
    control_accel: np.ndarray   # (n, 3) achieved g_true(δ(t_k)) = I⁻¹ G_δ; compare with y_des + ε one step earlier
    command: np.ndarray         # (n, m) command returned at k
    deflection: np.ndarray      # (n, m) δ(t_k)
    rate: np.ndarray            # (n, m) δ̇(t_k)
    preview: np.ndarray         # (n, N, 3) preview sent at k
    compute_time_s: np.ndarray  # (n,) allocator-reported compute time
    call_time_s: np.ndarray     # (n,) wall time of the allocator call measured by the loop
    method: tuple[str, ...]     # (n,) allocator method per step
    failures: tuple[tuple[float, Failure], ...]  # as reported to the allocator (lock positions resolved)
    wall_time_s: float          # the whole run
    sim_time_s: float           # wall time outside the allocator calls


def compute_metrics(t: np.ndarray, omega_m: np.ndarray, omega: np.ndarray, compute_time_s: np.ndarray,
                    unstable: bool = False, unstable_time_s: float | None = None,
                    call_time_s: np.ndarray | None = None) -> Metrics:
    """Metrics from recorded arrays: error = ω_m − ω; percentiles of the allocator's compute and call times."""
    err = np.asarray(omega_m) - np.asarray(omega)
    steps = len(t)
    if steps == 0:
        nan = math.nan
        return Metrics(nan, nan, nan, nan, nan, nan, unstable, unstable_time_s, nan, nan, nan, nan, 0)
    ct = np.asarray(compute_time_s) * 1e3
    call = ct if call_time_s is None else np.asarray(call_time_s) * 1e3
    return Metrics(pitch_mse=float(np.mean(err[:, 1] ** 2)), pitch_max_error=float(np.max(np.abs(err[:, 1]))),
                   roll_max_error=float(np.max(np.abs(err[:, 0]))), yaw_max_error=float(np.max(np.abs(err[:, 2]))),
                   roll_mse=float(np.mean(err[:, 0] ** 2)), yaw_mse=float(np.mean(err[:, 2] ** 2)),
                   unstable=bool(unstable), unstable_time_s=unstable_time_s,
                   compute_p50_ms=float(np.percentile(ct, 50)), compute_p99_ms=float(np.percentile(ct, 99)),
                   call_p50_ms=float(np.percentile(call, 50)), call_p99_ms=float(np.percentile(call, 99)),
                   steps=steps)


class _Failures:
    """The scenario's failures as the run reaches them: applied to the truth actuators, reported to the allocator
    and the observer; keeps the LOSS scale s of the surfaces (``effectiveness_scale``)."""

    def __init__(self, scenario: Scenario, m: int, act: TruthActuators, allocator: AllocatorLink,
                 observer: StepObserver | None):
        self.pending = sorted(scenario.failures, key=lambda tf: tf[0])
        self.act, self.allocator, self.observer, self.m = act, allocator, observer, m
        self.active: dict[int, Failure] = {}
        self.reported: list[tuple[float, Failure]] = []
        self.scale = np.ones(m)

    def apply_due(self, t_now: float) -> None:
        while self.pending and self.pending[0][0] <= t_now + 1e-9:
            t_f, failure = self.pending.pop(0)
            pos = self.act.apply_failure(failure)
            if failure.kind == FailureKind.LOCKED:
                failure = Failure(surface=failure.surface, kind=failure.kind, position_rad=pos,
                                  loss_fraction=failure.loss_fraction)
            self.active[failure.surface] = failure
            self.scale = effectiveness_scale(self.active, self.m)
            self.allocator.set_failure(failure)
            self.reported.append((t_now, failure))
            if self.observer is not None:
                self.observer.failure(t_now, failure)


class _Record:
    """The recorded arrays, one row per step k, and the RunResult built from them."""

    def __init__(self, n: int, m: int, horizon: int):
        self.t = SAMPLE_PERIOD_S * np.arange(n)
        self.vec = {key: np.full((n, 3), np.nan) for key in ("omega_m", "omega", "y_des", "intercept",
                                                              "control_accel")}
        self.alpha, self.beta = np.full(n, np.nan), np.full(n, np.nan)
        self.cmd, self.defl, self.rate = (np.full((n, m), np.nan) for _ in range(3))
        self.preview = np.full((n, horizon, 3), np.nan)
        self.compute, self.call = np.zeros(n), np.zeros(n)
        self.methods: list[str] = []

    def step(self, k: int, out: ControlOutput, omega, alpha: float, beta: float, ident: Identification,
             command: np.ndarray, x_meas: np.ndarray, preview: np.ndarray, result: AllocationResult,
             call: float) -> None:
        m = len(command)
        v = self.vec
        v["omega_m"][k], v["omega"][k], v["y_des"][k] = out.omega_m, omega, out.y_des
        v["intercept"][k], v["control_accel"][k] = ident.intercept, ident.control_accel
        self.alpha[k], self.beta[k] = alpha, beta
        self.cmd[k], self.defl[k], self.rate[k] = command, x_meas[:m], x_meas[m:]
        self.preview[k] = preview
        self.compute[k], self.call[k] = result.compute_time_s, call
        self.methods.append(result.method)

    def result(self, scenario: Scenario, omega_cmd: np.ndarray, steps: int, unstable: bool, t_unstable,
               reported, wall: float, alloc_time: float) -> RunResult:
        cut, v = slice(0, steps), self.vec
        metrics = compute_metrics(self.t[cut], v["omega_m"][cut], v["omega"][cut], self.compute[cut], unstable,
                                  t_unstable, self.call[cut])
        return RunResult(scenario=scenario, metrics=metrics, t=self.t[cut], omega_cmd=omega_cmd[cut],
                         omega_m=v["omega_m"][cut], omega=v["omega"][cut], alpha=self.alpha[cut],
                         beta=self.beta[cut], y_des=v["y_des"][cut], intercept=v["intercept"][cut],
                         control_accel=v["control_accel"][cut], command=self.cmd[cut], deflection=self.defl[cut],
                         rate=self.rate[cut], preview=self.preview[cut], compute_time_s=self.compute[cut],
                         call_time_s=self.call[cut], method=tuple(self.methods), failures=tuple(reported),
                         wall_time_s=wall, sim_time_s=wall - alloc_time)


def _start(model: FlightDynamics, act: TruthActuators, failures: _Failures, trim_initial: bool) -> None:
    """Surfaces at the FDM's start, failures due at t = 0 applied, floating surfaces at −α, then the re-trim."""
    act.reset(model.initial_deflection())
    failures.apply_due(0.0)
    alpha = model.measure()[1]
    if act.floating.any():
        d0 = act.delta.copy()
        d0[act.floating] = np.clip(-alpha, act.lower, act.upper)[act.floating]
        act.reset(d0)
    if trim_initial:
        act.reset(model.trim(act.delta, ~(act.locked | act.floating), act.lower, act.upper, failures.scale))


def _allocate(allocator: AllocatorLink, demand: Demand, k: int, m: int) -> tuple[AllocationResult, np.ndarray,
                                                                                    float]:
    """The allocator's answer, its checked command (m,) and the wall time of the call."""
    c0 = time.perf_counter()
    result = allocator.step(demand)
    call = time.perf_counter() - c0
    command = np.asarray(result.command_rad, dtype=float)
    if command.shape != (m,) or not np.all(np.isfinite(command)):
        raise ValueError(f"allocator command at step {k} = {command!r}: expected {m} finite values")
    return result, command, call


def _diverged(model: FlightDynamics) -> bool:
    omega, alpha, beta = model.measure()
    p, q, r = omega.tolist()
    return (not all(map(math.isfinite, (p, q, r, alpha, beta)))
            or max(abs(p), abs(q), abs(r)) > UNSTABLE_RATE_RAD_S)


def run(scenario: Scenario, allocator: AllocatorLink, duration_s: float | None = None,
        vehicle: Vehicle | None = None, progress: Callable[[float, float], None] | None = None, *,
        ideal_actuators: bool = False, trim_initial: bool = True, predict_flow_angles: bool | None = None,
        gains: Gains | None = None, actuator_substeps: int = ACTUATOR_SUBSTEPS, rk4_substeps: int = 2,
        observer: StepObserver | None = None, fdm: str | FlightDynamics = "analytic") -> RunResult:
    """Run one scenario in closed loop with ``allocator`` and return metrics and recorded arrays.

    ``vehicle``: the base vehicle (default: the default vehicle file); the run uses
    ``scenario_vehicle(scenario, vehicle)``, which the caller must also have built the allocator from.
    ``progress(t_s, duration_s)`` is called once per simulated second and at the end.
    ``ideal_actuators``: δ = δ_cmd at once (tests). ``predict_flow_angles``: see ``Predictor``; None (default): where the FDM
    has a flow model (``fdm.has_flow_model``: the analytic one), else held.
    ``actuator_substeps`` must be a multiple of 2·``rk4_substeps`` (RK4 samples the actuator trajectory).
    ``observer``: told of each failure and recorded step (``StepObserver``), e.g. live Rerun telemetry.
    ``fdm``: the truth vehicle, a name of ``mpca.sim_client.fdm.FDM_NAMES`` (built for this run's vehicle and closed
    after it) or a ``FlightDynamics`` the caller built from ``scenario_vehicle(scenario, vehicle)``.
    """
    wall0 = time.perf_counter()
    veh = scenario_vehicle(scenario, vehicle)
    duration = scenario.duration_s if duration_s is None else float(duration_s)
    model = make_fdm(fdm, veh, SAMPLE_PERIOD_S, actuator_substeps, rk4_substeps) if isinstance(fdm, str) else fdm
    if predict_flow_angles is None:
        predict_flow_angles = has_flow_model(model)
    if predict_flow_angles and not has_flow_model(model):
        raise ValueError(f"predict_flow_angles: the {model.name} FDM has no small-angle flow model to propagate")
    try:
        act = TruthActuators(veh, ts=SAMPLE_PERIOD_S, substeps=actuator_substeps, ideal=ideal_actuators)
        failures = _Failures(scenario, veh.m, act, allocator, observer)
        _start(model, act, failures, trim_initial)
        return _fly(scenario, allocator, model, act, failures, duration, progress, gains, predict_flow_angles,
                    observer, wall0)
    finally:
        if isinstance(fdm, str):
            model.close()


def _fly(scenario, allocator, model, act, failures, duration, progress, gains, predict_flow_angles, observer,
         wall0) -> RunResult:
    """The steps of :func:`run` (module docstring), from the trimmed start to the end or the first divergence."""
    ts, N, m = SAMPLE_PERIOD_S, HORIZON_STEPS, act.m
    n = int(round(duration / ts))
    ctrl = FlightController(model, ts=ts, gains=gains)
    pred = Predictor(model, ts=ts, k_m=ctrl.gains.k_m, horizon=N, propagate_flow_angles=predict_flow_angles)
    cmd_table = rate_command(ts * np.arange(n + N + 1))
    rec = _Record(n, m, N)
    unstable, t_unstable, steps, alloc_time = False, None, n, 0.0
    for k in range(n):
        t_k = rec.t[k]
        if k:
            failures.apply_due(t_k)
        omega, alpha, beta = model.measure()
        ident = model.identify(act.delta, failures.scale)
        out = ctrl.step(cmd_table[k], omega, alpha, beta, ident.intercept)
        preview = pred.preview(cmd_table[k:k + N + 1], out.omega_m, alpha, beta, ident.intercept, out.y_des)
        x_meas = act.state
        demand = Demand(y_des=out.y_des, effectiveness=ident.effectiveness, preview=preview,
                        actuator_state=x_meas, sequence=k)
        result, command, call = _allocate(allocator, demand, k, m)
        alloc_time += call
        rec.step(k, out, omega, alpha, beta, ident, command, x_meas, preview, result, call)
        if observer is not None:
            observer.step(k, t_k, cmd_table[k], out.omega_m, omega, out.y_des, ident.intercept, ident.control_accel,
                          command, x_meas[:m], result, call)
        model.advance(act.step(command, alpha), failures.scale)
        if _diverged(model):
            unstable, t_unstable, steps = True, float(t_k + ts), k + 1
            break
        if progress is not None and (k + 1) % 50 == 0:
            progress((k + 1) * ts, duration)
    if progress is not None:
        progress(steps * ts, duration)
    wall = time.perf_counter() - wall0
    return rec.result(scenario, cmd_table[:n], steps, unstable, t_unstable, failures.reported, wall, alloc_time)
