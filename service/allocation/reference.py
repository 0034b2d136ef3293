"""Offline reference back end: the same :class:`QuadraticProgram` data solved by cvxpy with Clarabel.

For verification and benchmarks only; never imported on the daemon's step path. The problem is rebuilt from
the builder's current data on every call, so it is always exactly what OSQP was given.
"""
from __future__ import annotations

import cvxpy as cp
import numpy as np
from scipy import sparse

from .qp import INFINITY, QPSolution, QuadraticProgram
from mpca.schemas.contract import SolveStatus

REFERENCE_TOLERANCE = 1e-10  # Clarabel's gap and feasibility tolerances: far tighter than production OSQP
_FINITE = INFINITY / 10


class ReferenceSolver:
    """A :class:`~mpca.service.allocation.qp.QPBackend` for offline verification: an accurate interior-point
    method (Clarabel through cvxpy), from scratch each solve."""

    def prepare(self, qp: QuadraticProgram) -> None:
        """Nothing to set up: each solve builds the cvxpy problem anew from the same data."""

    def update_settings(self, **settings) -> None:
        """Time and iteration limits do not apply to the offline reference."""

    def solve(self, qp: QuadraticProgram, matrices_changed: bool = True) -> QPSolution:
        """Solve from scratch to 1e-10 (``matrices_changed`` is accepted and ignored)."""
        z = cp.Variable(qp.n)
        p_full = (qp.P + sparse.triu(qp.P, k=1).T).tocsc()
        objective = qp.q @ z
        if p_full.nnz:
            objective = 0.5 * cp.quad_form(z, cp.psd_wrap(p_full)) + objective
        a = qp.A.tocsr()
        equal = np.isclose(qp.lb, qp.ub, rtol=0.0, atol=0.0)
        has_ub = (qp.ub < _FINITE) & ~equal
        has_lb = (qp.lb > -_FINITE) & ~equal
        constraints = []
        if equal.any():
            constraints.append(a[equal] @ z == qp.ub[equal])
        if has_ub.any():
            constraints.append(a[has_ub] @ z <= qp.ub[has_ub])
        if has_lb.any():
            constraints.append(a[has_lb] @ z >= qp.lb[has_lb])
        problem = cp.Problem(cp.Minimize(objective), constraints)
        problem.solve(solver=cp.CLARABEL, tol_gap_abs=REFERENCE_TOLERANCE, tol_gap_rel=REFERENCE_TOLERANCE,
                      tol_feas=REFERENCE_TOLERANCE, max_iter=200)
        if problem.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or z.value is None:
            return QPSolution(z=np.full(qp.n, np.nan), y=np.zeros(qp.A.shape[0]), status=SolveStatus.FAILED,
                              iterations=0, objective=float("nan"))
        status = SolveStatus.SOLVED if problem.status == cp.OPTIMAL else SolveStatus.INACCURATE
        iterations = int(problem.solver_stats.num_iters or 0)
        return QPSolution(z=np.array(z.value), y=np.zeros(qp.A.shape[0]), status=status, iterations=iterations,
                          objective=qp.objective(np.array(z.value)))
