"""The closed loop, in-process (docs/design.md §1-§3): truth vehicle and actuators, controller, predictor, allocator.

At each step k (T_s = 0.02 s, t_k = k T_s):

1. failures due by t_k are applied to the truth and reported to the allocator (``set_failure``) at once (the paper
   assumes immediate detection); a LOCKED failure with NaN position locks in place and is reported with the
   measured position;
2. the sim measures ω, α, β and the actuator state [δ; δ̇];
3. identification at δ_k gives the healthy G and the intercept ε (eq. 3, ``TruthAero.identify``);
4. the controller computes y_des(k) (eq. 4) and the predictor its preview y_des(k+1..k+N) (§III.C);
5. the allocator gets ``Demand(y_des, G, preview, [δ; δ̇], sequence=k)`` and answers a command;
6. the command is held over the step (ZOH) on the truth actuators (1 ms substeps) and the rigid body is
   integrated with RK4 (default 2 substeps of 10 ms, the surface moment sampled from the actuator trajectory).

Initial condition: ω = 0, α = α_0, β = 0, the reference model at rest, surfaces at their preferred deflections
(which trim the healthy vehicle exactly, see ``mpca.sim_client.aero``). Failures due at t = 0 are applied first (the
surface placed at its lock position, a floating one at −α_0) and, with ``trim_initial`` (default), the healthy
surfaces are then re-trimmed (minimum-norm change, Gauss-Newton on the truth) so that the run starts in
equilibrium: the failure happened before the segment, as the paper's shrunk-limits model implies.

Metrics: the error is ω_m − ω (reference-model output minus actual, rad/s), sampled at t_k. The run stops, marked
unstable, as soon as a body rate leaves ±3 rad/s (docs/design.md §3) or the state stops being finite.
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
from mpca.sim_client.aero import TruthAero, effectiveness_scale
from mpca.sim_client.command import rate_command
from mpca.sim_client.controller import FlightController, Gains, Predictor
from mpca.sim_client.rigid_body import RigidBody
from mpca.sim_client.scenarios import Scenario, scenario_vehicle

__all__ = ["AllocatorLink", "StepObserver", "Metrics", "RunResult", "run", "scenario_vehicle", "compute_metrics",
           "initial_trim", "UNSTABLE_RATE_RAD_S"]

UNSTABLE_RATE_RAD_S = 3.0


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

    def to_dict(self) -> dict:
        return asdict(self)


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


def initial_trim(aero: TruthAero, act: TruthActuators, scale: np.ndarray, iterations: int = 10) -> np.ndarray:
    """Deflections that zero the acceleration at ω = 0, α = α_0, β = 0, moving only healthy surfaces.

    Gauss-Newton with the minimum-norm step on the truth g (failures applied), clipped to the limits; starts from
    the actuators' present deflections. Returns the (m,) deflection; the residual is left if the limits bind.
    """
    delta = act.delta.copy()
    free = ~(act.locked | act.floating)
    if not free.any():
        return delta
    f0 = aero.f(np.zeros(3), aero.alpha0, 0.0)
    for _ in range(iterations):
        resid = f0 + aero.control_accel(delta, scale)
        if np.max(np.abs(resid)) < 1e-12:
            break
        jac = aero.control_accel_jacobian(delta, scale)[:, free]
        step = np.linalg.lstsq(jac, -resid, rcond=None)[0]
        delta[free] = np.clip(delta[free] + step, act.lower[free], act.upper[free])
    return delta


def run(scenario: Scenario, allocator: AllocatorLink, duration_s: float | None = None,
        vehicle: Vehicle | None = None, progress: Callable[[float, float], None] | None = None, *,
        ideal_actuators: bool = False, trim_initial: bool = True, predict_flow_angles: bool = False,
        gains: Gains | None = None, actuator_substeps: int = 20, rk4_substeps: int = 2,
        observer: StepObserver | None = None) -> RunResult:
    """Run one scenario in closed loop with ``allocator`` and return metrics and recorded arrays.

    ``vehicle``: the base vehicle (default: the default vehicle file); the run uses
    ``scenario_vehicle(scenario, vehicle)``, which the caller must also have built the allocator from.
    ``progress(t_s, duration_s)`` is called once per simulated second and at the end.
    ``ideal_actuators``: δ = δ_cmd at once (tests). ``predict_flow_angles``: see ``Predictor``.
    ``actuator_substeps`` must be a multiple of 2·``rk4_substeps`` (RK4 samples the actuator trajectory).
    ``observer``: told of each failure and recorded step (``StepObserver``), e.g. live Rerun telemetry.
    """
    wall0 = time.perf_counter()
    veh = scenario_vehicle(scenario, vehicle)
    duration = scenario.duration_s if duration_s is None else float(duration_s)
    if actuator_substeps % (2 * rk4_substeps):
        raise ValueError(f"actuator_substeps = {actuator_substeps}: must be a multiple of 2·rk4_substeps = "
                         f"{2 * rk4_substeps}")
    ts, N, m = SAMPLE_PERIOD_S, HORIZON_STEPS, veh.m
    n = int(round(duration / ts))
    aero = TruthAero(veh)
    body = RigidBody(aero)
    act = TruthActuators(veh, ts=ts, substeps=actuator_substeps, ideal=ideal_actuators)
    ctrl = FlightController(aero, ts=ts, gains=gains)
    pred = Predictor(aero, ts=ts, k_m=ctrl.gains.k_m, horizon=N, propagate_flow_angles=predict_flow_angles)
    cmd_table = rate_command(ts * np.arange(n + N + 1))
    sample_idx = np.linspace(0, actuator_substeps, 2 * rk4_substeps + 1).round().astype(int)

    rec_t = ts * np.arange(n)
    rec = {key: np.full((n, 3), np.nan) for key in ("omega_m", "omega", "y_des", "intercept", "control_accel")}
    rec_alpha, rec_beta = np.full(n, np.nan), np.full(n, np.nan)
    rec_cmd, rec_defl, rec_rate = (np.full((n, m), np.nan) for _ in range(3))
    rec_prev = np.full((n, N, 3), np.nan)
    rec_ct, rec_call = np.zeros(n), np.zeros(n)
    methods: list[str] = []
    reported: list[tuple[float, Failure]] = []

    failures: dict[int, Failure] = {}
    pending = sorted(scenario.failures, key=lambda tf: tf[0])
    scale = np.ones(m)

    def apply_due(t_now: float) -> None:
        nonlocal scale
        while pending and pending[0][0] <= t_now + 1e-9:
            t_f, failure = pending.pop(0)
            pos = act.apply_failure(failure)
            if failure.kind == FailureKind.LOCKED:
                failure = Failure(surface=failure.surface, kind=failure.kind, position_rad=pos,
                                  loss_fraction=failure.loss_fraction)
            failures[failure.surface] = failure
            scale = effectiveness_scale(failures, m)
            allocator.set_failure(failure)
            reported.append((t_now, failure))
            if observer is not None:
                observer.failure(t_now, failure)

    state = (0.0, 0.0, 0.0, aero.alpha0, 0.0)
    apply_due(0.0)
    if act.floating.any():
        d0 = act.delta.copy()
        d0[act.floating] = np.clip(-aero.alpha0, act.lower, act.upper)[act.floating]
        act.reset(d0)
    if trim_initial:
        act.reset(initial_trim(aero, act, scale))

    unstable, t_unstable, steps = False, None, n
    alloc_time = 0.0
    for k in range(n):
        t_k = rec_t[k]
        if k:
            apply_due(t_k)
        omega = np.array(state[:3])
        alpha, beta = state[3], state[4]
        ident = aero.identify(act.delta, scale)
        out = ctrl.step(cmd_table[k], omega, alpha, beta, ident.intercept)
        preview = pred.preview(cmd_table[k:k + N + 1], out.omega_m, alpha, beta, ident.intercept, out.y_des)
        x_meas = act.state
        demand = Demand(y_des=out.y_des, effectiveness=ident.effectiveness, preview=preview,
                        actuator_state=x_meas, sequence=k)
        c0 = time.perf_counter()
        result = allocator.step(demand)
        call = time.perf_counter() - c0
        alloc_time += call
        command = np.asarray(result.command_rad, dtype=float)
        if command.shape != (m,) or not np.all(np.isfinite(command)):
            raise ValueError(f"allocator command at step {k} = {command!r}: expected {m} finite values")

        rec["omega_m"][k], rec["omega"][k], rec["y_des"][k] = out.omega_m, omega, out.y_des
        rec["intercept"][k], rec["control_accel"][k] = ident.intercept, ident.control_accel
        rec_alpha[k], rec_beta[k] = alpha, beta
        rec_cmd[k], rec_defl[k], rec_rate[k] = command, x_meas[:m], x_meas[m:]
        rec_prev[k] = preview
        rec_ct[k], rec_call[k] = result.compute_time_s, call
        methods.append(result.method)
        if observer is not None:
            observer.step(k, t_k, cmd_table[k], out.omega_m, omega, out.y_des, ident.intercept, ident.control_accel,
                          command, x_meas[:m], result, call)

        traj = act.step(command, alpha)
        g_samples = aero.control_accel(traj[sample_idx], scale)
        state = body.step(state, ts, g_samples)
        if not all(map(math.isfinite, state)) or max(abs(state[0]), abs(state[1]), abs(state[2])) > UNSTABLE_RATE_RAD_S:
            unstable, t_unstable, steps = True, float(t_k + ts), k + 1
            break
        if progress is not None and (k + 1) % 50 == 0:
            progress((k + 1) * ts, duration)
    if progress is not None:
        progress(steps * ts, duration)

    cut = slice(0, steps)
    metrics = compute_metrics(rec_t[cut], rec["omega_m"][cut], rec["omega"][cut], rec_ct[cut], unstable, t_unstable,
                              rec_call[cut])
    wall = time.perf_counter() - wall0
    return RunResult(scenario=scenario, metrics=metrics, t=rec_t[cut], omega_cmd=cmd_table[:n][cut],
                     omega_m=rec["omega_m"][cut], omega=rec["omega"][cut], alpha=rec_alpha[cut], beta=rec_beta[cut],
                     y_des=rec["y_des"][cut], intercept=rec["intercept"][cut],
                     control_accel=rec["control_accel"][cut], command=rec_cmd[cut], deflection=rec_defl[cut],
                     rate=rec_rate[cut], preview=rec_prev[cut], compute_time_s=rec_ct[cut],
                     call_time_s=rec_call[cut], method=tuple(methods), failures=tuple(reported),
                     wall_time_s=wall, sim_time_s=wall - alloc_time)
