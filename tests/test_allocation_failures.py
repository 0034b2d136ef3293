"""Failures (docs/design.md §3, paper §IV.B) through the public Allocator and through apply_failures.

LOCKED at p: every command for the surface stays in [p − 0.05 deg, p + 0.05 deg] from the step after the report,
for MPCA and MOIC, with and without a measured actuator state; LOSS scales the surface's column of G by (1 − f);
FLOATING holds the surface at its measured position (± the same band), re-read every step.
"""
import math

import numpy as np
import pytest

from mpca.service.allocation.actuator import ActuatorModel
from mpca.service.allocation.effectiveness import LOCK_HALF_BAND_RAD, FailureSet, apply_failures
from mpca.schemas.contract import USABLE, Demand, Failure, FailureKind
from mpca.service.allocator import Allocator
from mpca.schemas.vehicle import load_vehicle

VEHICLE = load_vehicle()
G = VEHICLE.effectiveness()
MODEL = ActuatorModel.from_vehicle(VEHICLE)
M = VEHICLE.m
LO, HI = VEHICLE.lower_rad, VEHICLE.upper_rad
METHODS = ["mpca", "moic"]


def wandering_demands(steps, seed, scale=1.2):
    """Demands from deflections that sweep up to ``scale`` × the half range (some out of reach), θ drifting."""
    rng = np.random.default_rng(seed)
    centre, half = 0.5 * (HI + LO), 0.5 * (HI - LO)
    t = np.arange(steps) * 0.02
    freq, phase = rng.uniform(0.3, 1.0, M), rng.uniform(0, 2 * math.pi, M)
    path = centre + scale * half * np.sin(2 * math.pi * freq * t[:, None] + phase)
    g = G[None] * (1.0 + 0.05 * np.sin(2 * math.pi * 0.2 * t))[:, None, None]
    return [(g[k], g[k] @ path[k]) for k in range(steps)]


def drive(allocator, demands, measured=True, stuck=None, floating=None):
    """Step through ``demands``, closing the state on the linear model; ``stuck`` = (j, p) holds surface j at p,
    ``floating`` = (j, position(k)) moves surface j on its own. Returns the commands and the measured positions."""
    x = np.concatenate([VEHICLE.preferred_rad, np.zeros(M)])
    commands, positions = [], []
    for k, (g, y) in enumerate(demands):
        if stuck is not None:
            x[stuck[0]], x[M + stuck[0]] = stuck[1], 0.0
        if floating is not None:
            x[floating[0]], x[M + floating[0]] = floating[1](k), 0.0
        positions.append(x[:M].copy())
        result = allocator.step(Demand(y_des=y, effectiveness=g, actuator_state=x.copy() if measured else None))
        assert result.status in USABLE
        commands.append(result.command_rad)
        x = MODEL.predict(x, result.command_rad)
    return np.array(commands), np.array(positions)


def in_band(values, centre):
    return np.all((centre - LOCK_HALF_BAND_RAD <= values) & (values <= centre + LOCK_HALF_BAND_RAD))


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("measured", [True, False], ids=["measured", "estimated"])
@pytest.mark.parametrize("surface, position_deg", [(0, 0.0), (2, -1.5), (4, 12.0), (5, 3.0)],
                         ids=["right_flap@0", "right_tail@-1.5", "body_flap@12", "speed_brake@3"])
def test_locked_surface_commands_stay_in_the_band_from_the_next_step(method, measured, surface, position_deg):
    allocator = Allocator(VEHICLE, method)
    demands = wandering_demands(140, seed=surface)
    p = math.radians(position_deg)
    healthy, _ = drive(allocator, demands[:40], measured)
    assert np.max(np.abs(healthy[:, surface] - p)) > math.radians(2.0)  # it was elsewhere before the failure
    allocator.set_failure(Failure(surface, FailureKind.LOCKED, position_rad=p))
    locked, _ = drive(allocator, demands[40:], measured, stuck=(surface, p) if measured else None)
    assert in_band(locked[:, surface], p)
    assert np.all(locked >= LO) and np.all(locked <= HI)


@pytest.mark.parametrize("method", METHODS)
def test_clearing_a_lock_frees_the_surface(method):
    allocator = Allocator(VEHICLE, method)
    demands = wandering_demands(150, seed=3)
    allocator.set_failure(Failure(0, FailureKind.LOCKED, position_rad=0.0))
    locked, _ = drive(allocator, demands[:50])
    assert in_band(locked[:, 0], 0.0)
    allocator.set_failure(Failure(0, FailureKind.NONE))
    free, _ = drive(allocator, demands[50:])
    assert np.max(np.abs(free[:, 0])) > math.radians(5.0)


@pytest.mark.parametrize("method", METHODS)
def test_locked_at_a_limit_never_commands_beyond_the_limit(method):
    allocator = Allocator(VEHICLE, method)
    allocator.set_failure(Failure(0, FailureKind.LOCKED, position_rad=math.radians(30.0)))
    y = G @ np.radians([40.0, 0.0, 0.0, 0.0, 5.0, 20.0])
    commands = [allocator.step(Demand(y_des=y, effectiveness=G)).command_rad for _ in range(60)]
    assert np.all(np.array(commands)[:, 0] <= HI[0])


def test_apply_failures_locked_loss_floating():
    position = np.radians([1.0, 2.0, 3.0, 4.0, 7.5, 21.0])
    failures = FailureSet().with_failure(Failure(0, FailureKind.LOCKED, position_rad=math.radians(-2.0))) \
        .with_failure(Failure(1, FailureKind.LOSS, loss_fraction=0.25)) \
        .with_failure(Failure(4, FailureKind.FLOATING))
    g_in, lo_in, hi_in = G.copy(), LO.copy(), HI.copy()
    g, lower, upper = apply_failures(G, LO, HI, failures, position)
    # LOSS: column 1 scaled, nothing else in G changes; limits untouched
    np.testing.assert_array_equal(g[:, 1], 0.75 * G[:, 1])
    np.testing.assert_array_equal(np.delete(g, 1, axis=1), np.delete(G, 1, axis=1))
    assert lower[1] == LO[1] and upper[1] == HI[1]
    # LOCKED: band about the lock position; FLOATING: band about the present position; columns kept
    assert (lower[0], upper[0]) == (math.radians(-2.0) - LOCK_HALF_BAND_RAD, math.radians(-2.0) + LOCK_HALF_BAND_RAD)
    assert (lower[4], upper[4]) == (position[4] - LOCK_HALF_BAND_RAD, position[4] + LOCK_HALF_BAND_RAD)
    np.testing.assert_array_equal(g[:, [0, 4]], G[:, [0, 4]])
    assert math.isclose(math.degrees(LOCK_HALF_BAND_RAD), 0.05)
    # healthy surfaces keep their limits, and the inputs are not modified
    np.testing.assert_array_equal(lower[[2, 3, 5]], LO[[2, 3, 5]])
    np.testing.assert_array_equal(upper[[2, 3, 5]], HI[[2, 3, 5]])
    np.testing.assert_array_equal(G, g_in)
    np.testing.assert_array_equal(LO, lo_in)
    np.testing.assert_array_equal(HI, hi_in)
    assert failures.mask == 0b10011


def test_failure_set_replaces_and_clears():
    f = FailureSet().with_failure(Failure(2, FailureKind.LOCKED, position_rad=0.1))
    f = f.with_failure(Failure(2, FailureKind.LOSS, loss_fraction=0.5))
    assert len(f.failures) == 1 and f.failures[0].kind == FailureKind.LOSS
    assert f.with_failure(Failure(2, FailureKind.NONE)) == FailureSet()


@pytest.mark.parametrize("fraction", [0.5, 1.0])
def test_moic_allocates_with_the_scaled_column_under_loss(fraction):
    """A reachable demand is met by the *degraded* vehicle: G_loss δ = y exactly, G_healthy δ ≠ y."""
    allocator = Allocator(VEHICLE, "moic")
    allocator.set_failure(Failure(1, FailureKind.LOSS, loss_fraction=fraction))
    g_loss = G.copy()
    g_loss[:, 1] *= 1.0 - fraction
    y = G @ np.radians([4.0, -4.0, 3.0, -3.0, 5.0, 20.0])  # reachable with the left flap at any effectiveness
    for _ in range(10):
        result = allocator.step(Demand(y_des=y, effectiveness=G))
    np.testing.assert_allclose(g_loss @ result.command_rad, y, rtol=0, atol=1e-9)
    np.testing.assert_allclose(result.unallocated, y - g_loss @ result.command_rad, atol=1e-12)
    if fraction < 1.0:  # the allocator counted on the weaker flap: the healthy G would miss
        assert np.max(np.abs(G @ result.command_rad - y)) > 1e-3
    else:  # a surface with no effect goes to its preferred deflection (the λ term)
        assert result.command_rad[1] == pytest.approx(VEHICLE.preferred_rad[1], abs=1e-12)


def test_mpca_reports_unallocated_with_the_scaled_column_under_loss():
    allocator = Allocator(VEHICLE, "mpca")
    allocator.set_failure(Failure(1, FailureKind.LOSS, loss_fraction=0.5))
    g_loss = G.copy()
    g_loss[:, 1] *= 0.5
    x = np.concatenate([VEHICLE.preferred_rad, np.zeros(M)])
    y = G @ np.radians([4.0, -4.0, 3.0, -3.0, 5.0, 20.0])
    for _ in range(20):
        result = allocator.step(Demand(y_des=y, effectiveness=G, actuator_state=x.copy()))
        x_next = MODEL.predict(x, result.command_rad)
        np.testing.assert_allclose(result.unallocated, y - g_loss @ x_next[:M], rtol=0, atol=1e-12)
        x = x_next


@pytest.mark.parametrize("method", METHODS)
def test_floating_surface_is_held_at_its_measured_position(method):
    allocator = Allocator(VEHICLE, method)
    j = 4  # body flap, trailing with the flow: a slow 4 deg wander about 5 deg
    position = lambda k: math.radians(5.0 + 4.0 * math.sin(2 * math.pi * 0.3 * k * 0.02))  # noqa: E731
    allocator.set_failure(Failure(j, FailureKind.FLOATING))
    demands = wandering_demands(150, seed=8)
    commands, positions = drive(allocator, demands, floating=(j, position))
    for k in range(len(commands)):
        assert in_band(commands[k, j], positions[k, j])
    assert np.ptp(commands[:, j]) > math.radians(4.0)  # it followed the measurement, not a fixed point


def test_failure_for_an_unknown_surface_is_refused():
    allocator = Allocator(VEHICLE, "mpca")
    with pytest.raises(ValueError, match="surface 6"):
        allocator.set_failure(Failure(6, FailureKind.LOCKED))
    with pytest.raises(ValueError, match="loss fraction"):
        allocator.set_failure(Failure(1, FailureKind.LOSS, loss_fraction=1.5))
    with pytest.raises(ValueError, match="not finite"):
        allocator.set_failure(Failure(1, FailureKind.LOCKED, position_rad=float("nan")))


def test_mpca_keeps_the_failed_limits_between_steps_exactly_as_apply_failures_gives_them():
    """MPCA keeps the limits and G's column factors while the failures stay the same (none floating): every step
    still gets exactly apply_failures' G and limits, through a sequence of failure changes, and a G array the
    caller changes afterwards does not change the one MPCA used."""
    from mpca.service.allocation.mpca import MPCA
    mpca = MPCA(VEHICLE)
    changes = {3: Failure(1, FailureKind.LOSS, loss_fraction=0.25), 6: Failure(2, FailureKind.LOCKED,
               position_rad=math.radians(-1.5)), 9: Failure(4, FailureKind.FLOATING), 12: Failure(4, FailureKind.NONE),
               14: Failure(1, FailureKind.NONE), 16: Failure(2, FailureKind.NONE)}
    rng = np.random.default_rng(3)
    for k in range(18):
        if k in changes:
            mpca.set_failure(changes[k])
        g, position = G * (1.0 + 0.01 * k), rng.uniform(LO, HI)
        got = mpca._failed_model(g, position)
        expected = apply_failures(g, LO, HI, mpca.state.failures, position)
        for mine, theirs in zip(got, expected):
            assert np.array_equal(mine, theirs)
        g *= 2.0   # the caller reuses its array
        assert np.array_equal(got[0], expected[0])
