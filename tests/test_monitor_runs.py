"""Runs through the deadline monitor: every run starts from the same state, on solvers set up in idle time; one run
owns the vehicle id while it is active; a demand that reports a failure not in force is not allocated."""
from __future__ import annotations

import numpy as np

from mpca.schemas.contract import SAMPLE_PERIOD_S, Demand, Failure, FailureKind, Method, RejectCause, StatusFlags
from mpca.schemas.vehicle import load_vehicle
from mpca.service.monitor import STALE_PERIODS, FallbackChain, StepMonitor

from .conftest import wait_until

VEHICLE = load_vehicle()
G = VEHICLE.effectiveness()
LOCK = Failure(surface=2, kind=FailureKind.LOCKED, position_rad=np.radians(-1.5))


class StepClock:
    """The monitor's clock, moved by the test: each demand arrives one period after the last."""

    def __init__(self):
        self.now_s = 0.0

    def __call__(self) -> float:
        return self.now_s

    def tick(self) -> float:
        self.now_s += SAMPLE_PERIOD_S
        return self.now_s

    def pause(self, periods: int) -> None:
        self.now_s += periods * SAMPLE_PERIOD_S


def monitor_with_clock() -> StepMonitor:
    monitor = StepMonitor(VEHICLE, lambda: FallbackChain.default(VEHICLE), clock=StepClock())
    monitor.warm_up()
    return monitor


def demands(n: int = 40):
    rng = np.random.default_rng(3)
    for k in range(n):
        y = G @ np.radians([2, -1, 3, 0, 1, 5]) * np.sin(0.2 * k) + rng.normal(0, 0.01, 3)
        yield Demand(y_des=y, effectiveness=G, preview=np.tile(y, (10, 1)), sequence=k)


def fly(monitor: StepMonitor, run_id: int, failure_mask: int = 0) -> np.ndarray:
    """One run of 40 demands, one period apart, then a pause past STALE_PERIODS: the run is over."""
    commands = np.array([monitor.step(d, run_id, d.sequence, arrival_s=monitor.clock.tick(), lockstep=True,
                                      failure_mask=failure_mask).command_rad for d in demands()])
    monitor.clock.pause(STALE_PERIODS + 1)
    return commands


def test_a_second_run_starts_on_a_spare_chain_and_repeats_the_first_bit_for_bit():
    monitor = monitor_with_clock()
    first_chain = monitor.chain
    first = fly(monitor, run_id=1)
    monitor.make_spare()                           # idle time between the runs
    spare = monitor._spare
    assert spare is not None and spare is not first_chain
    second = fly(monitor, run_id=2)
    assert monitor.chain is spare                  # the new run took the spare, set up before its first demand
    np.testing.assert_array_equal(first, second)


def test_failures_in_force_carry_over_to_the_next_run():
    monitor = monitor_with_clock()
    monitor.set_failure(LOCK)
    fly(monitor, run_id=1)
    monitor.make_spare()
    second = fly(monitor, run_id=2)
    assert monitor.failure_mask == 1 << 2
    assert np.all(np.abs(second[:, 2] - LOCK.position_rad) <= np.radians(0.05) + 1e-12)


def test_a_runs_first_demand_derives_no_matrices():
    monitor = monitor_with_clock()
    fly(monitor, run_id=1)
    monitor.set_failure(LOCK)
    monitor.make_spare()                           # prepared for the lock
    mpca = monitor._spare.stages[0].method
    configured = mpca._configured                  # the nominal G's matrices, with the lock
    assert configured is not None and configured["failures"] == mpca.state.failures
    y = 1.05 * G @ np.radians([2, -1, 3, 0, 1, 5])   # G 5 % off the nominal one: a refresh, written after the answer
    demand = Demand(y_des=y, effectiveness=1.05 * G, preview=np.tile(y, (10, 1)), sequence=0)
    first = monitor.step(demand, 2, 0, arrival_s=monitor.clock.tick(), lockstep=True, failure_mask=1 << 2)
    assert monitor.chain.stages[0].method is mpca and first.method is Method.MPCA
    assert mpca._configured is configured and mpca._refresh_due is not None
    monitor.prepare_next()                         # once the answer is out
    assert mpca._configured is not configured and mpca._refresh_due is None


def test_a_run_starts_from_the_same_state_whatever_was_ready_for_its_failures():
    """The spare prepared for the lock, one prepared before the lock was reported (prepared again when the run
    takes it, or in a piece before), and a first run after start (the chain warmed up at start, prepared for no
    failure, gives way to the spare): the same commands bit for bit."""
    def second_run(spare_before_the_lock: bool, prepared_again: bool = False, first_run: bool = True):
        monitor = monitor_with_clock()
        if first_run:
            fly(monitor, run_id=1)
        if spare_before_the_lock:
            monitor.make_spare()
        monitor.set_failure(LOCK)
        assert monitor.spare_due
        if prepared_again:
            monitor.advance_spare()                # one piece: the spare prepared again for the lock
            assert not monitor.spare_due
        elif not spare_before_the_lock:
            monitor.make_spare()
        return fly(monitor, run_id=2, failure_mask=1 << 2)

    expected = second_run(spare_before_the_lock=False)
    np.testing.assert_array_equal(second_run(spare_before_the_lock=True), expected)
    np.testing.assert_array_equal(second_run(spare_before_the_lock=True, prepared_again=True), expected)
    np.testing.assert_array_equal(second_run(spare_before_the_lock=False, first_run=False), expected)


def test_the_spare_is_made_in_pieces_and_taken_finished_when_a_run_comes_first():
    monitor = monitor_with_clock()
    fly(monitor, run_id=1)
    pieces = 0
    while monitor.spare_due:
        monitor.advance_spare()
        pieces += 1
    assert pieces == 3
    made = fly(monitor, run_id=2)
    monitor.advance_spare()                        # one piece of three
    assert monitor.spare_due
    np.testing.assert_array_equal(fly(monitor, run_id=3), made)   # the run finished it and took it


def test_without_a_chain_maker_a_new_run_resets_the_same_chain():
    chain = FallbackChain.default(VEHICLE)
    monitor = StepMonitor(VEHICLE, chain, clock=StepClock())
    monitor.warm_up()
    fly(monitor, run_id=1)
    monitor.make_spare()                           # nothing to make it from
    fly(monitor, run_id=2)
    assert monitor.chain is chain


def test_while_a_run_is_active_another_runs_demands_and_failures_are_refused_as_run_busy():
    monitor, solo = monitor_with_clock(), monitor_with_clock()
    expected = fly(solo, run_id=1)
    got, steps = [], list(demands())
    for k, d in enumerate(steps):
        got.append(monitor.step(d, 1, d.sequence, arrival_s=monitor.clock.tick(), lockstep=True).command_rad)
        intruder = monitor.step(d, 99, k, arrival_s=monitor.clock(), lockstep=True, new_run=True)
        assert intruder is None and monitor.rejection[0] is RejectCause.RUN_BUSY
        assert not monitor.report_failure(99, LOCK)
    np.testing.assert_array_equal(np.array(got), expected)     # the active run never noticed
    c = monitor.counters
    assert c.rejected_by_cause[RejectCause.RUN_BUSY] == 2 * len(steps) and c.rejected == len(steps)
    assert c.received == c.answered + c.rejected and monitor.failure_mask == 0
    assert monitor.active_run(monitor.clock()) == 1
    monitor.clock.pause(STALE_PERIODS + 1)        # the run has gone stale: the vehicle id is free
    assert monitor.active_run(monitor.clock()) is None
    assert monitor.report_failure(99, LOCK) and monitor.failure_mask == 1 << 2
    assert monitor.step(steps[0], 99, 0, arrival_s=monitor.clock.tick(), new_run=True) is not None
    assert monitor.active_run(monitor.clock()) == 99


def test_a_demand_reporting_a_failure_not_in_force_is_held_and_flagged_unconfirmed():
    monitor = monitor_with_clock()
    steps = list(demands(3))
    first = monitor.step(steps[0], 1, 0, arrival_s=monitor.clock.tick(), failure_mask=1 << 2)
    assert first.flags & StatusFlags.FAILURE_UNCONFIRMED and first.method is Method.HOLD
    np.testing.assert_array_equal(first.command_rad, VEHICLE.preferred_rad)   # nothing allocated
    monitor.report_failure(1, LOCK)                 # the client re-sends its failure
    second = monitor.step(steps[1], 1, 1, arrival_s=monitor.clock.tick(), failure_mask=1 << 2)
    assert not second.flags & StatusFlags.FAILURE_UNCONFIRMED and second.method is not Method.HOLD
    assert abs(second.command_rad[2] - LOCK.position_rad) <= np.radians(0.05) + 1e-12
    # failures the allocator has and the client did not report (a ground station's) need no confirmation
    third = monitor.step(steps[2], 1, 2, arrival_s=monitor.clock.tick(), failure_mask=0)
    assert not third.flags & StatusFlags.FAILURE_UNCONFIRMED and third.flags & StatusFlags.FAILURE_ACTIVE


def test_time_spent_refusing_other_runs_does_not_age_the_active_run():
    """A flood delays the active run's own demands behind it: the vehicle id must not go to the flood for that."""
    monitor = monitor_with_clock()
    steps = list(demands(2))
    monitor.step(steps[0], 1, 0, arrival_s=monitor.clock.tick())
    monitor.clock.pause(STALE_PERIODS + 1)
    monitor.refusing_s = (STALE_PERIODS + 1) * SAMPLE_PERIOD_S   # all that time went on refusing another run
    assert monitor.active_run(monitor.clock()) == 1
    assert monitor.step(steps[0], 99, 0, arrival_s=monitor.clock(), new_run=True) is None
    monitor.refusing_s = 0.0                                        # had it been idle, the run would be over
    assert monitor.active_run(monitor.clock()) is None
    assert monitor.step(steps[1], 1, 1, arrival_s=monitor.clock.tick()) is not None   # the run itself may go on
    assert monitor.refusing_s == 0.0 and monitor.active_run(monitor.clock()) == 1


def test_the_status_carries_where_the_time_of_the_steps_went():
    from mpca.schemas import wire
    from mpca.service.daemon import AllocatorDaemon

    monitor = StepMonitor(VEHICLE, lambda: FallbackChain.default(VEHICLE))
    daemon = AllocatorDaemon(monitor)
    monitor.warm_up()
    answers = []
    for d in demands(10):
        packet = wire.encode_demand(d, run_id=5, time_usec=20_000 * d.sequence, lockstep=True)
        daemon.serve_demand(packet, monitor.clock(), lambda outcome, data: answers.append(data))
    assert len(answers) == 10 and len(daemon.server.stages.samples) == 10
    status = wire.decode_status(wire.parse_packet(daemon.server.status_packet())[0])
    assert len(status.stage_p50_us) == len(wire.STAGES) and status.stage_p50_us[1] > 0   # allocating takes time
    assert all(p99 >= p50 for p50, p99 in zip(status.stage_p50_us, status.stage_p99_us))
    assert set(daemon.timing()["stages"]) == set(wire.STAGES)
    slowest = daemon.timing()["slowest"]
    assert len(slowest) == 5 and {s["sequence"] for s in slowest} <= set(range(10))
    assert [s["total_us"] for s in slowest] == sorted((s["total_us"] for s in slowest), reverse=True)
    for s in slowest:   # its stages add up to it; its thread ran for part of it (never more: nothing ran beside it)
        assert abs(sum(s[name] for name in wire.STAGES) - s["total_us"]) < 1.0
        assert 0 < s["on_cpu_us"] <= s["total_us"] + 50 and 0 <= s["lock_wait_us"] <= s["decode"]


def test_the_slowest_steps_are_the_current_runs_with_the_time_their_thread_was_on_a_cpu():
    from mpca.service.packets import StageTimes

    times = StageTimes(slowest_kept=2)
    for sequence, total_ms in enumerate((1.0, 4.0, 2.0, 3.0)):   # run 7: arrival at 0, 1 ms decoding
        times.add(0.0, 1e-3, total_ms * 1e-3 - 2e-4, total_ms * 1e-3 - 1e-4, total_ms * 1e-3, 7, sequence,
                  on_cpu_s=0.5e-3, lock_wait_s=0.7e-3)
    kept = [(s["sequence"], s["total_us"], s["decode"], s["on_cpu_us"], s["lock_wait_us"]) for s in times.slowest()]
    assert kept == [(1, 4000.0, 1000.0, 500.0, 700.0), (3, 3000.0, 1000.0, 500.0, 700.0)]
    times.add(0.0, 1e-4, 2e-4, 3e-4, 4e-4, 8, 0, on_cpu_s=1e-4)   # a new run: its own slowest
    assert [s["sequence"] for s in times.slowest()] == [0] and len(times.samples) == 5


def test_a_wire_decoded_demand_steps_without_a_second_check_as_with_it():
    """PacketServer hands the monitor the wire decoder's demand with checked=True (the decoder made every check
    of check_demand): the same answers, bit for bit, as the same demands through check_demand."""
    from mpca.schemas import wire

    checked, unchecked = monitor_with_clock(), monitor_with_clock()
    for d in demands(20):
        packet = wire.decode_demand_packet(wire.encode_demand(d, run_id=1, time_usec=0), VEHICLE.m)
        a, b = (monitor.step(packet.demand, 1, d.sequence, arrival_s=monitor.clock.tick(), lockstep=True,
                             checked=flag) for monitor, flag in ((checked, True), (unchecked, False)))
        assert np.array_equal(a.command_rad, b.command_rad) and (a.method, a.flags) == (b.method, b.flags)
    # the check the flag skips is the one that refuses what the wire decoder never lets through
    assert unchecked.step(Demand(y_des=np.full(3, np.nan), effectiveness=G), 1, 99, unchecked.clock.tick()) is None
    assert unchecked.rejection[0] is RejectCause.NOT_FINITE


def test_the_daemon_reclaims_cyclic_garbage_that_outlived_a_young_collection():
    """With automatic collection off (after the warm-up), the daemon collects after its answers: the young
    generation every GC_EVERY_STEPS steps, the older ones now and then, so a reference cycle that was still
    alive at a young pass (and so was promoted) is reclaimed once it dies, not kept for the daemon's life."""
    import gc
    import weakref

    from mpca.service.daemon import GC_EVERY_STEPS, GC_OLDER_EVERY, AllocatorDaemon

    class Node:
        pass

    daemon = AllocatorDaemon(StepMonitor(VEHICLE, lambda: FallbackChain.default(VEHICLE)))
    daemon.start([])
    try:
        held = Node()
        held.me = held                                  # a cycle, alive through the first young pass
        gone = weakref.ref(held)
        for _ in range(GC_EVERY_STEPS):
            daemon._after_step(None)
        del held
        for _ in range(GC_EVERY_STEPS * GC_OLDER_EVERY ** 2):
            daemon._after_step(None)
        assert gone() is None
    finally:
        daemon.stop()
        gc.unfreeze()


def test_a_failure_reported_between_runs_is_prepared_for_before_it_is_confirmed():
    """The status that confirms a report goes out after the spare is prepared for it: a lockstep client's first
    demand comes right behind it. During a run the report is confirmed at once, the spare left for later."""
    import time

    from mpca.schemas import wire
    from mpca.service.daemon import AllocatorDaemon

    monitor = StepMonitor(VEHICLE, lambda: FallbackChain.default(VEHICLE))
    daemon = AllocatorDaemon(monitor, rehearsal_lead_s=None)
    monitor.warm_up()
    monitor.make_spare()
    confirmed = []
    daemon.failure(wire.encode_failure(LOCK, run_id=1, time_usec=0), confirmed.append)
    assert monitor.has_spare and set(monitor._spare_for) == {LOCK.surface}   # the lock as the wire carries it
    assert wire.decode_status(wire.parse_packet(confirmed[-1])[0]).failure_mask == 1 << 2
    d = next(demands(1))
    daemon.serve_demand(wire.encode_demand(d, run_id=1, sequence=0, time_usec=0, new_run=True, lockstep=True),
                        time.perf_counter(), lambda outcome, data: None)
    assert monitor.active_run(time.perf_counter()) == 1 and monitor.spare_due   # taken; none made during a run
    monitor.make_spare()                           # as the watchdog would once the run has gone stale
    daemon.failure(wire.encode_failure(Failure(LOCK.surface, FailureKind.NONE), run_id=1, time_usec=0),
                   confirmed.append)
    assert monitor.spare_due and len(confirmed) == 2


def test_recent_samples_keep_the_last_rows_and_give_numpys_percentiles():
    """The status's ring of recent step times: the last ``keep`` rows only, and per column the percentiles
    np.percentile gives (its default, linear between the closest ranks), also before the ring is full."""
    from mpca.service.monitor import RecentSamples

    rng = np.random.default_rng(5)
    rows = rng.random((730, 4))
    ring = RecentSamples(4, keep=500)
    for count, row in enumerate(rows, start=1):
        ring.add(*row)
        if count in (1, 2, 7, 499, 500, 501, 730):
            kept = rows[max(0, count - 500):count]
            assert len(ring) == len(kept)
            assert sorted(map(tuple, ring.values())) == sorted(map(tuple, kept))
            q = [0, 12.5, 50, 99, 99.9, 100]
            np.testing.assert_allclose(ring.percentiles(q), np.percentile(kept, q, axis=0), rtol=0, atol=1e-15)


def test_the_daemon_makes_the_next_runs_chain_between_runs():
    """A run that takes the spare chain gets the next one made by the watchdog once it has gone stale, not while
    it is active (a piece of that work would spill into the next demand); a failure reported during a run has the
    spare prepared again for it, also between runs."""
    import time

    from mpca.schemas import wire
    from mpca.service.daemon import AllocatorDaemon

    monitor = StepMonitor(VEHICLE, lambda: FallbackChain.default(VEHICLE))
    daemon = AllocatorDaemon(monitor)
    flown = list(demands(60))

    def send(run_id: int, k: int) -> None:
        d = flown[k]
        packet = wire.encode_demand(d, run_id=run_id, sequence=k, time_usec=20_000 * k, new_run=k == 0)
        daemon.serve_demand(packet, time.perf_counter(), lambda outcome, data: None)

    daemon.start([])
    try:
        assert monitor.has_spare
        for k in range(3):       # the first run flies on the warmed-up chain
            send(1, k)
        time.sleep(0.15)         # and goes stale
        send(2, 0)                # the second takes the spare
        for k in range(1, 20):   # and goes on at 50 Hz: no spare is made meanwhile
            time.sleep(0.02)
            send(2, k)
        assert monitor.spare_due and monitor.active_run(time.perf_counter()) == 2
        assert wait_until(lambda: monitor.has_spare, 2.0)   # gone stale: the watchdog makes it
        assert monitor.active_run(time.perf_counter()) is None and monitor._spare_for == {}
        send(3, 0)
        daemon.failure(wire.encode_failure(LOCK, run_id=3, time_usec=0), lambda status: None)
        for k in range(1, 10):
            time.sleep(0.02)
            send(3, k)
        assert monitor.spare_due and monitor.active_run(time.perf_counter()) == 3
        assert wait_until(lambda: monitor.has_spare, 2.0)   # prepared again for the lock once the run is over
        assert set(monitor._spare_for) == {LOCK.surface}
    finally:
        daemon.stop()
        import gc
        gc.unfreeze()


def test_a_failure_reported_before_the_first_demand_is_prepared_for_without_a_daemon():
    """PacketServer (the daemon's per-packet path, also the simulator's in-process wire link) makes the next run's
    chain for a failure reported between runs, as the daemon does: the first demand of a run flown with a lock from
    t = 0 finds its chain set up and misses no deadline."""
    from mpca.schemas.contract import AllocationResult
    from mpca.sim_client.wire_link import WireLink

    link = WireLink(VEHICLE)
    monitor = link.server.monitor
    link.set_failure(LOCK)
    assert not monitor.spare_due and set(monitor._spare_for) == {LOCK.surface}
    first = link.step(next(iter(demands(1))))
    assert isinstance(first, AllocationResult) and first.compute_time_s < SAMPLE_PERIOD_S
    assert monitor.counters.deadline_misses == 0 and monitor.failure_mask == 1 << LOCK.surface


def test_a_spare_piece_waiting_for_the_step_lock_is_not_made_once_a_run_has_started():
    """The watchdog asks whether a run is active again once it holds the step lock: a run whose first demand held
    the lock meanwhile is active by then, and a piece (milliseconds Python cannot stop) would hold its next demand."""
    import threading
    import time

    from mpca.service.daemon import AllocatorDaemon

    monitor = StepMonitor(VEHICLE, lambda: FallbackChain.default(VEHICLE))
    daemon = AllocatorDaemon(monitor)
    monitor.warm_up()
    assert monitor.spare_due and monitor._spare_pieces is None
    with daemon._lock:   # a first demand is being served
        watchdog = threading.Thread(target=daemon._finish_spare_between_runs)
        watchdog.start()
        time.sleep(0.2)   # the watchdog saw no run active and waits for the lock
        assert watchdog.is_alive()
        monitor.step(next(iter(demands(1))), 4, 0, arrival_s=time.perf_counter(), new_run=True)
    watchdog.join(5.0)
    assert not watchdog.is_alive()
    assert monitor.active_run(time.perf_counter()) == 4
    assert monitor.spare_due and monitor._spare_pieces is None   # no piece was made


def test_a_demand_that_waited_for_the_step_lock_says_how_long_and_who_held_it():
    import threading
    import time

    from mpca.schemas import wire
    from mpca.service.daemon import AllocatorDaemon

    monitor = StepMonitor(VEHICLE, lambda: FallbackChain.default(VEHICLE))
    daemon = AllocatorDaemon(monitor)
    monitor.warm_up()
    packet = wire.encode_demand(next(iter(demands(1))), run_id=6, time_usec=0, lockstep=True, new_run=True)

    def holding_the_lock():
        with daemon._lock:
            step = threading.Thread(target=daemon.serve_demand, args=(packet, time.perf_counter(), lambda *_: None))
            step.start()
            assert wait_until(lambda: daemon._waiting, 5.0)   # the demand waits for the lock from here
            time.sleep(0.05)
        step.join(5.0)

    holding_the_lock()
    [slowest] = daemon.timing()["slowest"]
    assert slowest["lock_held_by"] == f"{threading.current_thread().name}: holding_the_lock"
    assert 45_000 <= slowest["lock_wait_us"] <= slowest["decode"] <= slowest["total_us"]
    assert daemon._lock.holder is None   # released


def test_a_status_on_its_way_out_holds_no_demand_up_and_statuses_leave_in_order():
    """The status is made under the step lock and published after it: a publication that takes long (a preempted
    thread, a slow link) no longer holds the step lock, and a second status waits for the first to be out."""
    import threading
    import time

    from mpca.schemas import wire
    from mpca.service.daemon import AllocatorDaemon

    monitor = StepMonitor(VEHICLE, lambda: FallbackChain.default(VEHICLE))
    daemon = AllocatorDaemon(monitor)
    monitor.warm_up()
    sent, publishing, release = [], threading.Event(), threading.Event()

    class SlowTransport:
        def publish_status(self, packet):
            publishing.set()
            release.wait(5.0)
            sent.append(wire.decode_status(wire.parse_packet(packet)[0]).steps)

    daemon.transports = [SlowTransport()]
    first = threading.Thread(target=daemon.publish_status, args=(daemon.server.status_timing(),))
    first.start()
    assert publishing.wait(2.0)
    answers = []
    packet = wire.encode_demand(next(iter(demands(1))), run_id=7, time_usec=0, lockstep=True, new_run=True)
    daemon.serve_demand(packet, time.perf_counter(), lambda outcome, data: answers.append(data))
    assert len(answers) == 1 and daemon._lock.holder is None   # served while the status was on its way out
    second = threading.Thread(target=daemon.publish_status, args=(daemon.server.status_timing(),))
    second.start()
    time.sleep(0.1)
    assert sent == [] and daemon._lock.holder is None   # the second waits for the first, not holding the lock
    release.set()
    first.join(5.0)
    second.join(5.0)
    assert sent == [0, 1]   # in the order they were made: before the step, after it


def test_the_watchdog_takes_the_step_lock_for_staleness_only_once_demands_have_stopped():
    from mpca.service.daemon import AllocatorDaemon

    daemon = AllocatorDaemon(StepMonitor(VEHICLE, lambda: FallbackChain.default(VEHICLE)))
    assert not daemon._demands_stopped(100.0)             # no demand yet: nothing to hold
    daemon.last_demand_s = 100.0
    assert not daemon._demands_stopped(100.0 + STALE_PERIODS * SAMPLE_PERIOD_S)   # still within the periods
    assert daemon._demands_stopped(100.0 + (STALE_PERIODS + 1) * SAMPLE_PERIOD_S)
