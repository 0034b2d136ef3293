"""HiGHS back end for linear programs held as a :class:`QuadraticProgram` with P = 0.

Set up once (``passModel``); each later solve changes row bounds, costs and the values of the A entries that
the builder marks as changing, and HiGHS re-solves from its previous basis (dual simplex warm start).
"""
from __future__ import annotations

import highspy
import numpy as np

from .qp import INFINITY, QPSolution, QuadraticProgram
from mpca.schemas.contract import SolveStatus


class HighsSolver:
    """A :class:`~mpca.service.allocation.qp.QPBackend` for LPs (P = 0): HiGHS, keeping the model and basis
    between steps."""

    def __init__(self, dynamic_slots: np.ndarray | None = None):
        self.dynamic_slots = dynamic_slots  # slots of A.data that may change between solves; None = all
        self._highs: highspy.Highs | None = None

    def prepare(self, qp: QuadraticProgram) -> None:
        """Pass the model to HiGHS now unless done (otherwise the first solve does)."""
        if self._highs is None:
            self._setup(qp)

    def update_settings(self, **settings) -> None:
        """The deadline monitor's ``time_limit`` and ``max_iter`` do not apply: an LP of a few dozen rows
        takes a few simplex iterations from the last basis (MOIC is the fallback and always runs to its end)."""

    def _setup(self, qp: QuadraticProgram) -> None:
        h = highspy.Highs()
        h.setOptionValue("output_flag", False)
        h.setOptionValue("presolve", "off")   # a few dozen rows: presolve costs more than it saves
        lp = highspy.HighsLp()
        lp.num_col_, lp.num_row_ = qp.n, qp.A.shape[0]
        lp.col_cost_ = qp.q
        lp.col_lower_ = np.full(qp.n, -highspy.kHighsInf)
        lp.col_upper_ = np.full(qp.n, highspy.kHighsInf)
        lp.row_lower_, lp.row_upper_ = self._bounds(qp)
        lp.a_matrix_.format_ = highspy.MatrixFormat.kColwise
        lp.a_matrix_.start_ = qp.A.indptr
        lp.a_matrix_.index_ = qp.A.indices
        lp.a_matrix_.value_ = qp.A.data
        h.passModel(lp)
        self._rows = np.arange(qp.A.shape[0], dtype=np.int32)
        self._cols = np.arange(qp.n, dtype=np.int32)
        cols_of_slot = np.repeat(np.arange(qp.n), np.diff(qp.A.indptr))
        slots = np.arange(qp.A.nnz) if self.dynamic_slots is None else self.dynamic_slots
        self._coeff = [(int(qp.A.indices[s]), int(cols_of_slot[s]), int(s)) for s in slots]
        self._highs = h

    @staticmethod
    def _bounds(qp: QuadraticProgram) -> tuple[np.ndarray, np.ndarray]:
        lb = np.where(qp.lb <= -INFINITY / 10, -highspy.kHighsInf, qp.lb)
        ub = np.where(qp.ub >= INFINITY / 10, highspy.kHighsInf, qp.ub)
        return lb, ub

    def solve(self, qp: QuadraticProgram, matrices_changed: bool = True) -> QPSolution:
        """Solve from HiGHS's previous basis (its warm start)."""
        if qp.P.nnz:
            raise ValueError("HighsSolver solves linear programs only (P must be empty)")
        if self._highs is None:
            self._setup(qp)
        else:
            h = self._highs
            lb, ub = self._bounds(qp)
            h.changeRowsBounds(self._rows.size, self._rows, lb, ub)
            h.changeColsCost(self._cols.size, self._cols, qp.q)
            if matrices_changed:
                data = qp.A.data
                for row, col, slot in self._coeff:
                    h.changeCoeff(row, col, data[slot])
        h = self._highs
        h.run()
        model_status = h.getModelStatus()
        if model_status != highspy.HighsModelStatus.kOptimal:
            return QPSolution(z=np.full(qp.n, np.nan), y=np.zeros(qp.A.shape[0]), status=SolveStatus.FAILED,
                              iterations=int(h.getInfo().simplex_iteration_count), objective=float("nan"))
        z = np.array(h.getSolution().col_value)
        return QPSolution(z=z, y=np.array(h.getSolution().row_dual), status=SolveStatus.SOLVED, iterations=int(h.getInfo().simplex_iteration_count),
                          objective=float(h.getInfo().objective_function_value))
