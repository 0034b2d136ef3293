"""Runs through the deadline monitor: every run starts from the same state, on solvers set up in idle time."""
from __future__ import annotations

import numpy as np

from mpca.schemas.contract import Demand, Failure, FailureKind
from mpca.schemas.vehicle import load_vehicle
from mpca.service.monitor import FallbackChain, StepMonitor

VEHICLE = load_vehicle()
G = VEHICLE.effectiveness()


def demands(n: int = 40):
    rng = np.random.default_rng(3)
    for k in range(n):
        y = G @ np.radians([2, -1, 3, 0, 1, 5]) * np.sin(0.2 * k) + rng.normal(0, 0.01, 3)
        yield Demand(y_des=y, effectiveness=G, preview=np.tile(y, (10, 1)), sequence=k)


def fly(monitor: StepMonitor, run_id: int) -> np.ndarray:
    return np.array([monitor.step(d, run_id, d.sequence, arrival_s=monitor.clock(), lockstep=True).command_rad
                     for d in demands()])


def test_a_second_run_starts_on_a_spare_chain_and_repeats_the_first_bit_for_bit():
    monitor = StepMonitor(VEHICLE, lambda: FallbackChain.default(VEHICLE))
    monitor.warm_up()
    first_chain = monitor.chain
    first = fly(monitor, run_id=1)
    monitor.make_spare()                           # idle time between the runs
    spare = monitor._spare
    assert spare is not None and spare is not first_chain
    second = fly(monitor, run_id=2)
    assert monitor.chain is spare                  # the new run took the spare, set up before its first demand
    np.testing.assert_array_equal(first, second)


def test_failures_in_force_carry_over_to_the_next_run():
    monitor = StepMonitor(VEHICLE, lambda: FallbackChain.default(VEHICLE))
    monitor.warm_up()
    lock = Failure(surface=2, kind=FailureKind.LOCKED, position_rad=np.radians(-1.5))
    monitor.set_failure(lock)
    fly(monitor, run_id=1)
    monitor.make_spare()
    second = fly(monitor, run_id=2)
    assert monitor.failure_mask == 1 << 2
    assert np.all(np.abs(second[:, 2] - lock.position_rad) <= np.radians(0.05) + 1e-12)


def test_without_a_chain_maker_a_new_run_resets_the_same_chain():
    chain = FallbackChain.default(VEHICLE)
    monitor = StepMonitor(VEHICLE, chain)
    monitor.warm_up()
    fly(monitor, run_id=1)
    monitor.make_spare()                           # nothing to make it from
    fly(monitor, run_id=2)
    assert monitor.chain is chain
