"""Body-rate command for the approach-and-landing segment (docs/design.md §3; stands in for the paper's Fig. 4).

The paper's command data are not public. This one keeps what the paper states: 50 s, pitch motion only,
pitch-rate doublets and holds within ±5 deg/s, smooth 2 s transitions; roll and yaw rate zero.

    p_cmd(t) = r_cmd(t) = 0
    q_cmd(t) = Σ_j (L_j − L_{j−1}) · s((t − t_j) / T),   T = 2 s,  L_0 = 0
    s(u)     = ½ (1 − cos(π · clip(u, 0, 1)))            (cosine blend: C¹, monotone, 0 → 1)

with the transition start times t_j and the levels L_j of :data:`PITCH_SCHEDULE_DEG_S`:

    0 → +5 (pull-up) → 0 → −5 (push-over) → −2 (glide) → +3 → 0 → +4 / −4 (doublet) → 0 → +3 (flare) → 0 deg/s

Transitions never overlap, so q_cmd always lies between two neighbouring levels and |q_cmd| ≤ 5 deg/s.
After the last transition the command holds its final level (0) for ever, so a preview past 50 s is defined.
"""
from __future__ import annotations

import math

import numpy as np

DURATION_S = 50.0
TRANSITION_S = 2.0
MAX_RATE_DEG_S = 5.0

# (start of the 2 s transition [s], pitch-rate level reached at its end [deg/s])
PITCH_SCHEDULE_DEG_S: tuple[tuple[float, float], ...] = (
    (3.0, 5.0),    # pull-up
    (8.0, 0.0),
    (12.0, -5.0),  # push-over
    (17.0, -2.0),  # steady glide
    (22.0, 3.0),
    (26.0, 0.0),
    (30.0, 4.0),   # doublet
    (33.0, -4.0),
    (36.0, 0.0),
    (41.0, 3.0),   # flare
    (46.0, 0.0),
)

_STARTS = np.array([t for t, _ in PITCH_SCHEDULE_DEG_S])
_STEPS_RAD_S = np.radians(np.diff(np.concatenate([[0.0], [lvl for _, lvl in PITCH_SCHEDULE_DEG_S]])))


def pitch_rate_command(t_s: float | np.ndarray) -> float | np.ndarray:
    """q_cmd(t) in rad/s (formula in the module docstring); scalar in, float out; array in, array out."""
    t = np.asarray(t_s, dtype=float)
    u = np.clip((t[..., None] - _STARTS) / TRANSITION_S, 0.0, 1.0)
    q = (0.5 * (1.0 - np.cos(math.pi * u)) * _STEPS_RAD_S).sum(axis=-1)
    return float(q) if q.ndim == 0 else q


def rate_command(t_s: float | np.ndarray) -> np.ndarray:
    """ω_cmd(t) = [p_cmd, q_cmd, r_cmd] in rad/s: shape (3,) for a scalar time, (n, 3) for n times."""
    q = np.asarray(pitch_rate_command(t_s), dtype=float)
    out = np.zeros(q.shape + (3,))
    out[..., 1] = q
    return out
