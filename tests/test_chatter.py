"""Command smoothness: the chatter measures (sim_client.chatter) on hand-made series."""
import math

import numpy as np
import pytest

from sim_client.chatter import REVERSAL_DEG, chatter_metrics, surface_chatter

DT = 0.02


# ---- the measures ---------------------------------------------------------------------------------------------------
def test_smooth_command_that_the_surface_follows_has_no_chatter():
    t = DT * np.arange(500)
    deflection = np.radians(2.0 * np.sin(2 * math.pi * 0.5 * t))
    command = np.roll(deflection, -3)          # a lead of three steps: same travel, same shape
    command[-3:] = deflection[-1]
    s = surface_chatter(command, deflection)
    assert s.travel_ratio == pytest.approx(1.0, abs=0.02)
    assert s.reversal_share == 0.0
    assert s.high_frequency_share < 0.01            # the hold at the end leaks a little above 5 Hz
    assert s.max_jump_deg == pytest.approx(2.0 * 2 * math.pi * 0.5 * DT, rel=0.01)   # the sine's largest slope


def test_period_two_oscillation_about_a_smooth_path_is_all_chatter():
    n = 400
    deflection = np.radians(np.linspace(1.0, 2.0, n))
    command = deflection + np.radians(0.3) * (-1.0) ** np.arange(n)      # ±0.3 deg at 25 Hz
    s = surface_chatter(command, deflection)
    assert s.reversal_share == 1.0                 # every step reverses by 0.6 deg (one step's ramp aside)
    assert s.high_frequency_share > 0.99
    assert s.max_jump_deg == pytest.approx(0.6, abs=0.01)
    assert s.travel_ratio == pytest.approx(0.6 * (n - 1) / 1.0, rel=0.01)


def test_reversals_count_only_above_the_threshold():
    small, large = math.radians(0.8 * REVERSAL_DEG), math.radians(1.5 * REVERSAL_DEG)
    command = np.array([0.0, small, 0.0, large, 0.0, 0.0])   # Δc = +s, −s, +L, −L, 0
    s = surface_chatter(command, np.zeros(6))
    assert s.reversal_share == pytest.approx(2 / 4)          # −s is too small; +L, −L reverse by more
    assert s.travel_ratio is None                            # no deflection travel: no ratio


def test_overall_pools_the_travels_and_takes_the_worst_surface():
    n = 300
    smooth = np.radians(np.linspace(0.0, 3.0, n))
    chatter = smooth + np.radians(0.2) * (-1.0) ** np.arange(n)
    out = chatter_metrics(np.column_stack([smooth, chatter]), np.column_stack([smooth, smooth]), ["a", "b"])
    per = out["surfaces"]
    assert per["a"]["reversal_share"] == 0.0 and per["b"]["reversal_share"] == 1.0
    assert out["overall"]["reversal_share"] == 1.0 and out["overall"]["reversal_worst_surface"] == "b"
    total_cmd = per["a"]["command_travel_deg"] + per["b"]["command_travel_deg"]
    assert out["overall"]["travel_ratio"] == pytest.approx(total_cmd / 6.0, rel=1e-6)
    assert out["overall"]["max_jump_deg"] == pytest.approx(per["b"]["max_jump_deg"])
