"""The allocator daemon over real Zenoh sessions on 127.0.0.1: lockstep equals in-process, fallbacks,
STALE hold, hostile input, a killed and restarted allocator, two allocators under one router."""
from __future__ import annotations

import math
import queue
import threading

import numpy as np
import pytest

from mpca.schemas import keys, wire
from mpca.schemas.wire import RejectCause, StatusFlags
from mpca.schemas.contract import Demand, Failure, FailureKind
from mpca.schemas.vehicle import load_vehicle
from mpca.service.zenoh_session import open_session
from mpca.sim_client.loop import run, scenario_vehicle
from mpca.sim_client.scenarios import get_scenario
from mpca.sim_client.wire_link import WireLink
from mpca.sim_client.zenoh_link import ZenohLink
from tests.conftest import STARTUP_S, free_port, wait_until
from tests.test_wire import frame

VEHICLE = load_vehicle()
G = VEHICLE.effectiveness()


def actuators(vehicle) -> str:
    groups = {s.group: s.omega_n_rad_s for s in vehicle.surfaces}
    return f"{vehicle.surfaces[0].zeta:g},{groups['wing']:g},{groups['tail']:g},{groups['body']:g}"


class Client:
    """A peer session on the allocator's endpoint that records what the allocator publishes."""

    def __init__(self, endpoint: str, vehicle_id: str, config_file=None):
        self.session = open_session("peer", connect=[endpoint], config_file=config_file)
        self.endpoint, self.vehicle_id = endpoint, vehicle_id
        self.commands: queue.Queue = queue.Queue()
        self.statuses: list = []
        self.alive = threading.Event()
        self._subs = [
            self.session.declare_subscriber(keys.surfaces(vehicle_id), lambda s: self.commands.put(
                wire.decode_commands(wire.parse_packet(s.payload.to_bytes())[0]))),
            self.session.declare_subscriber(keys.status(vehicle_id), lambda s: self.statuses.append(
                wire.decode_status(wire.parse_packet(s.payload.to_bytes())[0]))),
            self.session.liveliness().declare_subscriber(
                keys.alive_allocator(vehicle_id), lambda s: self.alive.set() if str(s.kind).endswith("PUT")
                else self.alive.clear(), history=True),
        ]

    def put(self, key: str, data: bytes) -> None:
        self.session.put(key, data)

    def demand(self, sequence: int, run_id: int = 5, lockstep: bool = False, **overrides) -> bytes:
        d = Demand(y_des=G @ VEHICLE.preferred_rad + np.array([0.0, -0.2, 0.0]), effectiveness=G)
        return wire.encode_demand(d, run_id=run_id, sequence=sequence, time_usec=sequence * 20_000,
                                  new_run=sequence == 0 and overrides.get("new_run", True), lockstep=lockstep)

    def next_command(self, timeout_s: float = 5.0, skip_stale: bool = True):
        """The next command published; the watchdog's STALE holds are skipped unless asked for."""
        while True:
            report = self.commands.get(timeout=timeout_s)
            if not (skip_stale and report.status_flags & StatusFlags.STALE):
                return report

    def latest_status(self, predicate=lambda s: True, timeout_s: float = 5.0):
        assert wait_until(lambda: any(predicate(s) for s in self.statuses), timeout_s), repr(self.statuses[-1:])
        return [s for s in self.statuses if predicate(s)][-1]

    def close(self) -> None:
        self.session.close()


@pytest.mark.parametrize("case", ["T1-1", "T2-6"])
def test_lockstep_over_zenoh_gives_the_in_process_numbers(allocator_processes, case):
    scenario = get_scenario(case)
    vehicle = scenario_vehicle(scenario)
    port = free_port()
    allocator_processes("--listen", f"tcp/127.0.0.1:{port}", "--id", "loop", "--actuators", actuators(vehicle))
    session = open_session("peer", connect=[f"tcp/127.0.0.1:{port}"])
    try:
        link = ZenohLink(session, vehicle, "loop", clock="lockstep")
        assert link.wait_for_allocator(STARTUP_S)
        assert link.model_mismatch() is None
        over_zenoh = run(scenario, link, vehicle=vehicle)
        in_process = run(scenario, WireLink(vehicle), vehicle=vehicle)
        assert link.stats.lost == 0 and over_zenoh.metrics.steps == 2500
        np.testing.assert_array_equal(over_zenoh.command, in_process.command)
        for name in ("pitch_mse", "pitch_max_error", "roll_max_error", "yaw_max_error"):
            assert getattr(over_zenoh.metrics, name) == pytest.approx(getattr(in_process.metrics, name),
                                                                      rel=0, abs=1e-9)
        link.close()
    finally:
        session.close()


def test_slow_primary_falls_back_to_moic_within_the_budget(allocator_processes):
    port = free_port()
    # budget 40 ms, so the primary's share is 20 ms: a primary made 22 ms slow must give way to MOIC, which has
    # the other 18 ms (a wide margin: CI machines are busy)
    allocator_processes("--listen", f"tcp/127.0.0.1:{port}", "--id", "slow", "--budget-ms", "40",
                        "--inject-delay-ms", "22")
    client = Client(f"tcp/127.0.0.1:{port}", "slow")
    try:
        assert client.alive.wait(STARTUP_S)
        replies = []
        for k in range(20):
            client.put(keys.demand("slow"), client.demand(k))
            replies.append(client.next_command())
        assert all(r.sequence == k for k, r in enumerate(replies))
        assert all(r.method == wire.Method.MOIC and r.status_flags & StatusFlags.FALLBACK for r in replies)
        assert all(r.compute_time_us > 22_000 for r in replies)   # the primary's 22 ms were spent, then MOIC
        # a miss is flagged exactly when the answer took longer than the budget (on a quiet machine: never)
        missed = [r.compute_time_us > 40_000 for r in replies]
        assert [bool(r.status_flags & StatusFlags.DEADLINE_MISS) for r in replies] == missed
        status = client.latest_status(lambda s: s.answered == 20)
        assert status.fallbacks == 20 and status.deadline_misses == sum(missed)
    finally:
        client.close()


def test_no_demand_for_five_periods_holds_and_flags_stale(allocator_processes):
    port = free_port()
    allocator_processes("--listen", f"tcp/127.0.0.1:{port}", "--id", "stale")
    client = Client(f"tcp/127.0.0.1:{port}", "stale")
    try:
        assert client.alive.wait(STARTUP_S)
        for k in range(3):
            client.put(keys.demand("stale"), client.demand(k))
            last = client.next_command()
        stale = client.next_command(timeout_s=2.0, skip_stale=False)   # nothing more sent: the watchdog answers
        assert stale.status_flags & StatusFlags.STALE and stale.method == wire.Method.HOLD
        np.testing.assert_array_equal(stale.command_rad, last.command_rad)
        assert client.latest_status(lambda s: s.stale_holds > 0).answered == 3
    finally:
        client.close()


def _hostile_packets(client: Client) -> tuple[list[bytes], dict[RejectCause, int]]:
    """Malformed demand packets, each of a known cause (and random bytes, whatever they are)."""
    good = client.demand(0)
    flipped = bytearray(good)
    flipped[20] ^= 0xFF
    nan = Demand(y_des=np.array([math.nan, 0.0, 0.0]), effectiveness=G)
    five = Demand(y_des=np.zeros(3), effectiveness=G[:, :5])
    unknown_id = frame(53009, b"\x01\x02\x03")  # an id in our block that the dialect does not define
    packets = {
        RejectCause.BAD_CRC: [bytes(flipped)],
        RejectCause.UNKNOWN_ID: [unknown_id],
        RejectCause.NOT_FINITE: [wire.encode_demand(nan, run_id=5, sequence=1, time_usec=0)],
        RejectCause.BAD_DIMENSION: [wire.encode_demand(five, run_id=5, sequence=1, time_usec=0)],
        RejectCause.INCOMPLETE: [good[:50], b""],
    }
    return [p for ps in packets.values() for p in ps], {c: len(ps) for c, ps in packets.items()}


def test_malformed_and_hostile_frames_are_counted_and_never_stop_the_daemon(allocator_processes):
    port = free_port()
    process = allocator_processes("--listen", f"tcp/127.0.0.1:{port}", "--id", "hostile")
    client = Client(f"tcp/127.0.0.1:{port}", "hostile")
    try:
        assert client.alive.wait(STARTUP_S)
        client.put(keys.demand("hostile"), client.demand(0))
        first = client.next_command()
        packets, expected = _hostile_packets(client)
        for packet in packets:        # each of a known cause: fewer than the daemon's queue holds
            client.put(keys.demand("hostile"), packet)
        client.latest_status(lambda s: s.received == 1 + len(packets))
        rng = np.random.default_rng(7)
        noise = [rng.bytes(int(n)) for n in rng.integers(1, 600, size=200)]
        for packet in noise:          # a burst: what the queue cannot hold is dropped, and counted
            client.put(keys.demand("hostile"), packet)
        client.put(keys.demand("hostile"), client.demand(2))
        client.put(keys.demand("hostile"), client.demand(1))             # backwards within the run
        client.put(keys.failure("hostile"), wire.encode_failure(Failure(9, FailureKind.LOCKED), run_id=5,
                                                                time_usec=0))
        sent = 1 + len(packets) + len(noise) + 2
        status = client.latest_status(lambda s: s.received == sent and s.rejected_by_cause[
            RejectCause.UNKNOWN_SURFACE] == 1, timeout_s=10.0)
        assert status.received == status.answered + status.rejected
        assert status.answered == 2 and status.rejected == sent - 2
        for cause, count in expected.items():
            assert status.rejected_by_cause[cause] >= count, (cause, status.rejected_by_cause)
        assert status.rejected_by_cause[RejectCause.SEQUENCE_BACKWARDS] == 1
        assert process.proc.poll() is None and client.alive.is_set()
        replies = [first] + [client.next_command() for _ in range(1)]
        assert [r.sequence for r in replies] == [0, 2]
        client.put(keys.demand("hostile"), client.demand(3))
        assert client.next_command().sequence == 3                        # still serving
    finally:
        client.close()
    assert "Traceback" not in process.stop()


def test_killed_allocator_is_seen_and_a_restarted_one_resumes(allocator_processes):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    scenario = get_scenario("T1-1")
    vehicle = scenario_vehicle(scenario)
    first = allocator_processes("--listen", endpoint, "--id", "phoenix", "--actuators", actuators(vehicle))
    session = open_session("peer", listen=[f"tcp/127.0.0.1:{free_port()}"], connect=[endpoint])
    try:
        link = ZenohLink(session, vehicle, "phoenix", clock="realtime")
        assert link.wait_for_allocator(STARTUP_S)
        events = {}

        def chaos():
            assert wait_until(lambda: link.sequence >= 50, 10.0)
            first.kill()
            events["killed_at"] = link.sequence
            assert wait_until(lambda: link.stats.allocator_losses >= 1, 10.0)
            events["second"] = allocator_processes("--listen", endpoint, "--id", "phoenix",
                                                   "--actuators", actuators(vehicle))

        thread = threading.Thread(target=chaos)
        thread.start()
        result = run(scenario, link, vehicle=vehicle, duration_s=12.0)
        thread.join()
        assert link.stats.allocator_losses >= 1 and link.stats.held_allocator_away > 0
        methods = list(result.method)
        killed = events["killed_at"]
        assert "allocator_away" in methods[killed:]
        resumed = [i for i, m in enumerate(methods) if i > killed and m == "mpca"]
        assert resumed, "the restarted allocator never answered"
        assert not result.metrics.unstable
        link.close()
    finally:
        session.close()


def test_two_allocators_under_one_router_serve_two_simulators(allocator_processes):
    port = free_port()
    router = f"tcp/127.0.0.1:{port}"
    scenario = get_scenario("T1-1")
    vehicle = scenario_vehicle(scenario)
    allocator_processes("--mode", "router", "--listen", router, "--id", "alpha", "--actuators", actuators(vehicle))
    allocator_processes("--mode", "client", "--connect", router, "--id", "beta", "--actuators", actuators(vehicle),
                        "--method", "moic")
    results, errors = {}, []

    def fly(vehicle_id: str) -> None:
        session = open_session("client", connect=[router], retry_s=15.0)   # the router may still be starting
        try:
            link = ZenohLink(session, vehicle, vehicle_id, clock="lockstep")
            assert link.wait_for_allocator(STARTUP_S)
            results[vehicle_id] = run(scenario, link, vehicle=vehicle, duration_s=6.0)
            link.close()
        except Exception as err:   # reported below: an assertion in a thread would be lost
            errors.append(err)
        finally:
            session.close()

    threads = [threading.Thread(target=fly, args=(i,)) for i in ("alpha", "beta")]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors, errors
    assert set(results["alpha"].method) == {"mpca"} and set(results["beta"].method) == {"moic"}
    expected = run(scenario, WireLink(vehicle), vehicle=vehicle, duration_s=6.0)
    np.testing.assert_array_equal(results["alpha"].command, expected.command)
