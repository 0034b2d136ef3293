"""Tuning of the allocators as frozen dataclasses: every field documented, unknown keys refused.

Units: outputs y in rad/s², commands and positions in rad, rates in rad/s. Weights are per unit² (quadratic)
or per unit (linear) of those.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from enum import Enum

from .qp import OsqpSettings


class PreferredInput(str, Enum):
    """u^p of eq. 12."""

    PREFERRED = "preferred"    # the vehicle's preferred deflections δ_p (zero for flaps and tails): the paper's "0"
    MIN_ENERGY = "min_energy"  # u^p = u_0 + Kᵀ(KKᵀ)⁻¹(r − K u_0) about u_0 = δ_p: the paper's minimum-energy choice


@dataclass(frozen=True)
class MOICSettings:
    """MOIC, eq. 5: ``min ‖y_des − Gδ‖₁ + λ‖W_p(δ − δ_p)‖₁`` over the rate-limited box."""

    lam: float = 0.01                 # λ, relative weight of the secondary objective (DESIGN.md §4)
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


@dataclass(frozen=True)
class MPCASettings:
    """MPCA: horizon, sample time and the two stages' settings."""

    horizon: int = 10                      # N (paper §IV)
    dt_s: float = 0.02                     # T_s (paper §IV)
    effectiveness_refresh_change: float = 1e-3  # refresh the QP matrices when ‖G − G_used‖/‖G_used‖ exceeds this
    # (G moves ~1e-5 per step in the closed loop, measured: the matrices refresh every ~100 steps, and a
    # refactorisation is the largest single cost of a step. The unallocated acceleration uses the current G.)
    target: TargetSettings = field(default_factory=TargetSettings)
    tracking: TrackingSettings = field(default_factory=TrackingSettings)
    osqp: OsqpSettings = field(default_factory=OsqpSettings)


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
        elif isinstance(current, Enum):
            kwargs[name] = type(current)(value)
        else:
            kwargs[name] = type(current)(value)
    return replace(base, **kwargs)
