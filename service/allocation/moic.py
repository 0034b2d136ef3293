"""MOIC: mixed optimisation with intercept correction, the paper's static baseline (eq. 5).

.. math::

    \\min_δ \\; \\|y_{des} − Gδ\\|_1 + λ\\|W_p(δ − δ_p)\\|_1
    \\quad \\text{s.t.} \\quad \\bar δ_{min}(k) ≤ δ ≤ \\bar δ_{max}(k)

with the rate-limited box of paper §II, ``δ̄_min(k) = max(δ_min, δ_cmd(k−1) − δ̇_max T_s)`` and
``δ̄_max(k) = min(δ_max, δ_cmd(k−1) + δ̇_max T_s)``. As an LP in z = [δ (m); s (3); t (m)]::

    min 1ᵀs + λ1ᵀt   s.t.  Gδ + s ≥ y,  Gδ − s ≤ y,  W_pδ − t ≤ W_pδ_p,  W_pδ + t ≥ W_pδ_p,  δ̄_min ≤ δ ≤ δ̄_max

When a failure shrinks a surface's limits beyond what its rate allows in one step (the box would be empty),
the box of that surface is the new position band: the surface cannot follow anyway.
"""
from __future__ import annotations

import numpy as np
from scipy import sparse

from .highs import HighsSolver
from .qp import INFINITY, PatternBuilder, QuadraticProgram, RepeatedBlock
from .settings import MOICSettings
from .static import StaticAllocator, rate_limited_box  # noqa: F401  (rate_limited_box: public here too)
from mpca.schemas.contract import SAMPLE_PERIOD_S, USABLE, SolveStatus


class MOICProblem:
    """Builder of the eq. 5 LP; ``update`` rewrites its values in place."""

    def __init__(self, m: int, settings: MOICSettings):
        self.m = m
        self.settings = settings
        n = 2 * m + 3
        self.delta, self.s, self.t = slice(0, m), slice(m, m + 3), slice(m + 3, n)
        w = settings.preferred_weight * np.eye(m)
        a = PatternBuilder((6 + 3 * m, n))
        g_upper = a.add(0, 0, np.ones((3, m)))
        a.add(0, m, np.eye(3))
        g_lower = a.add(3, 0, np.ones((3, m)))
        a.add(3, m, -np.eye(3))
        a.add_diagonal(6, 0, np.diag(w))
        a.add_diagonal(6, m + 3, -np.ones(m))
        a.add_diagonal(6 + m, 0, np.diag(w))
        a.add_diagonal(6 + m, m + 3, np.ones(m))
        a.add_diagonal(6 + 2 * m, 0, np.ones(m))
        matrix, slots = a.build()
        self._g_block = RepeatedBlock([slots[g_upper], slots[g_lower]])
        q = np.concatenate([np.zeros(m), np.ones(3), settings.lam * np.ones(m)])
        self.qp = QuadraticProgram(P=sparse.csc_matrix((n, n)), q=q, A=matrix,
                                   lb=np.full(matrix.shape[0], -INFINITY), ub=np.full(matrix.shape[0], INFINITY))
        self.dynamic_slots = self._g_block.slots
        self._g = None

    def update(self, g: np.ndarray, y: np.ndarray, box_lower: np.ndarray, box_upper: np.ndarray,
               preferred: np.ndarray) -> bool:
        """Write this step's data; returns True when the matrix values changed (G differs from last time)."""
        m, qp = self.m, self.qp
        changed = self._g is None or not np.array_equal(g, self._g)
        if changed:
            self._g_block.write(qp.A, g)
            self._g = g.copy()
        wp = self.settings.preferred_weight * preferred
        qp.lb[0:3], qp.ub[0:3] = y, INFINITY
        qp.lb[3:6], qp.ub[3:6] = -INFINITY, y
        qp.lb[6:6 + m], qp.ub[6:6 + m] = -INFINITY, wp
        qp.lb[6 + m:6 + 2 * m], qp.ub[6 + m:6 + 2 * m] = wp, INFINITY
        qp.lb[6 + 2 * m:], qp.ub[6 + 2 * m:] = box_lower, box_upper
        return changed


class MOIC(StaticAllocator):
    """Static allocator of eq. 5 (HiGHS by default; any LP back end with ``solve(qp, changed)``)."""

    method = "moic"

    def __init__(self, vehicle, settings: MOICSettings = MOICSettings(), dt_s: float = SAMPLE_PERIOD_S, solver=None):
        super().__init__(vehicle, dt_s)
        self.settings = settings
        self.problem = MOICProblem(vehicle.m, settings)
        self.solver = solver if solver is not None else HighsSolver(self.problem.dynamic_slots)
        self.last_solution = None  # the LP solution of the last step, for diagnostics

    def _allocate(self, g, y, preferred, box_lower, box_upper):
        """The eq. 5 LP in the box; no usable solution: the previous command (status FAILED)."""
        changed = self.problem.update(g, y, box_lower, box_upper, preferred)
        solution = self.last_solution = self.solver.solve(self.problem.qp, changed)
        if solution.status in USABLE:
            return solution.z[self.problem.delta], solution.status, solution.iterations
        return self.previous_command, SolveStatus.FAILED, solution.iterations
