"""Tuning of the allocators as frozen dataclasses: every field documented, unknown keys refused.

Units: outputs y in rad/s², commands and positions in rad, rates in rad/s. Weights are per unit² (quadratic)
or per unit (linear) of those.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from enum import Enum

from mpca.schemas.contract import HORIZON_STEPS, SAMPLE_PERIOD_S

from .qp import OsqpSettings


class PreferredInput(str, Enum):
    """u^p of eq. 12."""

    PREFERRED = "preferred"    # the vehicle's preferred deflections δ_p (zero for flaps and tails): the paper's "0"
    MIN_ENERGY = "min_energy"  # u^p = u_0 + W⁻¹Kᵀ(KW⁻¹Kᵀ)⁻¹(r − K u_0) about u_0 = δ_p: the paper's weighted minimum-
    # energy choice, W⁻¹ = 1 on healthy surfaces and 0 on locked or floating ones (left at their lock)


@dataclass(frozen=True)
class MOICSettings:
    """MOIC, eq. 5: ``min ‖y_des − Gδ‖₁ + λ‖W_p(δ − δ_p)‖₁`` over the rate-limited box."""

    lam: float = 0.01                 # λ, relative weight of the secondary objective (docs/design.md §4)
    preferred_weight: float = 1.0     # W_p = preferred_weight·I


@dataclass(frozen=True)
class TargetSettings:
    """Target calculation, eq. 11-13 (cost eq. 12)."""

    output_slack_weight: float = 100.0     # P_r on r^s, per rad² of coordinated deflection (w_1 = 0: target.py)
    state_slack_weight: float = 10.0       # Q_r = q·I on x^s, rad⁻² and (rad/s)⁻² (w_2 = 0)
    input_weight: float = 1.0              # R_r = r·I on (u^r − u^p), rad⁻²
    tightening_fraction: float = 0.02      # Δ of eq. 13 as a fraction of each limit's range: strictly positive
    preferred_input: PreferredInput = PreferredInput.MIN_ENERGY


@dataclass(frozen=True)
class TrackingSettings:
    """Tracking MPC, eq. 17-20."""

    output_weight: float = 1.0             # Q on (y − y^r), per rad² of coordinated deflection (tracking.py)
    input_weight: float = 0.1              # R = r·I on ū, rad⁻²
    state_regularisation: float = 1e-3     # added to Q_i = C_iᵀQC_i: keeps surfaces in G's null space on the target
    slack_weight: float = 10.0             # S = s·I of eq. 20 on the soft state-limit slack ε, rad⁻², (rad/s)⁻²
    terminal_refresh_change: float = 0.02  # recompute Ψ (DARE) when ‖G − G_Ψ‖/‖G_Ψ‖ exceeds this


class TrackingSolver(str, Enum):
    """Back end of MPCA's tracking QP (eq. 17-20); the target QP always runs on OSQP."""

    OSQP = "osqp"   # ADMM on the sparse QP (qp.OsqpSolver), warm-started from its last solution
    LCP = "lcp"     # the condensed QP's KKT system as an LCP (eq. 21-22), Lemke's method (lcp.LcpSolver)


class LcpWarmStart(str, Enum):
    """Initial complementary basis of Lemke's method (lcp.py)."""

    BEST = "best"                    # of the two below, the start with fewer negative basic values (two
                                     # factorisations; measured: half the pivots of either alone)
    UNCONSTRAINED = "unconstrained"  # the constraints active at the clipped unconstrained optimum (paper §III.E)
    PREVIOUS = "previous"            # the last solve's final basis (unconstrained guess at the first solve)
    NONE = "none"                    # cold: z = 0, every w basic (the textbook start)
    # Whatever the choice but NONE, an unconstrained optimum that is feasible is the solution: no pivot.


@dataclass(frozen=True)
class LcpSettings:
    """Lemke's method for the tracking LCP (paper §III.E, eq. 21-22; lcp.py). Tolerances are absolute, in the
    LCP's own units (those of the QP: rad, rad/s and the cost's gradient)."""

    max_pivots: int = 500                    # pivot cap: status MAX_ITER beyond it (the LCP has ~380 pairs)
    warm_start: LcpWarmStart = LcpWarmStart.BEST
    pivot_tolerance: float = 1e-11           # |direction| below this never blocks in the ratio test
    tie_tolerance: float = 1e-9              # ratios within this (relative) are ties: lexicographic rule decides
    feasibility_tolerance: float = 1e-9      # a basic value above −this counts as non-negative


@dataclass(frozen=True)
class MPCASettings:
    """MPCA: horizon, sample time and the two stages' settings."""

    horizon: int = HORIZON_STEPS           # N (paper §IV)
    dt_s: float = SAMPLE_PERIOD_S          # T_s (paper §IV)
    effectiveness_refresh_change: float = 1e-2  # refresh the QP matrices when ‖G − G_used‖/‖G_used‖ exceeds this
    # (1 %: the drift correction below meets the preview through the present G in between, so a coarse refresh
    # costs nothing measurable: 1e-3 → 1e-2 left the pitch-rate MSE of T1-2, T2-2, T2-6 unchanged to 4 digits and
    # the F-22's +0.6 %, and cut the F-22's refreshes from 651 to 111 in 1500 steps (its identified G is noisy),
    # each ~1.5 ms here. 1e-3 was the value before the correction. The unallocated acceleration uses the current G.)
    effectiveness_drift_correction: bool = True  # between refreshes, the target's preview is corrected by
    # (G − G_used)δ̂ (target.current_effectiveness_reference), so the target sees the present G as eq. 11 does.
    # False: the QPs see G as of the last refresh, each refresh steps the target by up to the refresh change,
    # and the exact inverse answers with 25 Hz chatter (7.8× the surface travel in T1-2; the behaviour before)
    unconstrained_first: bool = True  # each QP first tries its unconstrained minimiser (paper §III.E), exact and
    # without an iteration where no constraint is active there (the common step); the back end solves otherwise.
    # Applies to the allocator's own back ends, not to a solver_factory's (the cvxpy reference solves every QP)
    target: TargetSettings = field(default_factory=TargetSettings)
    tracking: TrackingSettings = field(default_factory=TrackingSettings)
    osqp: OsqpSettings = field(default_factory=OsqpSettings)
    tracking_solver: TrackingSolver = TrackingSolver.OSQP  # "osqp" or "lcp" (Lemke, paper §III.E)
    lcp: LcpSettings = field(default_factory=LcpSettings)  # used when tracking_solver is "lcp"

    def __post_init__(self):
        # accept the plain string too ("lcp"), as a CLI or a mapping gives it; refuse an unknown name
        object.__setattr__(self, "tracking_solver", TrackingSolver(self.tracking_solver))


@dataclass(frozen=True)
class PinvSettings:
    """Weighted pseudo-inverse, PX4-style (pinv.py): δ = δ_p + W_u⁻¹(W_v G W_u⁻¹)⁺W_v(y − Gδ_p), clipped to the
    rate-limited box of paper §II; with redistribution, saturated surfaces are fixed at their limits and the
    rest re-solved for what remains of the demand, up to ``redistribution_passes`` times."""

    output_weights: tuple = (1.0, 1.0, 1.0)  # W_v = diag(·) on (Gδ − y), per rad/s²: matters only where the
                                             # free surfaces cannot meet the demand (G_free without full row rank)
    input_weights: tuple = ()                # W_u = diag(·) on (δ − δ_p), one per surface, per rad; () = I
    redistribute: bool = True                # False: clip once (PX4's plain pseudo-inverse)
    redistribution_passes: int = 5           # re-solves after the first, each fixing the one surface furthest
                                             # beyond its limit (m − 1 passes are always enough)


@dataclass(frozen=True)
class WLSSettings:
    """Weighted least squares by the active-set method (Härkegård 2002; QCAT wls_alloc, Paparazzi wls_alloc.c):
    ``min ‖W_v(Gδ − y)‖² + γ‖W_u(δ − δ_p)‖²`` over the rate-limited box (wls.py)."""

    output_weights: tuple = (1.0, 1.0, 1.0)  # W_v = diag(·), per rad/s²
    input_weights: tuple = ()                # W_u = diag(·), one per surface, per rad; () = I
    gamma: float = 1e-4                      # γ: small, so the demand comes first and δ_p only resolves redundancy
    max_iterations: int = 100                # active-set iterations per step (Paparazzi's imax); MAX_ITER beyond
    warm_start: bool = True                  # start from the previous step's working set and solution
    tolerance: float = 1e-10                 # a multiplier above −this is non-negative; a step this close to a
                                             # bound reaches it


def settings_from_mapping(cls, values: dict):
    """Build a settings dataclass from a (nested) mapping, refusing unknown keys by name."""
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise ValueError(f"unknown {cls.__name__} setting(s) {unknown}; known: {sorted(known)}")
    base = cls()
    kwargs = {}
    for name, value in values.items():
        current = getattr(base, name)
        if hasattr(current, "__dataclass_fields__"):
            if not isinstance(value, dict):
                raise ValueError(f"{cls.__name__}.{name} = {value!r}: expected a table of "
                                 f"{type(current).__name__} settings")
            kwargs[name] = settings_from_mapping(type(current), value)
        else:   # an Enum field takes its value or its member, a number its own type
            kwargs[name] = type(current)(value)
    return replace(base, **kwargs)
