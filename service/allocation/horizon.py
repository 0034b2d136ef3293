"""Pieces the MPCA stages share: the model as equality rows over the horizon, per-step views, previews.

The tracking QP keeps the inputs ū_0..ū_{N−1} and the states x̄_1..x̄_N as variables (the sparse form of eq. 10),
so the model enters as equality rows and G only as a few small blocks (:func:`add_dynamics`); the target QP is
condensed (``target.py``) and uses only the per-step views and the preview.
"""
from __future__ import annotations

import numpy as np

from .actuator import ActuatorModel
from .qp import PatternBuilder


def add_dynamics(builder: PatternBuilder, model: ActuatorModel, horizon: int, row: int, u_col: int,
                 x_col: int) -> None:
    """Rows ``row .. row + 2mN``: x_{i+1} − A x_i − B u_i = 0 (i ≥ 1) and x_1 − B u_0 = A x_0 (eq. 7).

    The right-hand side of the first block, A x_0, is the caller's to write into lb = ub.
    """
    n, m = model.b.shape
    for i in range(horizon):
        r = row + i * n
        builder.add_diagonal(r, x_col + i * n, np.ones(n))
        builder.add(r, u_col + i * m, -model.b, pattern=model.b != 0)
        if i > 0:
            builder.add(r, x_col + (i - 1) * n, -model.a, pattern=model.a != 0)


def per_step(vector: np.ndarray, start: int, width: int, horizon: int) -> np.ndarray:
    """A (horizon, width) view of a per-step block of ``vector``, for broadcast writes."""
    return vector[start:start + width * horizon].reshape(horizon, width)


def preview_horizon(y_des: np.ndarray, preview: np.ndarray | None, horizon: int) -> np.ndarray:
    """r_{k+1} … r_{k+N} (N, 3): the preview, its last row held where it is shorter than N; y_des held
    throughout when there is none (docs/design.md §3: a client without a preview gets "hold the last demand")."""
    r = np.empty((horizon, 3))
    if preview is None or len(preview) == 0:
        r[:] = y_des
        return r
    n = min(len(preview), horizon)
    r[:n] = preview[:n]
    r[n:] = preview[n - 1]
    return r
