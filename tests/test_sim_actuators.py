"""Truth actuators (sim_client/actuators.py): Fig. 3 second-order surfaces with rate and position limits."""
import math

import numpy as np
import pytest
from scipy.linalg import expm

from mpca.schemas.contract import Failure, FailureKind
from mpca.schemas.vehicle import load_vehicle
from mpca.sim_client.actuators import TruthActuators
from mpca.sim_client.scenarios import LOCK_IN_PLACE

VEH = load_vehicle().with_actuators(0.5, {"wing": 20.0, "tail": 12.0, "body": 10.0})
LO, HI, RMAX = VEH.lower_rad, VEH.upper_rad, VEH.rate_max_rad_s


def violent_commands(steps=600, seed=0, hold=(3, 90)):
    """Commands beyond the limits and fast reversals, each held for a random number of 20 ms steps.

    Surface i takes the levels in turn, shifted by i, so every surface sees every level.
    """
    levels = np.radians([90.0, -22.0, -90.0, 22.0, 35.0, -35.0, 0.0])
    rng = np.random.default_rng(seed)
    out, block, left = [], -1, 0
    for _ in range(steps):
        if left == 0:
            left, block = int(rng.integers(*hold)), block + 1
        left -= 1
        out.append(levels[(block + np.arange(VEH.m)) % len(levels)])
    return out


def test_respects_rate_and_position_limits_under_violent_commands():
    act = TruthActuators(VEH)
    act.reset(np.zeros(VEH.m))
    trajs, hit_rate, hit_hi, hit_lo = [], np.zeros(VEH.m, bool), np.zeros(VEH.m, bool), np.zeros(VEH.m, bool)
    at_limit = 0
    for c in violent_commands():
        trajs.append(act.step(c).copy()[1:])
        assert np.all(np.abs(act.rate) <= RMAX)
        assert np.all(act.rate[act.delta == HI] <= 0.0) and np.all(act.rate[act.delta == LO] >= 0.0)  # no push out
        at_limit += int(np.sum((act.delta == HI) | (act.delta == LO)))
        hit_rate |= np.isclose(np.abs(act.rate), RMAX)
        hit_lo |= (trajs[-1] == LO).any(axis=0)
        hit_hi |= (trajs[-1] == HI).any(axis=0)
    t = np.concatenate([np.zeros((1, VEH.m))] + trajs)
    assert np.all(t >= LO) and np.all(t <= HI)
    # the rate seen in the 1 ms trajectory stays at the limit (up to the substep's discretisation)
    assert np.max(np.abs(np.diff(t, axis=0)) / act.h / RMAX) < 1.0 + 1e-4
    assert hit_rate.all() and hit_hi.all() and hit_lo.all() and at_limit > 0  # the test really drove every limit


def test_saturated_response_matches_fine_reference():
    """Against an independent 20 µs semi-implicit Euler of Fig. 3 with the same saturations."""
    act = TruthActuators(VEH)
    act.reset(np.zeros(VEH.m))
    d, r = np.zeros(VEH.m), np.zeros(VEH.m)
    zeta, wn, h = VEH.zeta, VEH.omega_n_rad_s, 2e-5
    worst = 0.0
    for c in violent_commands(60, seed=3, hold=(5, 25)):
        act.step(c)
        u = np.clip(c, LO, HI)
        for _ in range(1000):
            r = np.clip(r + h * (wn ** 2 * (u - d) - 2 * zeta * wn * r), -RMAX, RMAX)
            d = d + h * r
            d, r = np.where(d > HI, HI, d), np.where(d > HI, np.minimum(r, 0), r)
            d, r = np.where(d < LO, LO, d), np.where(d < LO, np.maximum(r, 0), r)
        worst = max(worst, np.max(np.abs(d - act.delta)))
    assert worst < math.radians(0.01)


def test_inside_limits_equals_exact_linear_discretisation():
    act = TruthActuators(VEH)
    act.reset(VEH.preferred_rad)
    x = np.concatenate([VEH.preferred_rad, np.zeros(VEH.m)])
    cmd = VEH.preferred_rad + np.radians(0.5)
    for _ in range(10):
        act.step(cmd)
    for i in range(VEH.m):
        z, w = VEH.zeta[i], VEH.omega_n_rad_s[i]
        aug = np.array([[0, 1, 0], [-w * w, -2 * z * w, w * w], [0, 0, 0]]) * 0.2
        expect = expm(aug) @ np.array([x[i], x[VEH.m + i], cmd[i]])
        assert act.delta[i] == pytest.approx(expect[0], abs=1e-12)
        assert act.rate[i] == pytest.approx(expect[1], abs=1e-10)


def test_locked_surface_stays_exactly_where_it_locked():
    act = TruthActuators(VEH)
    act.reset(np.zeros(VEH.m))
    for c in violent_commands(20):
        act.step(c)
    pos = act.apply_failure(Failure(surface=2, kind=FailureKind.LOCKED, position_rad=LOCK_IN_PLACE))
    assert pos == act.delta[2]
    others = []
    for c in violent_commands(200, seed=5):
        traj = act.step(c)
        assert np.all(traj[:, 2] == pos) and act.delta[2] == pos and act.rate[2] == 0.0
        others.append(act.delta[[0, 1, 3]])
    assert np.all(np.ptp(others, axis=0) > 0.2)  # the others kept moving
    act.apply_failure(Failure(surface=0, kind=FailureKind.LOCKED, position_rad=math.radians(-1.5)))
    act.step(np.full(VEH.m, 0.5))
    assert act.delta[0] == math.radians(-1.5)
    with pytest.raises(ValueError, match="position_rad"):
        act.apply_failure(Failure(surface=1, kind=FailureKind.LOCKED, position_rad=1.0))
    with pytest.raises(ValueError, match="surface"):
        act.apply_failure(Failure(surface=9, kind=FailureKind.LOCKED))


def test_floating_tracks_minus_alpha_and_loss_moves_normally():
    act = TruthActuators(VEH)
    act.reset(np.zeros(VEH.m))
    act.apply_failure(Failure(surface=0, kind=FailureKind.FLOATING))
    act.apply_failure(Failure(surface=1, kind=FailureKind.LOSS, loss_fraction=0.5))
    alpha = math.radians(8.0)
    first = None
    for _ in range(150):
        act.step(np.full(VEH.m, math.radians(10.0)), alpha)
        first = act.delta[0] if first is None else first
    assert act.delta[0] == pytest.approx(-alpha, abs=1e-6)
    assert -alpha < first < 0.0  # it lags, with the actuator's own dynamics
    assert act.delta[1] == pytest.approx(math.radians(10.0), abs=1e-6)
    act.apply_failure(Failure(surface=0, kind=FailureKind.NONE))
    for _ in range(150):
        act.step(np.full(VEH.m, math.radians(10.0)), alpha)
    assert act.delta[0] == pytest.approx(math.radians(10.0), abs=1e-6)


def test_ideal_actuators_follow_the_command_at_once():
    act = TruthActuators(VEH, ideal=True)
    act.reset(np.zeros(VEH.m))
    cmd = np.radians([40.0, -3.0, 2.0, 1.0, 5.0, 20.0])
    traj = act.step(cmd)
    assert np.all(traj[1:] == cmd) and np.all(act.delta == cmd) and np.all(act.rate == 0.0)
