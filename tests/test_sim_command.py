"""The approach-and-landing rate command (sim_client/command.py, docs/design.md §3)."""
import math

import numpy as np

from mpca.sim_client.command import DURATION_S, PITCH_SCHEDULE_DEG_S, TRANSITION_S, pitch_rate_command, rate_command

T = np.linspace(0.0, DURATION_S, 50001)


def test_shape_scalar_and_array():
    assert rate_command(1.0).shape == (3,)
    assert rate_command(T).shape == (len(T), 3)
    assert isinstance(pitch_rate_command(7.0), float)
    np.testing.assert_array_equal(rate_command(T[::997]), np.array([rate_command(t) for t in T[::997]]))


def test_bounded_and_pitch_only():
    w = rate_command(T)
    assert np.all(w[:, 0] == 0.0) and np.all(w[:, 2] == 0.0)
    assert np.max(np.abs(w[:, 1])) <= math.radians(5.0) + 1e-15
    assert math.isclose(w[:, 1].max(), math.radians(5.0)) and math.isclose(w[:, 1].min(), math.radians(-5.0))


def test_levels_holds_and_smooth_transitions():
    q = np.degrees(rate_command(T)[:, 1])
    prev = 0.0
    for start, level in PITCH_SCHEDULE_DEG_S:
        assert math.isclose(pitch_rate_command(start), math.radians(prev), abs_tol=1e-15)
        mid = math.degrees(pitch_rate_command(start + TRANSITION_S / 2))
        assert math.isclose(mid, (prev + level) / 2, abs_tol=1e-9)
        assert math.isclose(math.degrees(pitch_rate_command(start + TRANSITION_S)), level, abs_tol=1e-12)
        prev = level
    assert len({lvl for _, lvl in PITCH_SCHEDULE_DEG_S}) >= 5  # varied: several distinct levels
    # continuous and C¹: slope never exceeds the cosine blend's peak π/(2T)·|ΔL|, no jumps
    steps = np.abs(np.diff([0.0] + [lvl for _, lvl in PITCH_SCHEDULE_DEG_S]))
    slope = np.abs(np.diff(q)) / (T[1] - T[0])
    assert slope.max() <= math.pi / (2 * TRANSITION_S) * steps.max() * 1.0001
    assert np.abs(np.diff(slope)).max() < 1e-2  # the slope itself is continuous (no kinks at blend ends)
    assert rate_command(DURATION_S)[1] == 0.0 and rate_command(DURATION_S + 5.0)[1] == 0.0
