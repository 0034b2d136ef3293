"""A JSBSim aircraft as the simulator's truth (``mpca-sim --fdm jsbsim``): the shell around ``jsbsim.FGFDMExec``.

The vehicle file's ``[jsbsim]`` section names the model (an aircraft of the installed ``jsbsim`` package) and the
trim condition; each surface names the property it drives (``mpca.schemas.vehicle``). At construction the model is
copied with its FCS bypassed (``mpca.sim_client.jsbsim_model``) into a temporary directory and loaded from there (the
directory is gone once loaded); the throttles are held at their trim positions.

Units: JSBSim works in ft, lbf, slug; what leaves this module is SI and radians. A surface's property value is
``jsbsim_per_rad · s_i · δ_i`` (s_i = 1 − loss fraction: a LOSS failure makes the model see a smaller deflection).

Trim (``initial_deflection``): steady level flight at ``altitude_m`` and true ``airspeed_m_s``, wings level, gear
up, engines running. Unknowns α, throttle and c, the surfaces at δ_p + c·v with v the pitch row of the vehicle
file's linear effectiveness (the minimum-norm pitch direction; lateral surfaces stay at their preferred
deflections); residuals udot, wdot, qdot; Newton with a finite-difference Jacobian, Broyden updates and a
backtracking line search. Each point is placed through JSBSim's initial conditions (``run_ic``) with the engines
re-initialised at the throttle (InitRunning: steady spools), and evaluated with integration suspended until the FCS
filters that remain (e.g. the F-22's leading-edge flap, subsonic) have settled. JSBSim's own FGTrim is not used: it
trims qdot through the pilot's pitch-trim command, which the bypassed FCS no longer connects, and on the unmodified
f22 it fails ("Trim Failed") at Mach 0.6, 15000 ft and at Mach 1.2, 30000 ft alike. After failures at t = 0, ``trim``
re-zeroes the three angular accelerations with the healthy surfaces (Gauss-Newton, minimum-norm steps on the
identified G, as ``mpca.sim_client.fdm.initial_trim`` does on the analytic vehicle).

Identification (``identify``, eq. 3), from JSBSim itself, every step: with integration suspended and the FCS
channels switched off (so nothing but the algebraic model is evaluated), JSBSim's body angular acceleration
(``accelerations/[pqr]dot-rad_sec2``, which includes ω × Jω and every moment JSBSim sums) is read

* with every allocated surface at zero: a_0 = f_k, what the vehicle does without its surfaces;
* at the measured deflections δ_k three times: JSBSim's α̇ and β̇ come from the previous evaluation's
  accelerations, and what a_0 left in them decays about 100× per evaluation; the third is the reference a_k;
* with one surface moved by h = 1e-4 rad (away from a nearby limit), each followed by a base evaluation that
  restores the accelerations the next one reads: column i of the healthy G = (a_i − a_k) / h;

then g_true(δ_k) = a_k − a_0 and ε = g_true(δ_k) − G_true δ_k (G_true: LOSS columns scaled), as the paper's
on-line identification would report them. The last two evaluations are base ones, so the integration resumes from
accelerations at (state_k, δ_k) (within ~1e-7 rad/s²). 2m + 5 evaluations (~20-40 µs each).
Without the restoring evaluations the α̇ that one perturbation leaves would move the next surface's column by
up to 4 % (the T-38's weak rudder after its elevator, measured).

f(ω, θ) (eq. 1, 4): f_k at the measured ω_k, and for another ω (the predictor's ω̂ over the horizon) the rigid
body's own change, f(ω) = f_k + J⁻¹(ω_k × Jω_k − ω × Jω): JSBSim's rate-damping moments cannot be re-evaluated at
another ω without re-initialising the model, so like θ they are held over the horizon. α and β are held too
(the predictor's ``propagate_flow_angles`` is not available on this FDM).

Flight: per control step ``n = T_s / integration_step_s`` JSBSim steps; before step j the surfaces are set to the
actuator trajectory's position at the end of that step (JSBSim integrates with the accelerations of the previous
evaluation, then evaluates the model at the new state).
"""
from __future__ import annotations

import logging
import math
import re
import tempfile
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from mpca.schemas.vehicle import Vehicle
from mpca.sim_client.aero import Identification
from mpca.sim_client.jsbsim_model import FCS_ACTIVE, passthrough_model, properties_read

log = logging.getLogger("mpca.sim.jsbsim")

FT = 0.3048                      # m per ft
PSF = 47.88025898033584          # Pa per lbf/ft²
PERTURBATION_RAD = 1e-4          # finite-difference step of the identification: well inside one table interval
TRIM_ITERATIONS = 40             # Newton-Broyden steps of the trim (8-15 from the guess below)
TRIM_HALVINGS = 12               # backtracking: a step is halved until the residual shrinks
INITIAL_ALPHA_RAD = 0.05         # trim guess: a few degrees of α, half throttle, surfaces at preferred
INITIAL_THROTTLE = 0.5
TRIM_STEPS = np.array([1e-5, 1e-5, 1e-5])            # finite-difference steps: α (rad), throttle, c (rad)
TRIM_LOWER = np.array([-0.3, 0.0, -1.0])              # α within the tables' usual range; throttle 0..1
TRIM_UPPER = np.array([0.5, 1.0, 1.0])
TRIM_TOLERANCE = np.array([1e-6, 1e-6, 1e-8])         # |udot|, |wdot| (ft/s²), |qdot| (rad/s²) at the trim
RETRIM_ITERATIONS = 10           # Gauss-Newton steps of the angular re-trim after failures at t = 0 (2-3 needed)
RETRIM_RESIDUAL_RAD_S2 = 1e-9    # ... stopped once every axis is below this
SETTLE_AFTER_ZERO = 3            # base evaluations from a_0 to the reference a_k (its leak: 1e-9 rad/s² left)
INERTIA_REFRESH_STEPS = 50      # J for f(ω) re-read once per simulated second (fuel burn moves it < 1e-4 per s)
RATES = ("velocities/p-rad_sec", "velocities/q-rad_sec", "velocities/r-rad_sec")
ACCELERATIONS = ("accelerations/pdot-rad_sec2", "accelerations/qdot-rad_sec2", "accelerations/rdot-rad_sec2")
TRANSLATIONAL = ("accelerations/udot-ft_sec2", "accelerations/vdot-ft_sec2", "accelerations/wdot-ft_sec2")
SETTLE_RUNS = 5000               # evaluations allowed for the FCS filters to settle at a trim point
SETTLED = 1e-12                  # ... settled: no acceleration moves by more than this between evaluations
_NEXT, _AFTER_NEXT = np.array([1, 2, 0]), np.array([2, 0, 1])   # the cross product's index permutations


class JSBSimError(RuntimeError):
    """JSBSim could not load, trim or fly the model; the message says which and where."""


def _jsbsim():
    try:
        import jsbsim
    except ImportError:
        raise JSBSimError("the jsbsim FDM needs the jsbsim package: pip install 'jsbsim>=1.3.3,<1.4'") from None
    return jsbsim


def _quiet_logger(jsbsim):
    """A JSBSim logger that forwards warnings and errors to ``logging`` and drops the banner and load reports."""

    class Logger(jsbsim.FGLogger):
        def __init__(self):
            super().__init__()
            self.level, self.parts = jsbsim.LogLevel.BULK, []

        def set_level(self, level):
            self.level, self.parts = level, []

        def message(self, text):
            self.parts.append(text)

        def file_location(self, filename, line):
            self.parts.append(f"{filename}:{line}: ")

        def format(self, fmt):
            pass

        def flush(self):
            if self.parts and self.level >= jsbsim.LogLevel.WARN:
                log.warning("JSBSim: %s", "".join(self.parts).strip())
            self.parts = []

    return Logger()


class JSBSimFDM:
    """One JSBSim aircraft, trimmed at the vehicle file's condition (module docstring). Deterministic."""

    name = "jsbsim"

    def __init__(self, vehicle: Vehicle, ts: float, actuator_substeps: int):
        cfg = vehicle.jsbsim
        if cfg is None:
            raise ValueError(f"vehicle {vehicle.name!r} has no [jsbsim] section: it cannot fly on the jsbsim FDM")
        steps = round(ts / cfg.integration_step_s)
        if steps < 1 or abs(steps * cfg.integration_step_s - ts) > 1e-12 or actuator_substeps % steps:
            raise ValueError(f"jsbsim.integration_step_s = {cfg.integration_step_s!r}: must divide the {ts:g} s "
                             f"control step into a divisor of its {actuator_substeps} actuator substeps")
        self.vehicle, self.m, self.ts = vehicle, vehicle.m, float(ts)
        self.props = [s.jsbsim_property for s in vehicle.surfaces]
        self.per_rad = np.array([s.jsbsim_per_rad for s in vehicle.surfaces])
        self.lower, self.upper = vehicle.lower_rad, vehicle.upper_rad
        self.stride, self.steps = actuator_substeps // steps, steps
        self.exec = self._load(cfg.model, cfg.integration_step_s)
        # the property nodes' bound accessors (exec[name] looks the name up at every call)
        node = self.exec.get_property_manager().get_node
        self._surface_setters = [node(p).set_double_value for p in self.props]
        self._accel_getters = [node(p).get_double_value for p in ACCELERATIONS]
        self._state_getters = [node(p).get_double_value for p in (*RATES, "aero/alpha-rad", "aero/beta-rad")]
        self._fcs_node = node(FCS_ACTIVE)
        # f(ω) before the first identification: nothing known yet (JSBSim's mass balance runs at the first run)
        self._f_k, self._gyro_k, self._jacobian, self._jacobian_inv = np.zeros(3), np.zeros(3), np.eye(3), np.eye(3)
        self._identified = 0
        self.trim_state: dict | None = None   # α, throttle, Mach, q̄ of the trim (after initial_deflection)

    # ---- set-up ----------------------------------------------------------------------------------------------
    def _load(self, model: str, dt: float):
        jsbsim = _jsbsim()
        jsbsim.set_logger(_quiet_logger(jsbsim))
        root = Path(jsbsim.get_default_root_dir())
        source = root / "aircraft" / model / f"{model}.xml"
        if not source.is_file():
            known = sorted(p.name for p in (root / "aircraft").iterdir() if p.is_dir())
            raise JSBSimError(f"jsbsim.model = {model!r}: no {source}; installed aircraft: {', '.join(known)}")
        original = source.read_text(encoding="utf-8")
        elsewhere = _read_elsewhere(original, root)
        text, removed, dropped, self.throttles = passthrough_model(original, self.props, elsewhere)
        log.info("JSBSim %s: FCS components bypassed: %s; %d that nothing reads dropped", model, ", ".join(removed),
                 len(dropped))
        fdm = jsbsim.FGFDMExec(str(root))
        fdm.set_debug_level(0)
        with tempfile.TemporaryDirectory(prefix="mpca-jsbsim-") as tmp:
            (Path(tmp) / model).mkdir()
            (Path(tmp) / model / f"{model}.xml").write_text(text, encoding="utf-8")
            if not fdm.load_model_with_paths(model, tmp, str(root / "engine"), str(root / "systems")):
                raise JSBSimError(f"JSBSim could not load the pass-through copy of {source}")
        fdm.set_dt(dt)
        return fdm

    def _set_surfaces(self, delta: np.ndarray, scale: np.ndarray | None = None) -> None:
        self._set_values((self.per_rad * (delta if scale is None else scale * delta)).tolist())

    def _set_values(self, values: list[float]) -> None:
        """The surfaces' properties, in their own units."""
        for set_value, value in zip(self._surface_setters, values):
            set_value(value)

    def initial_deflection(self) -> np.ndarray:
        """Trim at the vehicle file's condition (module docstring); returns the trimmed deflections (rad)."""
        cfg = self.vehicle.jsbsim
        pitch = self.vehicle.effectiveness()[1]
        direction = pitch / np.linalg.norm(pitch)
        x = np.array([INITIAL_ALPHA_RAD, INITIAL_THROTTLE, 0.0])
        self.exec.set_trim_status(True)     # kinematic FCS components go straight to their command
        try:
            x, resid = self._newton(x, direction)
        finally:
            self.exec.set_trim_status(False)
        if np.any(np.abs(resid) >= TRIM_TOLERANCE):
            raise JSBSimError(f"{cfg.model} does not trim at {cfg.altitude_m:g} m, {cfg.airspeed_m_s:g} m/s true "
                              f"airspeed: residual [udot, wdot (ft/s²), qdot (rad/s²)] = {resid} at α = "
                              f"{math.degrees(x[0]):.3g} deg, throttle {x[1]:.3g}, surfaces "
                              f"{np.degrees(self._trim_deflection(x[2], direction)).round(2)} deg")
        ex = self.exec
        self.trim_state = {"alpha_rad": float(x[0]), "throttle": float(x[1]), "mach": ex["velocities/mach"],
                           "qbar_pa": ex["aero/qbar-psf"] * PSF}
        return self._trim_deflection(x[2], direction)

    def _newton(self, x: np.ndarray, direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Newton on [α, throttle, c] with a finite-difference Jacobian kept by Broyden updates and a backtracking
        line search inside the bounds; returns the last point and its residual (the model is left there)."""
        resid = self._trim_residual(x, direction)
        jac = self._trim_jacobian(x, resid, direction)
        for _ in range(TRIM_ITERATIONS):
            size = np.max(np.abs(resid) / TRIM_TOLERANCE)
            if size < 1.0:
                break
            full = -np.linalg.lstsq(jac, resid, rcond=None)[0]
            for halving in range(TRIM_HALVINGS):
                new = np.clip(x + full * 0.5 ** halving, TRIM_LOWER, TRIM_UPPER)
                new_resid = self._trim_residual(new, direction)
                if np.max(np.abs(new_resid) / TRIM_TOLERANCE) < size:
                    break
            step, x, before, resid = new - x, new, resid, new_resid
            if halving or not step.any():
                jac = self._trim_jacobian(x, resid, direction)   # the secant was not good enough: a fresh one
            else:
                jac += np.outer(resid - before - jac @ step, step) / (step @ step)
        self._trim_residual(x, direction)
        return x, resid

    def _trim_jacobian(self, x: np.ndarray, resid: np.ndarray, direction: np.ndarray) -> np.ndarray:
        """d[udot, wdot, qdot]/d[α, throttle, c] by one-sided differences pointing inside the bounds."""
        columns = []
        for i, h in enumerate(TRIM_STEPS):
            h = h if x[i] + h <= TRIM_UPPER[i] else -h
            moved = x.copy()
            moved[i] += h
            columns.append((self._trim_residual(moved, direction) - resid) / h)
        return np.column_stack(columns)

    def start_summary(self) -> str:
        """The trim in words (after ``initial_deflection``), for the run's summary."""
        cfg, t = self.vehicle.jsbsim, self.trim_state
        if t is None:
            return f"JSBSim {cfg.model} (not trimmed yet)"
        return (f"JSBSim {cfg.model}, FCS bypassed; trimmed level at {cfg.altitude_m:g} m, {cfg.airspeed_m_s:g} m/s "
                f"(Mach {t['mach']:.2f}, q {t['qbar_pa'] / 1e3:.2f} kPa): alpha {math.degrees(t['alpha_rad']):.2f} deg, "
                f"throttle {t['throttle']:.3f}")

    def _trim_deflection(self, c: float, direction: np.ndarray) -> np.ndarray:
        return np.clip(self.vehicle.preferred_rad + c * direction, self.lower, self.upper)

    def _trim_residual(self, x: np.ndarray, direction: np.ndarray) -> np.ndarray:
        """[udot (ft/s²), wdot (ft/s²), qdot (rad/s²)] in level flight at α = x[0], throttle x[1] and the surfaces
        moved by x[2] rad along ``direction``."""
        return self.place(x[0], x[1], self._trim_deflection(x[2], direction))[[0, 2, 4]]

    def place(self, alpha_rad: float, throttle: float, delta: np.ndarray, beta_rad: float = 0.0,
              omega: np.ndarray = np.zeros(3)) -> np.ndarray:
        """Put the aircraft at the trim altitude and airspeed, wings level with γ = 0, gear up, at α, β, body rates
        ω, the throttle and the surfaces δ (rad), engines running at steady state, the FCS settled; returns
        [udot, vdot, wdot (ft/s²), pdot, qdot, rdot (rad/s²)]."""
        cfg, fdm = self.vehicle.jsbsim, self.exec
        fdm["ic/h-sl-ft"] = cfg.altitude_m / FT
        fdm["ic/vt-fps"] = cfg.airspeed_m_s / FT
        fdm["ic/alpha-rad"] = float(alpha_rad)
        fdm["ic/beta-rad"] = float(beta_rad)
        fdm["ic/gamma-rad"] = 0.0
        for prop, value in zip(("ic/p-rad_sec", "ic/q-rad_sec", "ic/r-rad_sec"), np.asarray(omega, dtype=float)):
            fdm[prop] = float(value)
        fdm["gear/gear-cmd-norm"] = 0.0   # gear up (its kinematic is at its command while trimming)
        fdm.run_ic()
        for prop in self.throttles:
            fdm[prop] = fdm[prop.replace("-pos-", "-cmd-")] = float(throttle)
        self._set_surfaces(delta)
        fdm["propulsion/set-running"] = -1
        return self._settle()

    def _settle(self) -> np.ndarray:
        """Evaluate the model (integration suspended) until what its FCS filters feed it stops changing; returns
        [udot, vdot, wdot (ft/s²), pdot, qdot, rdot (rad/s²)]."""
        fdm, last = self.exec, None
        fdm.suspend_integration()
        try:
            for _ in range(SETTLE_RUNS):
                fdm.run()
                now = np.array([fdm[p] for p in TRANSLATIONAL + ACCELERATIONS])
                if last is not None and np.max(np.abs(now - last)) <= SETTLED:
                    break
                last = now
            else:
                raise JSBSimError(f"the model's accelerations do not settle in {SETTLE_RUNS} evaluations: {now}")
        finally:
            fdm.resume_integration()
        return now

    def trim(self, delta, free, lower, upper, scale) -> np.ndarray:
        delta = np.array(delta, dtype=float)
        for _ in range(RETRIM_ITERATIONS):
            ident = self.identify(delta, scale)          # leaves the model evaluated at delta
            resid = self._f_k + ident.control_accel      # = the angular acceleration a_k
            if not free.any() or np.max(np.abs(resid)) < RETRIM_RESIDUAL_RAD_S2:
                return delta
            jac = (ident.effectiveness * scale)[:, free]
            step = np.linalg.lstsq(jac, -resid, rcond=None)[0]
            delta[free] = np.clip(delta[free] + step, lower[free], upper[free])
        self.identify(delta, scale)
        return delta

    # ---- per step ----------------------------------------------------------------------------------------------
    def measure(self) -> tuple[np.ndarray, float, float]:
        p, q, r, alpha, beta = (get() for get in self._state_getters)
        return np.array([p, q, r]), alpha, beta

    def _evaluate(self) -> tuple[float, float, float]:
        """Body angular acceleration (rad/s²) of the model as it is set, integration suspended."""
        self.exec.run()
        p, q, r = self._accel_getters
        return p(), q(), r()

    def identify(self, delta: np.ndarray, scale: np.ndarray) -> Identification:
        fdm, evaluate = self.exec, self._evaluate
        delta = np.asarray(delta, dtype=float)
        base = self.per_rad * (scale * delta)
        values = base.tolist()
        steps = np.where(delta + PERTURBATION_RAD <= self.upper, PERTURBATION_RAD, -PERTURBATION_RAD)
        moved = (base + self.per_rad * steps).tolist()
        fdm.suspend_integration()
        self._fcs_node.set_double_value(0.0)
        try:
            self._set_values([0.0] * self.m)
            a_0 = evaluate()                    # its α̇ is the state's (the previous step's last evaluations)
            self._set_values(values)
            for _ in range(SETTLE_AFTER_ZERO):  # the α̇, β̇ that a_0 left decay 100x per evaluation
                a_k = evaluate()                # the last one is the reference
            perturbed = []
            for set_value, value, value_moved in zip(self._surface_setters, values, moved):
                set_value(value_moved)
                perturbed.append(evaluate())
                set_value(value)
                evaluate()                      # restores what the next evaluation reads
            evaluate()                          # the integration resumes from these accelerations
        finally:
            self._fcs_node.set_double_value(1.0)
            fdm.resume_integration()
        a_k, a_0 = np.array(a_k), np.array(a_0)
        g = (np.array(perturbed).T - a_k[:, None]) / steps
        self._remember_f(a_0)
        accel = a_k - a_0
        return Identification(effectiveness=g, intercept=accel - (g * scale) @ delta, control_accel=accel)

    def _remember_f(self, f_k: np.ndarray) -> None:
        """f at the measured ω_k, and what f(ω) needs for another ω: J, J⁻¹ and ω_k × Jω_k."""
        self._f_k = f_k
        if self._identified % INERTIA_REFRESH_STEPS == 0:
            self._jacobian = inertia(self.exec)
            self._jacobian_inv = np.linalg.inv(self._jacobian)
        self._identified += 1
        self._gyro_k = _gyro(self.measure()[0], self._jacobian)

    def f(self, omega, alpha, beta) -> np.ndarray:
        return self._f_k + (self._gyro_k - _gyro(np.asarray(omega, dtype=float), self._jacobian)) @ self._jacobian_inv.T

    def advance(self, trajectory: np.ndarray, scale: np.ndarray) -> None:
        for j in range(1, self.steps + 1):
            self._set_surfaces(trajectory[j * self.stride], scale)
            if not self.exec.run():
                raise JSBSimError(f"JSBSim stopped at t = {self.exec.get_sim_time():.3f} s")

    def close(self) -> None:
        self.exec = self._surface_setters = self._accel_getters = self._state_getters = self._fcs_node = None


def _read_elsewhere(xml_text: str, root: Path) -> set[str]:
    """The properties read by the engine, thruster and system files an aircraft file names (JSBSim looks for them in
    the package's engine/ and systems/ directories)."""
    found: set[str] = set()
    for kind, name in re.findall(r"<(engine|thruster|system)\b[^>]*\bfile=[\"']([^\"']+)[\"']", xml_text):
        path = root / ("systems" if kind == "system" else "engine") / name
        path = path if path.suffix == ".xml" else path.with_name(name + ".xml")
        if path.is_file():
            found |= properties_read(ET.fromstring(path.read_text(encoding="utf-8")))
    return found


def inertia(fdm) -> np.ndarray:
    """JSBSim's inertia matrix J (slug ft²) as a plain array (its binding returns a deprecated np.matrix)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PendingDeprecationWarning)
        return np.array(fdm.get_mass_balance().get_J(), dtype=float)


def _gyro(omega: np.ndarray, jacobian: np.ndarray) -> np.ndarray:
    """ω × Jω for ω of shape (..., 3): component i is ω[i+1] h[i+2] − ω[i+2] h[i+1] with h = Jω, indices mod 3
    (np.cross, slicing and fancy indexing are 2-7x slower than ``take`` on these tiny arrays)."""
    h = omega @ jacobian.T
    return omega.take(_NEXT, -1) * h.take(_AFTER_NEXT, -1) - omega.take(_AFTER_NEXT, -1) * h.take(_NEXT, -1)
