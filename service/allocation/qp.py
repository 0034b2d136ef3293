"""Quadratic programs with a fixed sparsity pattern, and their OSQP back end.

Every optimisation problem of the allocator is built once as a :class:`QuadraticProgram`::

    minimise ½ zᵀ P z + qᵀ z   subject to   lb ≤ A z ≤ ub

with P stored as its upper triangle. A builder then only rewrites values in place (q, lb, ub each step; the
values of P and A when G or a failure changes); the pattern never changes, so OSQP is set up once and then
updated (``docs/design.md`` §4). The same data feed every back end, which all follow :class:`QPBackend`: OSQP
here, HiGHS for the LPs (``highs.py``), Lemke's method on the LCP form (``lcp.py``) and the cvxpy + Clarabel
reference (``reference.py``). One builder, several back ends, never a second formulation.
"""
from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Protocol

import numpy as np
import osqp
import osqp.ext_builtin as osqp_ext
from scipy import sparse

from mpca.schemas.contract import SolveStatus

INFINITY = float(osqp.constant("OSQP_INFTY"))  # "no bound", as OSQP spells it (1e30)


@dataclass
class QuadraticProgram:
    """``min ½zᵀPz + qᵀz s.t. lb ≤ Az ≤ ub``; P upper-triangular CSC. Values mutate, the pattern does not."""

    P: sparse.csc_matrix
    q: np.ndarray
    A: sparse.csc_matrix
    lb: np.ndarray
    ub: np.ndarray

    @property
    def n(self) -> int:
        return self.P.shape[0]

    def objective(self, z: np.ndarray) -> float:
        """½zᵀPz + qᵀz with P symmetrised from its upper triangle."""
        pz = self.P @ z + self.P.T @ z - self.P.diagonal() * z
        return float(0.5 * z @ pz + self.q @ z)


def within(values: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> bool:
    """lower ≤ values ≤ upper, every entry (ndarray methods: a few µs less than np.all's wrapper per call)."""
    return bool((values >= lower).all() and (values <= upper).all())


class PatternBuilder:
    """Collect dense blocks into a sparse matrix whose pattern keeps every block entry, zeros included.

    ``add`` returns a key; after ``build``, ``positions[key]`` indexes the block's entries (row-major) in the
    CSC ``data`` array (−1 for entries outside the pattern), so a :class:`RepeatedBlock` can rewrite them.
    """

    def __init__(self, shape: tuple[int, int], upper_triangle: bool = False):
        self.shape = shape
        self.upper_triangle = upper_triangle
        self._rows: list[np.ndarray] = []
        self._cols: list[np.ndarray] = []
        self._vals: list[np.ndarray] = []
        self._count = 0
        self._keys: list[tuple[int, int, np.ndarray]] = []  # (first entry id, count, keep-mask)

    def add(self, row: int, col: int, block, pattern=None) -> int:
        """A dense block; ``pattern`` (bool, block-shaped) limits it to the entries that may ever be nonzero."""
        block = np.atleast_2d(np.asarray(block, dtype=float))
        r, c = np.indices(block.shape)
        r, c = r.ravel() + row, c.ravel() + col
        keep = r <= c if self.upper_triangle else np.ones(r.size, dtype=bool)
        if pattern is not None:
            keep &= np.asarray(pattern, dtype=bool).ravel()
        self._rows.append(r[keep])
        self._cols.append(c[keep])
        self._vals.append(block.ravel()[keep])
        self._keys.append((self._count, int(keep.sum()), keep))
        self._count += int(keep.sum())
        return len(self._keys) - 1

    def add_diagonal(self, row: int, col: int, values) -> int:
        """A diagonal block: only its diagonal enters the pattern."""
        values = np.atleast_1d(np.asarray(values, dtype=float))
        idx = np.arange(values.size)
        self._rows.append(idx + row)
        self._cols.append(idx + col)
        self._vals.append(values.copy())
        self._keys.append((self._count, values.size, None))
        self._count += values.size
        return len(self._keys) - 1

    def build(self) -> tuple[sparse.csc_matrix, list[np.ndarray]]:
        rows = np.concatenate(self._rows) if self._rows else np.zeros(0, int)
        cols = np.concatenate(self._cols) if self._cols else np.zeros(0, int)
        vals = np.concatenate(self._vals) if self._vals else np.zeros(0)
        if len(set(zip(rows.tolist(), cols.tolist()))) != rows.size:
            raise ValueError("overlapping blocks in a sparsity pattern")
        ids = np.arange(1, rows.size + 1, dtype=float)  # entry id + 1, never zero, so none is dropped
        tagged = sparse.csc_matrix((ids, (rows, cols)), shape=self.shape)
        tagged.sort_indices()
        order = tagged.data.astype(int) - 1          # CSC slot k holds entry order[k]
        slot_of_entry = np.empty_like(order)
        slot_of_entry[order] = np.arange(order.size)
        matrix = tagged.copy()
        matrix.data = vals[order]
        positions = []
        for first, count, keep in self._keys:
            slots = slot_of_entry[first:first + count]
            if keep is not None and not keep.all():
                full = np.full(keep.size, -1)
                full[keep] = slots
                slots = full
            positions.append(slots)
        return matrix, positions


class RepeatedBlock:
    """One or more blocks of a matrix that always hold the same values (G in every step of a horizon):
    one vectorised write per update. Entries left out of the pattern (slot −1) are skipped."""

    def __init__(self, slot_arrays: list[np.ndarray]):
        slots = np.concatenate(slot_arrays)
        entry = np.tile(np.arange(slot_arrays[0].size), len(slot_arrays))
        keep = slots >= 0
        self.slots, self.entry = slots[keep], entry[keep]

    def write(self, matrix: sparse.csc_matrix, block: np.ndarray) -> None:
        matrix.data[self.slots] = np.asarray(block, dtype=float).ravel()[self.entry]


@dataclass(frozen=True)
class QPSolution:
    """Primal ``z``, dual ``y`` (one per row of A; zeros where a back end does not report them)."""

    z: np.ndarray
    y: np.ndarray
    status: SolveStatus
    iterations: int
    objective: float


class QPBackend(Protocol):
    """What a QP back end does for a builder: set up on a problem's pattern, then solve it as its values change."""

    def prepare(self, qp: QuadraticProgram) -> None:
        """Set up on ``qp`` now if not yet done (factorisations, models), so the next solve pays no set-up."""

    def solve(self, qp: QuadraticProgram, matrices_changed: bool = True) -> QPSolution:
        """Push the new vectors (and matrix values if ``matrices_changed``) and solve, warm where it can."""

    def update_settings(self, **settings) -> None:
        """Change settings between solves (the deadline monitor's ``time_limit``); unknown ones are ignored
        by back ends that have no such setting."""


@dataclass(frozen=True)
class OsqpSettings:
    """OSQP settings for the step path. Each field goes to OSQP under its own name, so OSQP itself refuses
    an unknown one.

    Termination is absolute only (eps_rel = 0): a relative test scales with the largest gradient term, which
    in an infeasible target is the slack penalty, and then lets the commands drift by tenths of a degree.
    1e-5 keeps the first command within 0.05 deg of the 1e-10 reference (tools/verify_offline.py).
    """

    eps_abs: float = 1e-5
    eps_rel: float = 0.0
    max_iter: int = 4000
    time_limit: float = 1e10        # s, OSQP's "no limit"; the deadline monitor sets it inside the step budget
    polishing: bool = False         # measured: exact when it works, but +40 % time per step
    check_termination: int = 5      # each check costs about an iteration; warm starts converge in 5-30
    adaptive_rho: bool = True
    adaptive_rho_interval: int = 25  # iterations, not OSQP's default (a fraction of setup time): deterministic
    scaling: int = 1                # one Ruiz pass: matrix updates rescale, 10 passes cost 2× the update
    rho: float = 0.1
    alpha: float = 1.6
    warm_starting: bool = True
    verbose: bool = False


_OSQP_STATUS = {
    osqp.SolverStatus.OSQP_SOLVED: SolveStatus.SOLVED,
    osqp.SolverStatus.OSQP_SOLVED_INACCURATE: SolveStatus.INACCURATE,
    osqp.SolverStatus.OSQP_MAX_ITER_REACHED: SolveStatus.MAX_ITER,
    osqp.SolverStatus.OSQP_TIME_LIMIT_REACHED: SolveStatus.TIME_LIMIT,
}


class OsqpSolver:
    """OSQP back end: set up on the first solve, then only updated (vectors always, matrix values on request),
    warm-started from its own last solution.

    It drives OSQP's compiled solver (``osqp.ext_builtin``, the layer under OSQP's Python wrapper) directly: the
    wrapper's ``update``/``solve`` keep a copy for derivatives and rebuild the result object each call, about
    0.1 ms per solve here (measured), a third of a whole step."""

    def __init__(self, settings: OsqpSettings = OsqpSettings()):
        self.settings = settings
        self._solver = None
        self._settings = osqp_ext.OSQPSettings()
        osqp_ext.osqp_set_default_settings(self._settings)
        for f in fields(settings):   # OSQP's own settings object refuses a name it does not know
            setattr(self._settings, f.name, getattr(settings, f.name))

    def solve(self, qp: QuadraticProgram, matrices_changed: bool = True) -> QPSolution:
        """Solve, after pushing the new vectors (and matrix values if ``matrices_changed``).

        OSQP starts from its previous primal and dual solution. We measured that better than the previous
        solution shifted one step along the horizon (target QP: 10 iterations against 25, closed loop T2-6)."""
        if self._solver is None:
            self.prepare(qp)
        else:
            self._solver.update_data_vec(q=qp.q, l=qp.lb, u=qp.ub)
            if matrices_changed:
                self._solver.update_data_mat(P_x=qp.P.data, P_i=None, A_x=qp.A.data, A_i=None)
        self._solver.solve()
        info = self._solver.info
        status = _OSQP_STATUS.get(info.status_val, SolveStatus.FAILED)
        z, y = np.array(self._solver.solution.x), np.array(self._solver.solution.y)
        if status != SolveStatus.FAILED and not np.all(np.isfinite(z)):
            status = SolveStatus.FAILED
        return QPSolution(z=z, y=y, status=status, iterations=int(info.iter), objective=float(info.obj_val))

    def prepare(self, qp: QuadraticProgram) -> None:
        """Set OSQP up on ``qp`` (scaling and the first factorisation) unless it already is."""
        if self._solver is not None:
            return
        m, n = qp.A.shape
        self._solver = osqp_ext.OSQPSolver(osqp_ext.CSC(qp.P.astype(float)), qp.q.astype(float),
                                           osqp_ext.CSC(qp.A.astype(float)), np.maximum(qp.lb, -INFINITY),
                                           np.minimum(qp.ub, INFINITY), m, n, self._settings)
        self._solver.update_rho(self.settings.rho)   # as OSQP's wrapper does after set-up

    def update_settings(self, **settings) -> None:
        """Change settings between solves (e.g. ``time_limit``, ``max_iter`` from the deadline monitor)."""
        for name, value in settings.items():
            setattr(self._settings, name, value)
        if self._solver is not None:
            self._solver.update_settings(self._settings)
