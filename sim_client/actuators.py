"""Truth actuators: constrained second-order surfaces (paper Fig. 3, §III.A eq. 6; docs/design.md §3).

Per surface i, with the command held over the control step (zero-order hold)::

    δ̈ = ωn² (sat_pos(δ_cmd) − δ) − 2 ζ ωn δ̇,     |δ̇| ≤ δ̇_max,     δ_min ≤ δ ≤ δ_max

integrated on a fine fixed substep h (default 1 ms, 20 per 20 ms step). Each substep is the exact zero-order-hold
solution of the linear system (so, inside the limits, the truth equals the allocator's own exact discretisation),
followed by the saturations of Fig. 3: a rate beyond ±δ̇_max is clipped (the position then advances with the
trapezoid of the old and clipped rates), and a position beyond a limit is held at the limit with any outward rate
zeroed. The whole step is first computed in one vectorised shot over surfaces and substeps; only the surfaces
whose linear trajectory would cross a limit are re-integrated substep by substep with the saturations.

Failures (paper §I, §IV.B; FailureKind of schemas/contract.py):
LOCKED stays exactly at its position from the failure on (rate 0); LOSS moves normally (the loss is in the aero);
FLOATING ignores the command and tracks −α (clipped to its limits) with its own second-order lag.

``ideal=True`` gives ideal actuators for tests: δ = δ_cmd at once (no dynamics, no limits), δ̇ reported as 0;
LOCKED and FLOATING (δ = −α at once) still apply.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.linalg import expm

from mpca.schemas.contract import SAMPLE_PERIOD_S, Failure, FailureKind
from mpca.schemas.vehicle import Vehicle

_TOL = 1e-12


class TruthActuators:
    """The m truth actuators of a vehicle; state x = [δ (m); δ̇ (m)] in rad and rad/s."""

    def __init__(self, vehicle: Vehicle, ts: float = SAMPLE_PERIOD_S, substeps: int = 20, ideal: bool = False):
        if substeps < 1:
            raise ValueError(f"substeps = {substeps!r}: must be ≥ 1")
        self.m = vehicle.m
        self.ts = float(ts)
        self.substeps = int(substeps)
        self.h = self.ts / self.substeps
        self.ideal = bool(ideal)
        self.lower = vehicle.lower_rad
        self.upper = vehicle.upper_rad
        self.rate_max = vehicle.rate_max_rad_s
        zeta, wn = vehicle.zeta, vehicle.omega_n_rad_s
        # Exact ZOH of one substep per surface, from the augmented matrix [[A, B], [0, 0]] (eq. 6-7), then powers
        # j = 1..n so that x(t_k + j h) = Φ_j x(t_k) + Γ_j u for the whole step at once.
        one = np.empty((self.m, 3, 3))
        for i in range(self.m):
            aug = np.array([[0.0, 1.0, 0.0], [-wn[i] ** 2, -2.0 * zeta[i] * wn[i], wn[i] ** 2], [0.0, 0.0, 0.0]])
            one[i] = expm(aug * self.h)
        powers = np.empty((self.substeps, self.m, 3, 3))
        acc = np.broadcast_to(np.eye(3), (self.m, 3, 3)).copy()
        for j in range(self.substeps):
            acc = acc @ one
            powers[j] = acc
        # (n, m) coefficient arrays: pos_j = P00 δ + P01 δ̇ + G0 u, rate_j = P10 δ + P11 δ̇ + G1 u
        self._p00, self._p01, self._g0 = powers[:, :, 0, 0], powers[:, :, 0, 1], powers[:, :, 0, 2]
        self._p10, self._p11, self._g1 = powers[:, :, 1, 0], powers[:, :, 1, 1], powers[:, :, 1, 2]
        self._one = one[:, :2, :].tolist()  # (m, 2, 3) single-substep map for the saturated re-integration
        self.delta = vehicle.preferred_rad.copy()
        self.rate = np.zeros(self.m)
        self.locked = np.zeros(self.m, dtype=bool)
        self.lock_position = np.zeros(self.m)
        self.floating = np.zeros(self.m, dtype=bool)
        self._traj = np.empty((self.substeps + 1, self.m))

    @property
    def state(self) -> np.ndarray:
        """x = [δ; δ̇] (2m,), a fresh array."""
        return np.concatenate([self.delta, self.rate])

    def reset(self, delta: np.ndarray, rate: np.ndarray | None = None) -> None:
        """Set the state (failures are kept; a locked surface stays where it is locked)."""
        self.delta = np.array(delta, dtype=float).reshape(self.m)
        self.rate = np.zeros(self.m) if rate is None else np.array(rate, dtype=float).reshape(self.m)
        self.delta[self.locked] = self.lock_position[self.locked]
        self.rate[self.locked] = 0.0

    def apply_failure(self, failure: Failure) -> float:
        """Apply a failure to the truth at once; return the LOCKED position used (rad), else the current δ.

        LOCKED with a NaN ``position_rad`` locks the surface where it is; a given position is taken at once
        (an idealisation: the surface is placed there). FailureKind.NONE restores a healthy actuator.
        """
        i = int(failure.surface)
        if not 0 <= i < self.m:
            raise ValueError(f"failure.surface = {failure.surface!r}: the vehicle has surfaces 0..{self.m - 1}")
        self.locked[i] = self.floating[i] = False
        if failure.kind == FailureKind.LOCKED:
            pos = float(failure.position_rad)
            if math.isnan(pos):
                pos = float(self.delta[i])
            elif not self.lower[i] - _TOL <= pos <= self.upper[i] + _TOL:
                raise ValueError(f"failure.position_rad = {pos!r}: outside surface {i}'s limits "
                                 f"[{self.lower[i]:.6g}, {self.upper[i]:.6g}] rad")
            self.locked[i] = True
            self.lock_position[i] = pos
            self.delta[i] = pos
            self.rate[i] = 0.0
            return pos
        if failure.kind == FailureKind.FLOATING:
            self.floating[i] = True
        return float(self.delta[i])

    def step(self, command: np.ndarray, alpha: float = 0.0) -> np.ndarray:
        """Advance one control step with ``command`` held (ZOH); α (rad) drives FLOATING surfaces.

        Returns the positions at the substep instants t_k + j·h, j = 0..n, shape (n + 1, m); the returned
        array is reused by the next call (copy it to keep it).
        """
        traj = self._traj
        traj[0] = self.delta
        if self.ideal:
            u = np.array(command, dtype=float)
            if self.floating.any():
                u[self.floating] = -alpha
            u[self.locked] = self.lock_position[self.locked]
            traj[1:] = u
            self.delta = u
            self.rate = np.zeros(self.m)
            return traj
        u = np.clip(command, self.lower, self.upper)  # sat_pos of Fig. 3
        if self.floating.any():
            u[self.floating] = np.clip(-alpha, self.lower, self.upper)[self.floating]
        d0, v0 = self.delta, self.rate
        pos = self._p00 * d0 + self._p01 * v0 + self._g0 * u
        vel = self._p10 * d0 + self._p11 * v0 + self._g1 * u
        bad = ((pos > self.upper + _TOL) | (pos < self.lower - _TOL) | (np.abs(vel) > self.rate_max + _TOL)).any(axis=0)
        bad &= ~self.locked
        np.clip(pos, self.lower, self.upper, out=traj[1:])  # only rounding (≤ _TOL) is clipped here
        new_rate = np.clip(vel[-1], -self.rate_max, self.rate_max)
        for i in np.flatnonzero(bad):
            traj[1:, i], new_rate[i] = self._saturated(i, float(d0[i]), float(v0[i]), float(u[i]))
        if self.locked.any():
            traj[:, self.locked] = self.lock_position[self.locked]
            new_rate[self.locked] = 0.0
        self.delta = traj[-1].copy()
        self.rate = new_rate
        return traj

    def _saturated(self, i: int, d: float, v: float, u: float) -> tuple[np.ndarray, float]:
        """Substep-by-substep integration of surface i with the rate and position saturations of Fig. 3."""
        (a00, a01, b0), (a10, a11, b1) = self._one[i]
        lo, hi, rmax, h = float(self.lower[i]), float(self.upper[i]), float(self.rate_max[i]), self.h
        out = np.empty(self.substeps)
        for j in range(self.substeps):
            dn = a00 * d + a01 * v + b0 * u
            vn = a10 * d + a11 * v + b1 * u
            if vn > rmax:
                vn = rmax
                dn = d + 0.5 * h * (v + vn)
            elif vn < -rmax:
                vn = -rmax
                dn = d + 0.5 * h * (v + vn)
            if dn > hi:
                dn, vn = hi, min(vn, 0.0)
            elif dn < lo:
                dn, vn = lo, max(vn, 0.0)
            out[j] = dn
            d, v = dn, vn
        return out, v
