"""Lemke's complementary pivoting method for ``w − M z = q, w, z ≥ 0, wᵀz = 0`` (paper §III.E).

The auxiliary problem is ``w = q + M z + d z₀`` with covering vector d > 0 in the coordinates of the starting
basis, the lexicographic minimum-ratio rule (no cycling under degeneracy), a pivot cap, and ray termination
reported as such. It is a *revised* method: each pivot solves the basis's small square system afresh (the rows
whose w is nonbasic against the basic z columns and d), never updating a tableau, so no rounding accumulates.
The warm starts and what they cost are described in ``lcp.py``, which casts the tracking QP as this LCP.
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np
from scipy.linalg.lapack import dgetrf as _getrf, dgetrs as _getrs

_SINGULAR_RCOND = 1e-14            # a basis whose LU pivots spread more than this is singular


class Termination(str, Enum):
    """How :func:`lemke` stopped."""

    SOLUTION = "solution"          # complementary and non-negative: solved
    RAY = "ray"                    # secondary ray: the entering variable is unblocked; for PSD M, no solution
    MAX_PIVOTS = "max_pivots"      # the pivot cap
    SINGULAR = "singular"          # a basis turned numerically singular (rounding; not in exact arithmetic)


@dataclass(frozen=True)
class LemkeResult:
    """``w = q + M z``; ``basis`` marks the pairs whose z is basic at the end (a warm start for the next solve)."""

    z: np.ndarray
    w: np.ndarray
    termination: Termination
    pivots: int
    basis: np.ndarray
    start: int               # index of the warm-start candidate used; −1: the cold start (none given or all singular)
    reason: str = ""
    ties: int = 0            # ratio tests with a tie decided by the lexicographic rule (degenerate pivots)
    infeasibility: float = 0.0  # the most negative z or w of the final basic solution, before clipping to 0


@dataclass(frozen=True)
class Tolerances:
    pivot: float = 1e-11          # |direction| below this never blocks in the ratio test
    tie: float = 1e-9             # ratios within this (relative) are ties: the lexicographic rule decides
    feasibility: float = 1e-9     # a basic value above −this counts as non-negative


def _factor(matrix: np.ndarray):
    """LU of a square basis block, or None when it is numerically singular."""
    if matrix.shape[0] == 0:
        return ()
    lu, piv, info = _getrf(matrix)
    diag = np.abs(np.diag(lu))
    if not np.all(np.isfinite(diag)) or diag.min() <= _SINGULAR_RCOND * max(diag.max(), 1.0):
        return None
    return lu, piv


def _solve(factors, rhs: np.ndarray, trans: int = 0) -> np.ndarray:
    if factors == ():
        return np.zeros((0,) + rhs.shape[1:])
    x, info = _getrs(*factors, rhs, trans=trans)
    return x


def lemke(M: np.ndarray, q: np.ndarray, max_pivots: int = 500, warm_basis=None,
          pivot_tolerance: float = 1e-11, tie_tolerance: float = 1e-9,
          feasibility_tolerance: float = 1e-9, pick_best: bool = False) -> LemkeResult:
    """Solve ``w − M z = q, w, z ≥ 0, wᵀz = 0`` by Lemke's complementary pivoting (paper §III.E).

    Parameters
    ----------
    M, q : the LCP's (n, n) matrix and (n,) vector.
    max_pivots : the pivot cap (basis exchanges, the entry of z₀ included).
    warm_basis : a bool mask (z_i basic where True) or a sequence of masks: the first whose principal block M_αα
        is nonsingular, or with ``pick_best`` the one with the fewest negative basic values, each candidate
        costing a factorisation; None, or none usable: all w basic (the cold start, d = 1).
    pivot_tolerance, tie_tolerance, feasibility_tolerance : see :class:`Tolerances`.

    Returns
    -------
    LemkeResult
        The start has d = B₀·1, i.e. d = 1 in the coordinates of that basis; a feasible start is the solution
        (0 pivots). Otherwise z₀ enters, the most negative basic variable leaves, and each following pivot
        brings in the complement of the variable that just left, the leaving one chosen by the minimum-ratio
        test with lexicographic tie-breaking (rows of [x_B, B⁻¹B₀] divided by the pivot entry; z₀ first when it
        ties). Ends when z₀ leaves (solution), when the entering column blocks nowhere (ray), or at the cap.
    """
    tol = Tolerances(pivot_tolerance, tie_tolerance, feasibility_tolerance)
    return _Pivoting(np.asarray(M, dtype=float), np.asarray(q, dtype=float), tol).run(
        _candidates(warm_basis), max_pivots, pick_best)


def _candidates(warm_basis) -> list:
    if warm_basis is None:
        return []
    if isinstance(warm_basis, np.ndarray) and warm_basis.ndim == 1:
        return [warm_basis]
    return list(warm_basis)


class _Pivoting:
    """The state of one solve: the starting basis α, d, and which pairs have w or z basic."""

    def __init__(self, M: np.ndarray, q: np.ndarray, tol: Tolerances):
        self.M, self.q, self.tol, self.n = M, q, tol, q.size
        self.factors = ()
        self.ties = 0

    def run(self, candidates: list, max_pivots: int, pick_best: bool) -> LemkeResult:
        M, q, n, tol = self.M, self.q, self.n, self.tol
        alpha, x0, warm = self._start(candidates, pick_best)
        self.alpha, self.warm = alpha, warm
        if n == 0 or x0.min() >= -tol.feasibility:
            z, w = np.where(alpha, x0, 0.0), np.where(alpha, 0.0, x0)
            return LemkeResult(np.maximum(z, 0.0), np.maximum(w, 0.0), Termination.SOLUTION, 0, alpha, warm,
                               infeasibility=float(max(-x0.min(initial=0.0), 0.0)))
        self.d = (~alpha).astype(float) - M[:, alpha].sum(axis=1)     # d = B₀·1
        self.w_basic = ~alpha                 # pairs with w basic
        self.z_basic = alpha.copy()           # pairs with z basic (z₀ basic from the first pivot on)
        # first pivot: z₀ enters at max(−x0), ties to the largest pair index (lexicographic, with d' = 1)
        low = x0.min()
        first = np.flatnonzero(x0 <= low + tol.tie * max(1.0, abs(low)))
        entering = self._leave(("z" if alpha[int(first.max())] else "w", int(first.max())))
        pivots, self.ties = 1, int(first.size > 1)
        while True:
            outcome = self._pivot(entering, pivots, max_pivots)
            if isinstance(outcome, LemkeResult):
                return outcome
            pivots += 1
            if outcome[0] == "z0":
                return self._result(np.flatnonzero(self.z_basic), None, Termination.SOLUTION, pivots)
            entering = self._leave(outcome)

    def _start(self, candidates: list, pick_best: bool):
        """(α, q' = B₀⁻¹q in pair order, index of the candidate used) for the best usable starting basis."""
        M, q, n = self.M, self.q, self.n
        alpha, used, x0, fewest = np.zeros(n, dtype=bool), -1, None, n + 1
        for k, candidate in enumerate(candidates):
            candidate = np.asarray(candidate, dtype=bool)
            factors = _factor(M[np.ix_(candidate, candidate)]) if candidate.any() else ()
            if factors is None:                    # singular principal block: not a basis
                continue
            z = np.zeros(n)
            z[candidate] = _solve(factors, -q[candidate])
            w = q + M @ z
            w[candidate] = 0.0
            values = np.where(candidate, z, w)
            negative = int(np.count_nonzero(values < -self.tol.feasibility))
            if negative < fewest:
                alpha, used, x0, fewest = candidate.copy(), k, values, negative
            if not pick_best or negative == 0:       # "first": the first basis; "best": stop at a feasible one
                break
        return alpha, (q.copy() if x0 is None else x0), used

    def _leave(self, leaving: tuple[str, int]) -> tuple[str, int]:
        """Make ``leaving`` nonbasic; its complement enters next."""
        kind, pair = leaving
        if kind == "z":
            self.z_basic[pair] = False
            return "w", pair
        self.w_basic[pair] = False
        return "z", pair

    def _pivot(self, entering: tuple[str, int], pivots: int, max_pivots: int):
        """One basis exchange: the leaving variable's name, or the LemkeResult when the method stops here."""
        M, q, d, tol = self.M, self.q, self.d, self.tol
        rows, cols = np.flatnonzero(~self.w_basic), np.flatnonzero(self.z_basic)   # z₀ is the last column
        K = np.empty((rows.size, cols.size + 1))
        K[:, :-1] = M.take(rows, 0).take(cols, 1)
        K[:, -1] = d[rows]
        self.factors = _factor(K)
        if self.factors is None:
            return self._result(cols, None, Termination.SINGULAR, pivots, "basis numerically singular")
        kind, e = entering
        rhs = np.zeros((rows.size, 2))
        rhs[:, 0] = -q[rows]
        if kind == "z":
            rhs[:, 1] = -M[rows, e]
        else:                                                  # w_e enters: its equation becomes w_e = t
            rhs[np.searchsorted(rows, e), 1] = 1.0
        sol = _solve(self.factors, rhs)
        # w = q + M z + d z₀ for the basic w, value and rate of change together (one product with all of M)
        full = np.zeros((self.n, 2))
        full[cols] = sol[:-1]
        if kind == "z":
            full[e, 1] = 1.0
        w_all = M @ full + np.outer(d, sol[-1])
        w_all[:, 0] += q
        w_rows = np.flatnonzero(self.w_basic)
        # ratio test over the basic variables, in this order: z (cols), z₀, w (w_rows)
        values = np.concatenate([sol[:, 0], w_all[w_rows, 0]])
        steps = np.concatenate([sol[:, 1], w_all[w_rows, 1]])
        blocking = np.flatnonzero(steps < -tol.pivot)
        if blocking.size == 0:
            return self._result(cols, sol[:, 0], Termination.RAY, pivots, f"secondary ray: {kind}{e} enters "
                                "unblocked (no solution for PSD M: the QP is infeasible)")
        if pivots >= max_pivots:
            return self._result(cols, sol[:, 0], Termination.MAX_PIVOTS, pivots,
                                f"pivot cap {max_pivots} reached with z0 = {sol[-1, 0]:.3g}")
        ratios = np.maximum(values[blocking], 0.0) / -steps[blocking]
        best = ratios.min()
        tied = blocking[ratios <= best + tol.tie * max(1.0, best)]
        names = [("z", int(cols[k])) if k < cols.size else ("z0", -1) if k == cols.size
                 else ("w", int(w_rows[k - cols.size - 1])) for k in tied]
        leaving = self._choose(names, -steps[tied])
        (self.z_basic if kind == "z" else self.w_basic)[e] = True
        return leaving

    def _choose(self, names: list, a: np.ndarray) -> tuple[str, int]:
        """The leaving variable among the tied ones: z₀ first, else the lexicographic minimum (a tie counted)."""
        if ("z0", -1) in names:
            return "z0", -1
        if len(names) == 1:
            return names[0]
        self.ties += 1
        return names[self._lex_min(names, a)]

    def _lex_rows(self, candidates, a) -> np.ndarray:
        """Rows of B⁻¹B₀ (pair order) for the basic variables ``candidates`` ((kind, pair) tuples), each
        divided by its pivot entry a > 0: yᵀB = e_β, then yᵀ(column of B₀ for each pair)."""
        M, d, n = self.M, self.d, self.n
        rows_, cols_ = np.flatnonzero(~self.w_basic), np.flatnonzero(self.z_basic)
        out = []
        for (kind, pair), a_k in zip(candidates, a):
            y = np.zeros(n)
            rhs = np.zeros(cols_.size + 1)
            if kind == "w":
                y[pair] = 1.0
                rhs -= np.append(M[pair, cols_], d[pair])
            elif kind == "z":
                rhs[np.searchsorted(cols_, pair)] = -1.0
            else:                          # z₀
                rhs[-1] = -1.0
            y[rows_] = _solve(self.factors, rhs, trans=1)
            out.append(np.where(self.alpha, -(M.T @ y), y) / a_k)
        return np.array(out)

    def _lex_min(self, candidates, a) -> int:
        """Index (into candidates) of the lexicographically smallest row."""
        vectors = self._lex_rows(candidates, a)
        alive = np.arange(len(candidates))
        for j in range(self.n):
            col = vectors[alive, j]
            alive = alive[col <= col.min() + self.tol.tie * max(1.0, abs(col.min()))]
            if alive.size == 1:
                break
        return int(alive[0])

    def _result(self, cols, value, termination, pivots, reason="") -> LemkeResult:
        """The LemkeResult: for a solution, z and w recomputed from the final complementary basis (z₀ = 0)."""
        M, q, n, z_basic, warm, ties = self.M, self.q, self.n, self.z_basic, self.warm, self.ties
        z = np.zeros(n)
        if termination == Termination.SOLUTION:
            factors = _factor(M[np.ix_(cols, cols)])
            if factors is None:
                return LemkeResult(z, q.copy(), Termination.SINGULAR, pivots, z_basic.copy(), warm,
                                   "final basis numerically singular", ties)
            z[cols] = _solve(factors, -q[cols])
        elif value is not None:
            z[cols] = value[:-1]
        w = q + M @ z
        if termination == Termination.SOLUTION:
            w[cols] = 0.0
        infeasibility = float(max(-z.min(initial=0.0), -w.min(initial=0.0), 0.0))
        return LemkeResult(np.maximum(z, 0.0), np.maximum(w, 0.0), termination, pivots, z_basic.copy(), warm,
                           reason, ties, infeasibility)
