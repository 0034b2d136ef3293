"""MPCA: model-predictive dynamic control allocation (paper §III, eq. 8-20).

Each step runs a fixed pipeline:

1. actuator state x_k: the measured one, else the model's prediction from the last command (eq. 7);
2. failures applied to G and the limits (``effectiveness.py``);
3. target calculation from the carried reference state x^r_0 and the preview (``target.py``, eq. 11-13), the
   preview corrected for G's drift since the matrices were last rewritten
   (``target.current_effectiveness_reference``);
4. tracking MPC of that target from x_k (``tracking.py``, eq. 17-20); command u_k = ū_0 + u^r_0;
5. carry x^r_1 as the next step's x^r_0 (eq. 10), the target's positions as the next step's plan δ̂, and predict
   x_{k+1} for the next step's estimate.

Each QP first tries its unconstrained minimiser (``unconstrained_solution`` of each builder; paper §III.E): where
no constraint is active there it is the exact optimum and the back end is not called
(``MPCASettings.unconstrained_first``). A G that has moved past the refresh change is written into the matrices by
:meth:`MPCA.prepare` after the step (or at the start of the next), not during the step that noticed it.

Both QPs are built once and updated; each has its own back end (OSQP by default, or the cvxpy reference). The
tracking QP may instead go to Lemke's method on its LCP form (paper §III.E, ``lcp.py``):
``MPCASettings.tracking_solver = "lcp"``; the target QP stays on OSQP.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from .actuator import ActuatorModel
from .effectiveness import FailureSet, apply_failures, axis_scale, validate_failure
from .horizon import preview_horizon
from .limits import saturation_flags
from .lcp import LcpSolver
from .qp import OsqpSolver, QPBackend, QPSolution
from .settings import MPCASettings, TrackingSolver
from .target import TargetProblem, current_effectiveness_reference
from .tracking import TrackingProblem
from mpca.schemas.contract import AllocationResult, Demand, Failure, FailureKind, SolveStatus

_WORST_FIRST = (SolveStatus.FAILED, SolveStatus.TIME_LIMIT, SolveStatus.MAX_ITER, SolveStatus.INACCURATE,
                SolveStatus.SOLVED)


@dataclass(frozen=True)
class MPCAState:
    """What MPCA carries from one step to the next (besides the solvers' warm starts)."""

    reference_state: np.ndarray | None  # x^r_0 for the next step (eq. 10); None before the first step
    state_estimate: np.ndarray          # the model's prediction of x_{k+1}, used when no measurement comes
    last_command: np.ndarray
    failures: FailureSet = FailureSet()
    planned_positions: np.ndarray | None = None  # δ̂_{k+1..k+N} (N, m): the last target's positions, shifted


class MPCA:
    """Two-stage MPC allocator, an :class:`~mpca.service.allocation.method.AllocationMethod`.

    ``solver_factory()`` makes one :class:`QPBackend` per QP; without it the target QP gets an
    :class:`OsqpSolver` and the tracking QP the back end ``settings.tracking_solver`` names (OSQP, or
    :class:`LcpSolver`: Lemke's method on eq. 21-22, condensed by eliminating the x̄ block)."""

    method = "mpca"

    def __init__(self, vehicle, settings: MPCASettings = MPCASettings(), solver_factory=None):
        self.vehicle = vehicle
        self.settings = settings
        self.model = ActuatorModel.from_vehicle(vehicle, settings.dt_s)
        self.target = TargetProblem(self.model, settings.horizon, settings.target)
        self.tracking = TrackingProblem(self.model, settings.horizon, settings.tracking)
        self._make_solver: Callable[[], QPBackend] = solver_factory if solver_factory is not None \
            else (lambda: OsqpSolver(settings.osqp))
        if solver_factory is None and settings.tracking_solver == TrackingSolver.LCP:
            eliminated = np.arange(self.tracking.x0, self.tracking.ep0)   # x̄_1..x̄_N: fixed by the model rows
            self._make_tracking_solver = lambda: LcpSolver(eliminated, settings.lcp)
        else:
            self._make_tracking_solver = self._make_solver
        self._configured = None  # G, limits and what derives from them, as last written into the QPs
        self._unconstrained_first = settings.unconstrained_first and solver_factory is None
        self.reset()

    def reset(self, actuator_state: np.ndarray | None = None) -> None:
        """Start afresh (a new run): surfaces at rest at their preferred deflections unless told otherwise.
        The solvers are made anew too, so a reset allocator computes exactly what a new one would. Reported
        failures stay in force: they describe the vehicle, not the run (as in MOIC)."""
        self.target_solver, self.tracking_solver = self._make_solver(), self._make_tracking_solver()
        self._solvers_set_up = False
        self._configured = self._time_limit = self._refresh_due = None   # _refresh_due: (G, lower, upper)
        self._limits_for = None   # (failures, G's column factors, lower, upper): see _failed_model
        self._unsent_matrices = {"target": True, "tracking": True}  # matrices written since each back end solved
        m = self.vehicle.m
        x = np.concatenate([self.vehicle.preferred_rad, np.zeros(m)]) if actuator_state is None else actuator_state
        failures = self.state.failures if hasattr(self, "state") else FailureSet()
        self.state = MPCAState(reference_state=None, state_estimate=np.array(x, dtype=float),
                               last_command=np.array(x[:m], dtype=float), failures=failures)
        self.last_target = self.last_tracking = None  # the last usable QPSolutions, for diagnostics

    def prepare(self) -> None:
        """Do now what the next step would otherwise pay: when nothing is configured (after a reset), configure the
        QPs for the vehicle's nominal G and the failures in force, so that a run's first step notes its own G as a
        refresh like any later step (written once its answer is out) instead of deriving every matrix before it;
        set both solvers up on the QPs' matrices and limits (the deadline monitor's warm-up); and write a refresh of
        G that the last step noted (the daemon, once each answer is out)."""
        if self._configured is None:
            v = self.vehicle
            self._write_matrices(*self._failed_model(v.effectiveness(), self.state.state_estimate[:v.m]))
        if self._refresh_due is not None:
            self._write_matrices(*self._refresh_due)
        if not self._solvers_set_up:   # once per pair of back ends (each sets up only once anyway)
            # on the QPs with q = 0: OSQP scales the cost by q, and a set-up on the q the last step left would
            # make a run's numbers depend on what came before it
            self.target_solver.prepare(replace(self.target.qp, q=np.zeros(self.target.qp.n)))
            self.tracking_solver.prepare(replace(self.tracking.qp, q=np.zeros(self.tracking.qp.n)))
            self._solvers_set_up = True

    def follow(self, command_rad: np.ndarray) -> None:
        """Another method answered this step. MPCA keeps its own reference and estimate: the measured actuator
        state of the next demand tells it where the surfaces went."""

    def set_time_limit(self, seconds: float | None) -> None:
        """The wall-clock time the step may spend in the solvers (None: OSQP's configured limit), shared equally
        by the two QPs. The deadline monitor sets it; a QP stopped by it returns its last iterate, projected onto
        the limits, with status TIME_LIMIT."""
        limit = self.settings.osqp.time_limit if seconds is None else 0.5 * seconds
        if limit != self._time_limit:
            self._time_limit = limit
            self.target_solver.update_settings(time_limit=limit)
            self.tracking_solver.update_settings(time_limit=limit)

    def diagnostics(self) -> tuple[np.ndarray | None, tuple[int, int] | None]:
        """(y^r_1, (target, tracking) iterations) of the last usable step: the output the target calculation
        plans one step ahead, y^r_1 = G·δ^r_1 (eq. 10-11, rad/s²); (None, None) before the first."""
        if self.last_target is None or self._configured is None:
            return None, None
        _, x_ref = self.target.unpack(self.last_target.z)
        tracking = 0 if self.last_tracking is None else self.last_tracking.iterations
        return self._configured["g"] @ x_ref[0][:self.vehicle.m], (self.last_target.iterations, tracking)

    def set_failure(self, failure: Failure) -> None:
        validate_failure(failure, self.vehicle.m)
        self.state = replace(self.state, failures=self.state.failures.with_failure(failure))

    def _failed_model(self, effectiveness: np.ndarray, position: np.ndarray):
        """(G, lower, upper) under the failures in force (``apply_failures``). Its column factors and limits are
        ``apply_failures`` of a G of ones; while the failures stay the same object and none floats (a floating
        surface's band follows its position) they are kept from the last step: one product per step, and
        :meth:`_configure` then sees unchanged limits by identity."""
        failures, kept = self.state.failures, self._limits_for
        if kept is None or kept[0] is not failures:
            v = self.vehicle
            factors, lower, upper = apply_failures(np.ones((1, v.m)), v.lower_rad, v.upper_rad, failures, position)
            kept = (failures, factors[0], lower, upper)
            if all(f.kind != FailureKind.FLOATING for f in failures.failures):
                self._limits_for = kept
        return effectiveness * kept[1], kept[2], kept[3]

    def _configure(self, g: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> None:
        """Bring the QP matrices up to date for this step. New limits or failures (or the first step) are written
        now, with this G. A G that has moved by more than the refresh change is only noted: this step keeps the
        matrices it has (the drift correction covers the difference) and the refresh is written by
        :meth:`prepare` once the answer is out, or at the start of the next step if nothing called it; either
        way the next step sees the same matrices, so the numbers do not depend on the shell."""
        c, failures = self._configured, self.state.failures
        unchanged = c is not None and c["failures"] is failures and c["lower"] is lower and c["upper"] is upper
        if not unchanged and (c is None or c["failures"] != failures or (c["lower"] != lower).any()
                              or (c["upper"] != upper).any()):
            self._write_matrices(g, lower, upper)
            return
        if self._refresh_due is not None:
            self._write_matrices(*self._refresh_due)
            c = self._configured
        moved = (g - c["g"]).ravel()
        if moved @ moved > c["refresh_sq"]:   # ‖G − G_used‖ > refresh change × ‖G_used‖ (Frobenius)
            self._refresh_due = (g, lower, upper)

    def _write_matrices(self, g: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> None:
        """Re-derive the matrices and limits from G and the limits, and write them into both QPs."""
        rate = self.model.rate_max_rad_s
        c = {"g": g, "lower": lower, "upper": upper, "failures": self.state.failures, "scale": axis_scale(g),
             "x_lower": np.concatenate([lower, -rate]), "x_upper": np.concatenate([upper, rate])}
        c["limits"] = self.target.tightened_limits(lower, upper)
        c["refresh_sq"] = (self.settings.effectiveness_refresh_change * np.linalg.norm(g)) ** 2
        fixed = np.zeros(self.vehicle.m, dtype=bool)   # surfaces that no longer follow commands
        for f in self.state.failures.failures:
            fixed[f.surface] = f.kind in (FailureKind.LOCKED, FailureKind.FLOATING)
        self.target.configure(g, c["scale"], c["limits"], fixed, self.vehicle.preferred_rad)
        refresh = self._configured is None or self._configured["failures"] != c["failures"]
        self.tracking.configure(g, c["scale"], lower, upper, c["x_lower"], c["x_upper"], refresh)
        self._configured, self._refresh_due = c, None
        self._unsent_matrices = {"target": True, "tracking": True}

    def _reference_start(self, x_k: np.ndarray, x_lower: np.ndarray, x_upper: np.ndarray) -> np.ndarray:
        """x^r_0: carried from the last step (or x_k at the first), projected onto the present limits so that a
        surface that has just failed starts its reference where it now must be; failed surfaces at rest."""
        carried = x_k if self.state.reference_state is None else self.state.reference_state
        start = np.minimum(np.maximum(carried, x_lower), x_upper)
        m = self.vehicle.m
        for f in self.state.failures.failures:
            if f.kind in (FailureKind.LOCKED, FailureKind.FLOATING):
                j = f.surface
                start[j] = min(max(x_k[j], x_lower[j]), x_upper[j])
                start[m + j] = 0.0
        return start

    def step(self, demand: Demand) -> AllocationResult:
        v, model, N = self.vehicle, self.model, self.settings.horizon
        x_k = demand.actuator_state if demand.actuator_state is not None else self.state.state_estimate
        failures = self.state.failures
        g_now, lower, upper = self._failed_model(demand.effectiveness, x_k[:v.m])
        self._configure(g_now, lower, upper)
        c = self._configured
        x_r0 = self._reference_start(x_k, c["x_lower"], c["x_upper"])
        reference = target_reference = preview_horizon(demand.y_des, demand.preview, N)
        if self.settings.effectiveness_drift_correction:   # meet it through G(θ_k), not the refreshed G_used
            plan = self.state.planned_positions
            plan = np.broadcast_to(x_r0[:v.m], (N, v.m)) if plan is None else plan
            target_reference = current_effectiveness_reference(reference, plan, g_now, c["g"])

        self.target.update(x_r0, target_reference)
        exact = self.target.unconstrained_solution() if self._unconstrained_first else None
        target = self._solve("target", exact)
        if target.status == SolveStatus.FAILED:
            return self._hold(demand, g_now, lower, upper, target.status, target.iterations)
        self.last_target = target
        u_ref, x_ref = self.target.unpack(target.z)

        self.tracking.update(x_k - x_r0, x_ref, u_ref)
        exact = self.tracking.unconstrained_solution() if self._unconstrained_first else None
        tracking = self._solve("tracking", exact)
        iterations = target.iterations + tracking.iterations
        status = min(target.status, tracking.status, key=_WORST_FIRST.index)
        if status == SolveStatus.FAILED:
            return self._hold(demand, g_now, lower, upper, status, iterations)
        self.last_tracking = tracking

        command = np.minimum(np.maximum(self.tracking.first_input(tracking.z) + u_ref[0], lower), upper)
        x_next = model.predict(x_k, command)
        plan = np.empty((N, v.m))
        plan[:-1], plan[-1] = x_ref[1:, :v.m], x_ref[-1, :v.m]   # shifted one step, the last held
        self.state = MPCAState(reference_state=x_ref[0], state_estimate=x_next, last_command=command,
                               failures=failures, planned_positions=plan)
        return AllocationResult(
            command_rad=command, unallocated=reference[0] - g_now @ x_next[:v.m],
            saturation=saturation_flags(command, lower, upper, x_next[v.m:], -model.rate_max_rad_s,
                                        model.rate_max_rad_s),
            status=status, iterations=iterations, method=self.method)

    def _solve(self, stage: str, exact: QPSolution | None) -> QPSolution:
        """The stage's unconstrained solution where it is the optimum (``exact``), else its back end's answer;
        matrix values written since the back end last solved go to it with this solve."""
        if exact is not None:
            return exact
        problem, solver = (self.target, self.target_solver) if stage == "target" \
            else (self.tracking, self.tracking_solver)
        changed, self._unsent_matrices[stage] = self._unsent_matrices[stage], False
        return solver.solve(problem.qp, changed)

    def _hold(self, demand: Demand, g, lower, upper, status: SolveStatus, iterations: int) -> AllocationResult:
        """No usable solution: hold the last command (within the present limits)."""
        command = np.clip(self.state.last_command, lower, upper)
        x_k = demand.actuator_state if demand.actuator_state is not None else self.state.state_estimate
        self.state = replace(self.state, state_estimate=self.model.predict(x_k, command), last_command=command)
        return AllocationResult(command_rad=command, unallocated=demand.y_des - g @ command,
                                saturation=saturation_flags(command, lower, upper), status=SolveStatus.FAILED,
                                iterations=iterations, method=self.method)
