"""The tracking QP as a linear complementarity problem, solved by Lemke's method (paper §III.E, eq. 21-22).

**Condensing** (eq. 21). A :class:`QuadraticProgram` whose equality rows are the model is condensed onto the
variables that remain when the model's states are eliminated: with z = (y kept, x eliminated) and the model rows
``E_K y + E_X x = e`` (E_X square, nonsingular), x = S y + s with S = −E_X⁻¹E_K, s = E_X⁻¹e, and

.. math::

    J(y) = ½ yᵀ L y + bᵀ y + f,\\quad L = P_{KK} + P_{KX}S + SᵀP_{XK} + SᵀP_{XX}S,
    \\quad b = q_K + (P_{KX} + SᵀP_{XX}) s + Sᵀ q_X.

For the tracking QP (tracking.py) y = (ū_0..ū_{N−1}, ε⁺, ε⁻) and x = (x̄_1..x̄_N): the paper's eq. 21 keeps only
ū because its eq. 22 has no slack; here the soft limits' slack ε is kept as a variable as well (eq. 19-20).

**Constraints** (eq. 22). Rows with a single entry on a kept variable are its bounds; every kept variable needs a
finite lower bound lo (ū: the hard input limit, ε: zero). The shift u = y − lo gives the paper's form

.. math::  u ≥ 0, \\qquad R u ≤ c,

with R = (the unit rows of the finite upper bounds; the general rows A' = A_K + A_X S with a finite upper side;
the negated rows with a finite lower side) and c the matching right-hand sides less A' lo and A_X s; the cost's
linear term becomes b + L lo (the "b" of the LCP below). For the tracking QP: 84 variables, R has 300 rows
(the ū upper limits and the 240 soft state limits of eq. 19), so the LCP has 384 pairs. R, the cached
factorisation of E_X and the structure of M never change at run time; L (and its Cholesky factor) is recomputed
when G is refreshed; q every step.

**KKT as an LCP** — the reading of the paper's KKT statement used here. For ``min ½uᵀLu + bᵀu`` subject to
u ≥ 0 (multiplier w) and Ru ≤ c (multiplier v), with ε_k the slack of Ru ≤ c (the paper's symbol; not the
soft-limit slack of eq. 19):

.. math::

    ε_k = c − R u ≥ 0, \\quad w = L u + b + Rᵀ v ≥ 0, \\quad uᵀw = 0, \\quad vᵀε_k = 0, \\quad u, v ≥ 0,

that is ``s − M z = q`` with

.. math::

    M = \\begin{pmatrix} 0 & −R \\\\ Rᵀ & L \\end{pmatrix},\\quad q = \\begin{pmatrix} c \\\\ b \\end{pmatrix},
    \\quad s = \\begin{pmatrix} ε_k \\\\ w \\end{pmatrix},\\quad z = \\begin{pmatrix} v \\\\ u \\end{pmatrix}.

This is the paper's M and q exactly; its printed stationarity row ``−L u − Rᵀv + w = b`` has the sign of b
flipped (with J = ½uᵀLu + bᵀu, stationarity is w = Lu + b + Rᵀv, which is what its own M and q encode), and
its s, z blocks are stacked in the order of M's rows. M is positive semidefinite (zᵀMz = uᵀLu), and here L is
positive definite (the input weight r·I on ū, S on ε), so u, hence the command, is unique.

**Lemke's method** (``lemke.py``) with covering vector d > 0 in the coordinates of the starting basis, the
lexicographic minimum-ratio rule, a pivot cap, and ray termination reported as such.

**Warm start** (paper §III.E: "the solution of the unconstrained MPCA problem ... be the starting point").
Lemke's method may start from any complementary basis whose principal block M_αα is nonsingular: a principal
pivot on α turns the LCP into an equivalent one (M', q') whose M' is again positive semidefinite
(z'ᵀM'z' = wᵀz ≥ 0), and Lemke's textbook start on (M', q') with d' = 1 is the start from that basis with
d = B₀·1 in the original coordinates. First, u* = −L⁻¹b (cached Cholesky factor): if it is feasible it is the
solution (v = 0), with no pivot and no factorisation: the common case in closed loop. Otherwise the guess
(``LcpWarmStart.UNCONSTRAINED``): u* clipped into its bounds; u_j basic where the clipped u*_j > 0 (or where it
is at zero but can relax a violated row), v_i basic for each row of R ≤ c that the clipped point meets or
violates; if that block is singular, the guess without rows; if that fails, the cold start. ``PREVIOUS`` tries
the last solve's final basis first; ``BEST`` (default) evaluates the previous basis and the guesses and starts
from the one with the fewest negative basic values (a factorisation each); ``NONE`` is the textbook cold start.
Measured on the generated verification sequence (1200 steps, ``tools/bench_step.py --sequence generated
--lcp-warm-start ...``): mean pivots per step 167 cold, 5.8 unconstrained, 5.5 previous, 2.8 best; p99 201, 41,
44, 22; in the closed-loop T2-6 run no constraint of the tracking QP is active and u* solves every step.

Cost: a solve without pivots is a few small dense products (~0.3-0.6 ms in numpy); a pivot costs ~0.15 ms (the
LU of the ~90×90 basis block and one product with M).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.linalg import cho_factor, cho_solve, lu_factor, lu_solve

from .lemke import LemkeResult, Termination, lemke
from .qp import INFINITY, QPSolution, QuadraticProgram
from .settings import LcpSettings, LcpWarmStart
from mpca.schemas.contract import SolveStatus

_FINITE = INFINITY / 10            # |bound| at or beyond this is "no bound" (OSQP's convention, qp.py)
_INACCURATE = 1e-7                 # a final basic value below −this (relative to |q|) makes the status INACCURATE


# ---- the QP as an LCP --------------------------------------------------------------------------------------------

class CondensedLcp:
    """A QuadraticProgram with model rows, condensed (eq. 21) and written as the LCP of eq. 22 (module docstring).

    Built from the QP's pattern and matrix values (:meth:`rebuild` when they change); :meth:`vectors` turns the
    QP's present q, lb, ub into the LCP's q and the shift; :meth:`recover` maps an LCP solution back to the QP's
    primal z and its multipliers y (OSQP's sign convention: Pz + q + Aᵀy = 0, y > 0 on an active upper side).
    """

    def __init__(self, qp: QuadraticProgram, eliminated):
        n = qp.n
        x = np.zeros(n, dtype=bool)
        if eliminated is not None:
            x[eliminated] = True
        self.x_cols, self.k_cols = np.flatnonzero(x), np.flatnonzero(~x)
        a = qp.A.tocsr()
        touches_x = np.diff(a[:, self.x_cols].tocsr().indptr) > 0
        self.eq_rows = np.flatnonzero(touches_x & (qp.lb == qp.ub))
        if self.eq_rows.size != self.x_cols.size:
            raise ValueError(f"{self.eq_rows.size} model rows for {self.x_cols.size} eliminated variables")
        ineq = np.ones(a.shape[0], dtype=bool)
        ineq[self.eq_rows] = False
        self.i_rows = np.flatnonzero(ineq)
        # bound rows: one entry, on a kept variable (by pattern, so a zero value never makes a bound of a row)
        sub = a[self.i_rows]
        counts = np.diff(sub.indptr)
        single = counts == 1
        col_of = np.full(self.i_rows.size, -1)
        col_of[single] = sub.indices[sub.indptr[:-1][single]]
        kept_index = np.full(n, -1)
        kept_index[self.k_cols] = np.arange(self.k_cols.size)
        bound = single & (kept_index[np.maximum(col_of, 0)] >= 0) & (col_of >= 0)
        self.bound_rows = self.i_rows[bound]                   # rows of A
        self.bound_var = kept_index[col_of[bound]]             # kept-variable index
        self.general_rows = self.i_rows[~bound]
        self._one_row_each = np.unique(self.bound_var).size == self.bound_var.size
        self.bound_coef = np.ones(self.bound_rows.size)       # read from A by rebuild
        self.pattern = self._a_data = self.M = None
        self.rebuild(qp)

    def rebuild(self, qp: QuadraticProgram) -> None:
        """Re-derive the condensed matrices from the QP's matrix values and its bounds' finiteness: S, A' and R
        only when A's values or the finiteness changed (for the tracking QP: never; its A is the model), L and
        its Cholesky factor whenever called (P holds Q_i and Ψ, which follow G)."""
        xc, kc = self.x_cols, self.k_cols
        a_changed = self._a_data is None or not np.array_equal(qp.A.data, self._a_data)
        if a_changed:
            a = qp.A.toarray()
            e_x, e_k = a[np.ix_(self.eq_rows, xc)], a[np.ix_(self.eq_rows, kc)]
            if xc.size:
                self._ex = lu_factor(e_x)
                self.S = -lu_solve(self._ex, e_k)
            else:
                self._ex, self.S = None, np.zeros((0, kc.size))
            g = self.general_rows
            self.a_ix = a[np.ix_(g, xc)]
            self.a_prime = a[np.ix_(g, kc)] + self.a_ix @ self.S    # general rows on the kept variables
            self.bound_coef = a[self.bound_rows, kc[self.bound_var]]
            if np.any(self.bound_coef == 0):
                raise ValueError("a bound row has a zero coefficient")
            self.i_a_x = a[np.ix_(self.i_rows, xc)]                # for the model rows' multipliers
            self._a_data = qp.A.data.copy()
        p = qp.P.toarray()
        p = p + p.T - np.diag(np.diag(p))
        S = self.S
        p_kx, p_xx = p[np.ix_(kc, xc)], p[np.ix_(xc, xc)]
        self.p_kx, self.p_xx = p_kx, p_xx
        pxs = p_kx @ S
        L = p[np.ix_(kc, kc)] + pxs + pxs.T + S.T @ (p_xx @ S)
        self.L = 0.5 * (L + L.T)
        self._l_chol = cho_factor(self.L, check_finite=False)
        if a_changed or self.M is None or not self.same_pattern(qp, self.bounds(qp)):
            self.assemble(qp)
        if self.M is not None:
            self.M[self.n_rows:, self.n_rows:] = self.L

    def assemble(self, qp: QuadraticProgram) -> None:
        """R and M = [[0, −R], [Rᵀ, L]] for the sides of the QP's bounds that are finite now. Left unassembled
        (M None) while some kept variable has no finite lower bound: a QP whose bounds are not written yet
        (set up before its first update); :meth:`LcpSolver.solve` refuses it then."""
        pattern = self._pattern(qp, self.bounds(qp))
        lo_fin, hi_fin, ub_fin, lb_fin = pattern
        if not lo_fin.all():
            self.pattern = self.M = None
            self.missing_lower = self.k_cols[~lo_fin]
            return
        self.pattern = pattern
        self.hi_vars = np.flatnonzero(hi_fin)
        self.ub_rows, self.lb_rows = np.flatnonzero(ub_fin), np.flatnonzero(lb_fin)   # into general_rows
        nk = self.k_cols.size
        R = np.vstack([np.eye(nk)[self.hi_vars], self.a_prime[self.ub_rows], -self.a_prime[self.lb_rows]])
        self.R = R
        m_rows = R.shape[0]
        self.M = np.zeros((m_rows + nk, m_rows + nk))
        self.M[:m_rows, m_rows:] = -R
        self.M[m_rows:, :m_rows] = R.T
        self.M[m_rows:, m_rows:] = self.L
        self.n_rows = m_rows

    def bounds(self, qp: QuadraticProgram) -> "Bounds":
        """The kept variables' bounds (±inf where none) and, for each, the row of A that sets it (−1: none)."""
        nk = self.k_cols.size
        lb, ub, c = qp.lb[self.bound_rows], qp.ub[self.bound_rows], self.bound_coef
        lb = np.where(lb <= -_FINITE, -np.inf, lb)
        ub = np.where(ub >= _FINITE, np.inf, ub)
        low = np.where(c > 0, lb / c, ub / c)
        high = np.where(c > 0, ub / c, lb / c)
        lo, hi = np.full(nk, -np.inf), np.full(nk, np.inf)
        lo_row, hi_row = np.full(nk, -1), np.full(nk, -1)
        if self._one_row_each:
            lo[self.bound_var], hi[self.bound_var] = low, high
            lo_row[self.bound_var] = hi_row[self.bound_var] = self.bound_rows
        else:                                                  # several bound rows on one variable: the tightest
            for k, var in enumerate(self.bound_var):
                if low[k] > lo[var]:
                    lo[var], lo_row[var] = low[k], self.bound_rows[k]
                if high[k] < hi[var]:
                    hi[var], hi_row[var] = high[k], self.bound_rows[k]
        return Bounds(lo, hi, lo_row, hi_row)

    def _pattern(self, qp: QuadraticProgram, bounds: "Bounds"):
        g = self.general_rows
        return (np.isfinite(bounds.lo), np.isfinite(bounds.hi), qp.ub[g] < _FINITE, qp.lb[g] > -_FINITE)

    def same_pattern(self, qp: QuadraticProgram, bounds: "Bounds") -> bool:
        """Whether the QP's bounds are finite where they were when M was built (else: assemble anew)."""
        return self.pattern is not None and all(np.array_equal(a, b) for a, b in zip(self._pattern(qp, bounds), self.pattern))

    def vectors(self, qp: QuadraticProgram, bounds: "Bounds"):
        """(LCP q = [c; b + L lo], s, b) for the QP's present vectors (eq. 21-22): s = E_X⁻¹e, b the condensed
        linear term before the shift."""
        kc, xc, lo, hi = self.k_cols, self.x_cols, bounds.lo, bounds.hi
        s = lu_solve(self._ex, qp.lb[self.eq_rows]) if xc.size else np.zeros(0)
        b = qp.q[kc] + self.p_kx @ s + self.S.T @ (self.p_xx @ s + qp.q[xc])
        g = self.general_rows
        shift = self.a_prime @ lo + self.a_ix @ s
        c = np.concatenate([hi[self.hi_vars] - lo[self.hi_vars],
                            qp.ub[g][self.ub_rows] - shift[self.ub_rows],
                            shift[self.lb_rows] - qp.lb[g][self.lb_rows]])
        return np.concatenate([c, b + self.L @ lo]), s, b

    def unconstrained(self, lcp_q: np.ndarray, bounds: "Bounds", b: np.ndarray, tolerance: float):
        """The paper's starting point (§III.E): u* = −L⁻¹b − lo, the unconstrained optimum of eq. 21 in the
        shifted variables (L's Cholesky factor is cached). Returns (solution, guesses): a
        :class:`LemkeResult` when u* itself is feasible (then it solves the LCP: v = 0, w = 0, no pivot), and
        the warm-start guesses of the module docstring, best first: [rows and variables, variables only]."""
        m_rows, nk = self.n_rows, self.k_cols.size
        u = -cho_solve(self._l_chol, b, check_finite=False) - bounds.lo
        slack = lcp_q[:m_rows] - self.R @ u                    # ε_k of eq. 22 at u*
        if u.min(initial=0.0) >= -tolerance and slack.min(initial=0.0) >= -tolerance:
            basis = np.concatenate([np.zeros(m_rows, dtype=bool), np.ones(nk, dtype=bool)])
            z = np.concatenate([np.zeros(m_rows), np.maximum(u, 0.0)])
            w = np.concatenate([np.maximum(slack, 0.0), np.zeros(nk)])
            return LemkeResult(z, w, Termination.SOLUTION, 0, basis, 0), []
        u_clip = np.clip(u, 0.0, bounds.hi - bounds.lo)
        slack = lcp_q[:m_rows] - self.R @ u_clip               # at the clipped point
        active = slack <= tolerance
        relaxes = (self.R[active] < 0).any(axis=0)             # at zero, but can relax an active row
        interior = u_clip > tolerance
        return None, [np.concatenate([active, interior | relaxes]),
                      np.concatenate([np.zeros(m_rows, dtype=bool), interior])]

    def recover(self, qp: QuadraticProgram, lcp_z: np.ndarray, lcp_w: np.ndarray, bounds: "Bounds",
                s: np.ndarray):
        """(z, y) of the QP from the LCP solution: y_kept = lo + u, x = S y + s; multipliers from v (rows of
        R), w (lower bounds) and, for the model rows, from stationarity in x."""
        m_rows, kc, xc = self.n_rows, self.k_cols, self.x_cols
        v, u, w = lcp_z[:m_rows], lcp_z[m_rows:], lcp_w[m_rows:]
        y_kept = bounds.lo + u
        z = np.empty(qp.n)
        z[kc] = y_kept
        z[xc] = self.S @ y_kept + s
        dual = np.zeros(qp.A.shape[0])
        nh, nu = self.hi_vars.size, self.ub_rows.size
        g = self.general_rows
        dual[g[self.ub_rows]] += v[nh:nh + nu]
        dual[g[self.lb_rows]] -= v[nh + nu:]
        coef = np.zeros(qp.A.shape[0])
        coef[self.bound_rows] = self.bound_coef
        lo_vars = np.flatnonzero(bounds.lo_row >= 0)
        rows = bounds.lo_row[lo_vars]
        dual[rows] -= w[lo_vars] / coef[rows]                  # −w on the row of the lower bound
        rows = bounds.hi_row[self.hi_vars]
        dual[rows] += v[:nh] / coef[rows]                      # v on the row of the upper bound
        if xc.size:
            grad_x = self.p_kx.T @ y_kept + self.p_xx @ z[xc] + qp.q[xc] + self.i_a_x.T @ dual[self.i_rows]
            dual[self.eq_rows] = -lu_solve(self._ex, grad_x, trans=1)
        return z, dual


@dataclass(frozen=True)
class Bounds:
    """Bounds of the condensed QP's variables: lo, hi, and the rows of A that set them (−1: none)."""

    lo: np.ndarray
    hi: np.ndarray
    lo_row: np.ndarray
    hi_row: np.ndarray


class LcpSolver:
    """A :class:`~mpca.service.allocation.qp.QPBackend` that condenses the QP,
    casts its KKT conditions as the LCP of eq. 21-22 and solves it by Lemke's method (module docstring).

    ``eliminated``: the QP's columns the model rows determine (for the tracking QP, its x̄ block). The condensed
    matrices are rebuilt only when ``matrices_changed`` (or the bounds' finiteness changes); the Cholesky factor
    of L is cached with them. ``QPSolution.iterations`` is the pivot count; :attr:`last` holds the whole
    :class:`LemkeResult` (termination, reason, warm start) of the last solve. Statuses: SOLVED; MAX_ITER at the
    pivot cap (z from the last almost-complementary basis: a caller projects or discards it); FAILED on a ray
    or a singular basis, with :attr:`last`'s reason.
    """

    def __init__(self, eliminated=None, settings: LcpSettings = LcpSettings()):
        self.eliminated = eliminated
        self.settings = settings
        self.lcp: CondensedLcp | None = None
        self.last: LemkeResult | None = None
        self.last_start = ""           # the start the last solve used: "unconstrained_feasible" (u* solved it),
        # "unconstrained" (its active set), "unconstrained_bounds" (its bounds only), "previous", "cold"
        self._previous_basis: np.ndarray | None = None

    def prepare(self, qp: QuadraticProgram) -> None:
        """Condense now unless done (otherwise the first solve does)."""
        if self.lcp is None:
            self.lcp = CondensedLcp(qp, self.eliminated)
            self._previous_basis = None

    def update_settings(self, **settings) -> None:
        """OsqpSolver's call from MPCA and the deadline monitor. ``max_iter`` sets the pivot cap; ``time_limit``
        is accepted and not enforced: Lemke's method ends in a bounded number of pivots, and service/allocation
        reads no clock (the monitor still times the whole step). Other names are refused."""
        unknown = set(settings) - {"max_iter", "time_limit"}
        if unknown:
            raise ValueError(f"LcpSolver has no setting(s) {sorted(unknown)}")
        if "max_iter" in settings:
            self.settings = replace(self.settings, max_pivots=int(settings["max_iter"]))

    def solve(self, qp: QuadraticProgram, matrices_changed: bool = True) -> QPSolution:
        """Solve the QP's LCP (rebuilding M first when ``matrices_changed``); the warm start of ``settings``."""
        if self.lcp is None:
            self.prepare(qp)
            matrices_changed = False
        lcp, s = self.lcp, self.settings
        if matrices_changed:
            lcp.rebuild(qp)            # the last basis stays a candidate: G moves little between refreshes
        bounds = lcp.bounds(qp)
        if not lcp.same_pattern(qp, bounds):
            lcp.assemble(qp)
            if lcp.M is None:
                raise ValueError(f"kept variables {lcp.missing_lower.tolist()} have no finite lower bound "
                                 "(eq. 22 needs u ≥ 0)")
        lcp_q, shift_s, b = lcp.vectors(qp, bounds)
        starts, names = [], []
        if s.warm_start in (LcpWarmStart.PREVIOUS, LcpWarmStart.BEST) and self._previous_basis is not None \
                and self._previous_basis.size == lcp_q.size:
            starts.append(self._previous_basis)
            names.append("previous")
        result = None
        if s.warm_start != LcpWarmStart.NONE:
            result, guesses = lcp.unconstrained(lcp_q, bounds, b, s.feasibility_tolerance)
            starts += guesses
            names += ["unconstrained", "unconstrained_bounds"][:len(guesses)]
        if result is not None:
            self.last_start = "unconstrained_feasible"
        else:
            result = lemke(lcp.M, lcp_q, s.max_pivots, starts, s.pivot_tolerance, s.tie_tolerance,
                           s.feasibility_tolerance, pick_best=s.warm_start == LcpWarmStart.BEST)
            self.last_start = names[result.start] if result.start >= 0 else "cold"
        self.last = result
        if result.termination == Termination.SOLUTION:
            self._previous_basis = result.basis
            # rounding in the final basis (none of the 580 tracking QPs of tests/test_lcp.py comes out so)
            inaccurate = result.infeasibility > _INACCURATE * max(1.0, float(np.abs(lcp_q).max()))
            status = SolveStatus.INACCURATE if inaccurate else SolveStatus.SOLVED
        elif result.termination == Termination.MAX_PIVOTS:
            status = SolveStatus.MAX_ITER
        else:
            status = SolveStatus.FAILED
        if status == SolveStatus.FAILED:
            return QPSolution(z=np.full(qp.n, np.nan), y=np.zeros(qp.A.shape[0]), status=status,
                              iterations=result.pivots, objective=float("nan"))
        z, y = lcp.recover(qp, result.z, result.w, bounds, shift_s)
        if not np.all(np.isfinite(z)):
            return QPSolution(z=z, y=y, status=SolveStatus.FAILED, iterations=result.pivots, objective=float("nan"))
        return QPSolution(z=z, y=y, status=status, iterations=result.pivots, objective=qp.objective(z))
