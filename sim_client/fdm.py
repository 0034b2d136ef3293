"""The simulator's truth vehicle behind one interface: the flight dynamics model (FDM) the closed loop flies.

The loop (``mpca.sim_client.loop``) owns the actuators (``mpca.sim_client.actuators``: second order, rate and position
limits), the flight controller, the predictor and the allocator link; an FDM owns everything between the surface
deflections and the measured body rates. Per control step k the loop calls, in this order::

    ω, α, β = fdm.measure()                       the sensed state at t_k
    ident   = fdm.identify(δ_k, s)                healthy G (3×m), ε and g_true(δ_k) at θ_k (eq. 3)
    f       = fdm.f(ω, α, β)                      the controller's and predictor's f(ω, θ) (eq. 1, 4)
    fdm.advance(traj, s)                          fly t_k → t_k+1 with the surfaces at traj (actuator substeps)

and once at the start ``fdm.initial_deflection()`` (where the surfaces are before any failure) and
``fdm.trim(δ, free, lower, upper, s)`` (the deflections that trim the vehicle, moving only ``free`` surfaces).
``s`` is the per-surface LOSS scale (1 − loss fraction; ``mpca.sim_client.aero.effectiveness_scale``).

Implementations: :class:`AnalyticFDM` (the project's own vehicle: ``mpca.sim_client.aero`` and ``rigid_body``) and
``mpca.sim_client.jsbsim_fdm.JSBSimFDM`` (a JSBSim aircraft). :func:`make_fdm` builds one by name.
"""
from __future__ import annotations

from typing import Protocol

import numpy as np

from mpca.schemas.vehicle import Vehicle
from mpca.sim_client.aero import Identification, TruthAero
from mpca.sim_client.rigid_body import RigidBody

FDM_NAMES = ("analytic", "jsbsim")
TRIM_RESIDUAL_RAD_S2 = 1e-12   # initial_trim stops once every axis of the residual acceleration is below this


class FlightDynamics(Protocol):
    """What the closed loop needs from the truth vehicle (module docstring for the call order); SI, rad."""

    name: str

    def initial_deflection(self) -> np.ndarray:
        """(m,) deflections at t = 0 before any failure is applied (rad)."""

    def trim(self, delta: np.ndarray, free: np.ndarray, lower: np.ndarray, upper: np.ndarray,
             scale: np.ndarray) -> np.ndarray:
        """(m,) deflections near ``delta`` that zero the angular acceleration, moving only ``free`` surfaces."""

    def measure(self) -> tuple[np.ndarray, float, float]:
        """ω (3,) rad/s, α and β (rad) now."""

    def identify(self, delta: np.ndarray, scale: np.ndarray) -> Identification:
        """Healthy G (3, m) rad/s² per rad, ε (3,) and g_true(δ) (3,) rad/s² at the present state and ``delta``."""

    def f(self, omega: np.ndarray, alpha, beta) -> np.ndarray:
        """f(ω, θ) in rad/s², (..., 3) for ω of shape (..., 3): the acceleration the surfaces do not make."""

    def advance(self, trajectory: np.ndarray, scale: np.ndarray) -> None:
        """Fly one control step; ``trajectory`` (n + 1, m) holds δ at the actuator substeps t_k + j·T_s/n."""

    def close(self) -> None:
        """Release what the model holds (files, native objects)."""


def initial_trim(aero: TruthAero, delta: np.ndarray, free: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                 scale: np.ndarray, iterations: int = 10) -> np.ndarray:
    """Deflections that zero the acceleration at ω = 0, α = α_0, β = 0, moving only ``free`` surfaces.

    Gauss-Newton with the minimum-norm step on the truth g (failures applied), clipped to the limits; starts from
    ``delta``. Returns the (m,) deflection; the residual is left if the limits bind.
    """
    delta = np.array(delta, dtype=float)
    if not free.any():
        return delta
    f0 = aero.f(np.zeros(3), aero.alpha0, 0.0)
    for _ in range(iterations):
        resid = f0 + aero.control_accel(delta, scale)
        if np.max(np.abs(resid)) < TRIM_RESIDUAL_RAD_S2:
            break
        jac = aero.control_accel_jacobian(delta, scale)[:, free]
        step = np.linalg.lstsq(jac, -resid, rcond=None)[0]
        delta[free] = np.clip(delta[free] + step, lower[free], upper[free])
    return delta


class AnalyticFDM:
    """The project's own vehicle (``mpca.sim_client.aero``, ``rigid_body``): pure and deterministic.

    State [p, q, r, α, β] from ω = 0, α = α_0, β = 0; each step RK4 with ``rk4_substeps`` substeps, the surface
    acceleration sampled from the actuator trajectory at t, t + h/2 and t + h of each substep.
    """

    name = "analytic"

    def __init__(self, vehicle: Vehicle, ts: float, actuator_substeps: int, rk4_substeps: int = 2):
        if actuator_substeps % (2 * rk4_substeps):
            raise ValueError(f"actuator_substeps = {actuator_substeps}: must be a multiple of 2·rk4_substeps = "
                             f"{2 * rk4_substeps}")
        self.aero = TruthAero(vehicle)
        self.body = RigidBody(self.aero)
        self.ts = float(ts)
        self.alpha0, self.z_alpha, self.y_beta = self.aero.alpha0, self.aero.z_alpha, self.aero.y_beta
        self.preferred = vehicle.preferred_rad
        self.state = (0.0, 0.0, 0.0, self.aero.alpha0, 0.0)
        self.sample_idx = np.linspace(0, actuator_substeps, 2 * rk4_substeps + 1).round().astype(int)

    def initial_deflection(self) -> np.ndarray:
        return self.preferred.copy()

    def trim(self, delta, free, lower, upper, scale) -> np.ndarray:
        return initial_trim(self.aero, delta, free, lower, upper, scale)

    def measure(self) -> tuple[np.ndarray, float, float]:
        return np.array(self.state[:3]), self.state[3], self.state[4]

    def identify(self, delta: np.ndarray, scale: np.ndarray) -> Identification:
        return self.aero.identify(delta, scale)

    def f(self, omega, alpha, beta) -> np.ndarray:
        return self.aero.f(omega, alpha, beta)

    def advance(self, trajectory: np.ndarray, scale: np.ndarray) -> None:
        g_samples = self.aero.control_accel(trajectory[self.sample_idx], scale)
        self.state = self.body.step(self.state, self.ts, g_samples)

    def close(self) -> None:
        pass


def has_flow_model(fdm) -> bool:
    """Whether ``fdm`` offers the small-angle flow model (α0, Z_α, Y_β) that lets the predictor propagate α and β
    along the horizon (the analytic FDM does; JSBSim's tables do not reduce to it)."""
    return hasattr(fdm, "z_alpha")


def make_fdm(name: str, vehicle: Vehicle, ts: float, actuator_substeps: int, rk4_substeps: int = 2):
    """The FDM called ``name`` (one of :data:`FDM_NAMES`) for ``vehicle``; ``rk4_substeps``: analytic only."""
    if name == "analytic":
        return AnalyticFDM(vehicle, ts, actuator_substeps, rk4_substeps)
    if name == "jsbsim":
        from mpca.sim_client.jsbsim_fdm import JSBSimFDM   # jsbsim is imported only when it flies
        return JSBSimFDM(vehicle, ts, actuator_substeps)
    raise ValueError(f"unknown FDM {name!r}; expected one of {FDM_NAMES}")
