"""The daemon's rehearsals: the next real-time demand forecast from the client's clock; a rehearsal runs on a shadow
chain with the live failures and never changes a command; it gives way to a waiting demand; lockstep runs are never
rehearsed."""
from __future__ import annotations

import time

import numpy as np
import pytest

from mpca.schemas import wire
from mpca.schemas.contract import SAMPLE_PERIOD_S, Demand, Failure, FailureKind, StatusFlags
from mpca.schemas.vehicle import load_vehicle
from mpca.service import cli as daemon_cli
from mpca.service.daemon import AllocatorDaemon
from mpca.service.monitor import STALE_PERIODS, FallbackChain, StepMonitor
from mpca.service import rehearsal as rehearsal_module
from mpca.service.rehearsal import ArrivalForecast, cpu_times, idle_share

from .conftest import wait_until

VEHICLE = load_vehicle()
G = VEHICLE.effectiveness()
LOCK = Failure(surface=2, kind=FailureKind.LOCKED, position_rad=np.radians(-1.5))


def packets(n: int, lockstep: bool = False, run_id: int = 7):
    rng = np.random.default_rng(5)
    for k in range(n):
        y = G @ np.radians([2, -1, 3, 0, 1, 5]) * np.sin(0.2 * k) + rng.normal(0, 0.01, 3)
        demand = Demand(y_des=y, effectiveness=G, preview=np.tile(y, (10, 1)), sequence=k)
        yield wire.encode_demand(demand, run_id=run_id, time_usec=20_000 * k, new_run=k == 0, lockstep=lockstep,
                                 failure_mask=0 if k < 10 else 1 << LOCK.surface)


def daemon(rehearse: bool) -> AllocatorDaemon:
    monitor = StepMonitor(VEHICLE, lambda: FallbackChain.default(VEHICLE))
    monitor.warm_up()
    result = AllocatorDaemon(monitor, rehearsal_lead_s=0.002 if rehearse else None)
    if rehearse:
        result.rehearsal.shadow.monitor.warm_up()
    return result


def serve(target: AllocatorDaemon, data: bytes) -> wire.CommandsReport:
    answers = []
    target.serve_demand(data, time.perf_counter(), lambda outcome, packet: answers.append(packet))
    assert len(answers) == 1
    return wire.decode_commands_packet(answers[0], VEHICLE.m)


def test_the_forecast_is_the_clients_clock_plus_the_least_transit():
    forecast = ArrivalForecast(SAMPLE_PERIOD_S, keep=50)
    assert forecast.next_s() is None
    rng = np.random.default_rng(1)
    t0, transits = 100.0, 0.0003 + rng.exponential(0.0005, 80)
    for k, transit in enumerate(transits):
        if k != 40:   # one demand lost on the way
            forecast.add(3, k, t0 + k * SAMPLE_PERIOD_S + transit)
    kept = [transit for k, transit in enumerate(transits) if k != 40][-50:]
    assert forecast.next_s() == pytest.approx(t0 + 80 * SAMPLE_PERIOD_S + min(kept), abs=1e-9)
    forecast.add(4, 0, 200.0)                     # another run: its own clock
    assert forecast.next_s() == pytest.approx(200.0 + SAMPLE_PERIOD_S)
    forecast.add(4, 1, 200.5 + SAMPLE_PERIOD_S)   # late: the earlier arrival still sets the clock
    assert forecast.next_s() == pytest.approx(200.0 + 2 * SAMPLE_PERIOD_S)
    forecast.add(4, 0, 300.0)                     # the same run's numbering starts again: a restarted client
    assert forecast.next_s() == pytest.approx(300.0 + SAMPLE_PERIOD_S)


def test_rehearsals_run_on_a_shadow_with_the_live_failures_and_change_no_command():
    """Lockstep demands (no solver time limit: the same numbers every time), each rehearsed by hand as the thread
    rehearses a real-time one: the commands are those of a daemon without rehearsals, bit for bit."""
    plain, rehearsed = daemon(False), daemon(True)
    rehearsal = rehearsed.rehearsal
    for k, data in enumerate(packets(30, lockstep=True)):
        if k == 10:
            for target in (plain, rehearsed):
                target.server.failure(wire.encode_failure(LOCK, run_id=7, time_usec=0))
        a, b = serve(plain, data), serve(rehearsed, data)
        assert np.array_equal(a.command_rad, b.command_rad) and np.array_equal(a.unallocated, b.unallocated)
        clock_free = ~StatusFlags.DEADLINE_MISS   # the one flag the wall clock sets (the step after the lock: ~20 ms)
        assert (a.method, a.status_flags & clock_free, a.iterations) == (b.method, b.status_flags & clock_free,
                                                                         b.iterations)
        # what the thread does: right after the answer when the failures are new to the shadow, else before the
        # next demand
        rehearsal._rehearse(data, reconfigure=rehearsal.live.failures != rehearsal.shadow.monitor.failures)
    shadow = rehearsal.shadow.monitor
    assert rehearsal.rehearsed == 30 and shadow.counters.answered == 30
    assert shadow.failures == rehearsed.monitor.failures and set(shadow.failures) == {LOCK.surface}
    assert shadow.chain is not rehearsed.monitor.chain


def test_a_rehearsal_gives_way_to_a_waiting_demand():
    target = daemon(True)
    serve(target, next(packets(1)))
    target._waiting = True                        # a transport's thread is at the step lock
    target.rehearsal._rehearse(target.rehearsal._last, reconfigure=False)
    assert target.rehearsal.dropped == 1 and target.rehearsal.shadow.monitor.counters.received == 0


def test_a_rehearsal_just_before_a_demand_leaves_new_failures_to_the_one_after_the_answer():
    """A client reports a failure right before its next demand: a rehearsal due then would reconfigure the shadow
    (milliseconds) while that demand waits. It is dropped; the next one, right after the answer, takes them on."""
    target = daemon(True)
    rehearsal = target.rehearsal
    data = next(packets(1))
    serve(target, data)
    target.server.failure(wire.encode_failure(LOCK, run_id=7, time_usec=0))
    rehearsal._rehearse(data, reconfigure=False)
    assert rehearsal.dropped == 1 and rehearsal.shadow.monitor.failures == {}
    rehearsal._rehearse(data, reconfigure=True)
    assert rehearsal.rehearsed == 1 and rehearsal.shadow.monitor.failures == target.monitor.failures


def test_lockstep_demands_are_never_rehearsed():
    target = daemon(True)
    for data in packets(5, lockstep=True):
        serve(target, data)
    assert target.rehearsal.forecast.sequence is None and target.rehearsal._last is None


def test_the_rehearsal_thread_rehearses_a_paced_real_time_run():
    """25 demands 20 ms apart through a started daemon: the thread rehearses before the next one is due (it drops
    one only when it wakes too late, so at least some are rehearsed), and every demand is answered."""
    target = AllocatorDaemon(StepMonitor(VEHICLE, lambda: FallbackChain.default(VEHICLE)))
    target.load.sample = lambda: None              # an idle machine, whatever else runs beside the test
    target.load.busy = False
    target.start([])
    try:
        start = time.perf_counter()
        for k, data in enumerate(packets(25)):
            time.sleep(max(0.0, start + k * SAMPLE_PERIOD_S - time.perf_counter()))
            serve(target, data)
        time.sleep(SAMPLE_PERIOD_S)
        counts = target.timing()["rehearsals"]
    finally:
        target.stop()
        import gc
        gc.unfreeze()
    assert counts["rehearsed"] >= 1 and counts["rehearsed"] + counts["dropped"] <= 25
    assert target.monitor.counters.answered == 25


def test_a_rehearsal_with_new_failures_runs_right_after_the_answer():
    """The shadow reconfigures for failures it has not seen (milliseconds): that rehearsal runs at once, not just
    before the next demand is due (a period of 1 s here, so the usual one would wait ~1 s)."""
    target = AllocatorDaemon(StepMonitor(VEHICLE, lambda: FallbackChain.default(VEHICLE)), period_s=1.0)
    target.load.sample = lambda: None
    target.load.busy = False
    target.start([])
    try:
        target.failure(wire.encode_failure(LOCK, run_id=7, time_usec=0), lambda status: None)
        serve(target, next(packets(1)))
        rehearsal = target.rehearsal
        assert wait_until(lambda: rehearsal.rehearsed == 1, 0.5)
        assert rehearsal.shadow.monitor.failures == target.monitor.failures
    finally:
        target.stop()
        import gc
        gc.unfreeze()


@pytest.mark.parametrize("value", ["-1", "20", "nan"])
def test_the_cli_refuses_a_lead_outside_the_period(value, capsys):
    assert daemon_cli.main(["--rehearse-ms", value, "--listen", "tcp/127.0.0.1:1"]) == 2
    assert "--rehearse-ms" in capsys.readouterr().err


def test_the_shadow_keeps_its_one_chain_through_new_runs():
    """A new run (another client, a restart) sets up no chain in a rehearsal: that work would hold the
    interpreter lock for milliseconds just before a demand."""
    target = daemon(True)
    rehearsal = target.rehearsal
    chain = rehearsal.shadow.monitor.chain
    solvers = chain.primary.target_solver, chain.primary.tracking_solver   # a reset makes new ones
    for run_id in (1, 2, 3):
        time.sleep(STALE_PERIODS * SAMPLE_PERIOD_S * 1.2)   # the last run has gone stale: the next may start
        for data in packets(3, run_id=run_id):
            serve(target, data)
            rehearsal._rehearse(data, reconfigure=False)
    assert rehearsal.shadow.monitor.chain is chain and rehearsal.shadow.monitor.counters.answered == 9
    assert (chain.primary.target_solver, chain.primary.tracking_solver) == solvers
    assert target.monitor.chain is not chain


def test_the_machines_idle_share_comes_from_proc_stat():
    before = cpu_times("cpu  100 5 50 800 20 1 4 10 7 0\ncpu0 1 2 3 4 5 6 7 8 9 0\n")
    assert before == (820, 990)                                  # idle + iowait; the first eight fields
    after = cpu_times("cpu  190 5 60 810 20 1 4 10 7 0\n")
    assert idle_share(before, after) == pytest.approx(10 / 110)
    assert idle_share(after, after) == 1.0


def test_no_rehearsal_while_the_machine_is_busy(tmp_path, monkeypatch):
    """Busy CPUs (idle less than a quarter of the last second): the rehearsal thread skips; idle again: it
    rehearses again. The machine is read from /proc/stat (here a file the test writes); until a second has been
    measured it counts as busy, and where the file cannot be read as idle."""
    stat = tmp_path / "stat"
    monkeypatch.setattr(rehearsal_module, "PROC_STAT", str(stat))
    rehearsal = daemon(True).rehearsal
    load = rehearsal.load
    for user, idle, busy in ((0, 0, True), (100, 10, True), (110, 100, False), (200, 110, True)):
        stat.write_text(f"cpu  {user} 0 0 {idle} 0 0 0 0 0 0\n")
        load.sample()
        assert load.busy is busy
        load._last = (load._last[0] - rehearsal_module.CPU_SAMPLE_S, load._last[1])   # a second on
    stat.unlink()
    load.sample()
    assert load.busy is False
