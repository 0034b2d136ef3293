"""Reliability over real Zenoh sessions on 127.0.0.1 (docs/design.md §5, §7): a restarted allocator gets the failures
in force back before a command of it is used, and is seen within half a second of serving; a failure injected over
MAVLink during a Zenoh flight locks where the surface was measured; one run owns a vehicle id (a second run and a
flood of another run's demands change nothing of the active run); only authenticated, authorised sessions steer."""
from __future__ import annotations

import json
import queue
import secrets
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common

from mpca.schemas import keys, wire
from mpca.schemas.contract import LOCK_HALF_BAND_RAD, SAMPLE_PERIOD_S, Demand
from mpca.service.zenoh_session import MUST_ARRIVE, open_session
from mpca.sim_client import cli as sim_cli
from mpca.sim_client.loop import run, scenario_vehicle
from mpca.sim_client.scenarios import get_scenario
from mpca.sim_client.wire_link import WireLink
from mpca.sim_client.zenoh_link import ZenohLink
from tests.conftest import ROOT, free_port, wait_until
from tests.test_daemon_zenoh import G, VEHICLE, Client, actuators
from tests.test_mavlink import CommonClient

FLOAT32_RAD = 1e-6   # the wire carries float32: a command or position may differ from float64 by this much
RESUME_WITHIN_S = 0.5   # the point's own figure: allocator serving -> the first command of it used


def flight(allocator_processes, case: str, vehicle_id: str, *extra: str):
    """An allocator for ``case``'s actuators on a free port, and a peer session connected to it."""
    scenario = get_scenario(case)
    vehicle = scenario_vehicle(scenario)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    process = allocator_processes("--listen", endpoint, "--id", vehicle_id, "--actuators", actuators(vehicle), *extra)
    return scenario, vehicle, endpoint, process


def last_seconds_mse(result, seconds: float) -> float:
    err = result.omega_m[:, 1] - result.omega[:, 1]
    return float(np.mean(err[-int(round(seconds / SAMPLE_PERIOD_S)):] ** 2))


def config_of(session, vehicle_id: str) -> dict:
    for reply in session.get(keys.config(vehicle_id), timeout=5.0):
        return json.loads(reply.ok.payload.to_bytes())
    raise AssertionError("no config reply")


@pytest.mark.parametrize("signal, clock", [("kill", "realtime"), ("stop", "lockstep")])
def test_a_restarted_allocator_gets_the_lock_back_before_its_commands_are_used(allocator_processes, signal, clock):
    """T2-6 (right tail locked at -1.5 deg) for 50 s; at 16 s the allocator is killed (SIGKILL, in a real-time
    flight) or stopped (SIGTERM, in a lockstep one) and a new one started. The tail is never commanded out of its
    lock band, the simulator uses a command of the new allocator within 0.5 s of its serving, the flight stays
    bounded, and the last 10 s track within 2x of an uninterrupted run (measured: 1.000x in real time, the outage
    of about 1.2 s costing 1e4x in its own 5 s and 80x in the next 5 s)."""
    scenario, vehicle, endpoint, first = flight(allocator_processes, "T2-6", "phoenix")
    session = open_session("peer", connect=[endpoint])
    try:
        link = ZenohLink(session, vehicle, "phoenix", clock=clock)
        assert link.wait_for_allocator(15.0)

        def restart():
            assert wait_until(lambda: link.sequence >= 800, 60.0)
            first.kill() if signal == "kill" else first.stop()
            assert wait_until(lambda: link.stats.allocator_losses >= 1, 10.0)
            allocator_processes("--listen", endpoint, "--id", "phoenix", "--actuators", actuators(vehicle))

        thread = threading.Thread(target=restart)
        thread.start()
        result = run(scenario, link, vehicle=vehicle, duration_s=50.0)
        thread.join()
        serving = config_of(session, "phoenix")["serving_since_unix_s"]
        link.close()
    finally:
        session.close()
    lock = scenario.failures[0][1].position_rad
    assert np.all(np.abs(result.command[:, 2] - lock) <= LOCK_HALF_BAND_RAD + FLOAT32_RAD)
    (outage,) = link.stats.outages
    assert link.stats.failure_resends >= 1 and link._failure_mask == 1 << 2
    resumed_after_s = outage.resumed_unix_s - serving
    print(f"{signal}, {clock}: outage {outage.back_unix_s - outage.lost_unix_s:.2f} s; resumed "
          f"{resumed_after_s * 1e3:.1f} ms after the new allocator served (seen back "
          f"{(outage.back_unix_s - serving) * 1e3:.1f} ms after); {link.stats.unconfirmed} unconfirmed answers")
    assert 0.0 <= resumed_after_s <= RESUME_WITHIN_S
    assert not result.metrics.unstable
    if clock == "realtime":   # real time cannot wait: the outage is held; lockstep waits, and holds only if it is long
        assert "allocator_away" in result.method
    uninterrupted = run(scenario, WireLink(vehicle), vehicle=vehicle)
    ratio = last_seconds_mse(result, 10.0) / last_seconds_mse(uninterrupted, 10.0)
    print(f"last 10 s pitch MSE: {ratio:.3f}x the uninterrupted run's")
    assert ratio <= 2.0


class StuckInjector:
    """A link wrapper that, before demand ``at``, makes a ground station inject MAV_CMD_INJECT_FAILURE STUCK on
    servo ``instance`` over MAVLink and waits for its ACK."""

    def __init__(self, link, gcs: CommonClient, at: int, instance: int):
        self.link, self.gcs, self.at, self.instance = link, gcs, at, instance
        self.k, self.ack = 0, None

    def set_failure(self, failure):
        self.link.set_failure(failure)

    def step(self, demand):
        if self.k == self.at:
            self.ack = self.gcs.inject(self.instance, common.FAILURE_TYPE_STUCK)
        self.k += 1
        return self.link.step(demand)


def test_a_servo_stuck_over_mavlink_during_a_zenoh_flight_locks_where_it_was_measured(allocator_processes):
    mavlink_port = free_port()
    scenario, vehicle, endpoint, _ = flight(allocator_processes, "T1-1", "hybrid",
                                            "--mavlink", f"udpin:127.0.0.1:{mavlink_port}")
    session = open_session("peer", connect=[endpoint])
    gcs = CommonClient(mavlink_port)
    try:
        link = ZenohLink(session, vehicle, "hybrid", clock="lockstep")
        assert link.wait_for_allocator(15.0)
        gcs.connect()
        at = 250   # the right tail is at -0.75 deg here, well away from its preferred 0 deg
        injector = StuckInjector(link, gcs, at=at, instance=3)
        result = run(scenario, injector, vehicle=vehicle, duration_s=7.0)
        link.close()
    finally:
        session.close()
    assert injector.ack == common.MAV_RESULT_ACCEPTED
    measured = float(np.float32(result.deflection[at - 1, 2]))   # the last position the allocator was sent
    assert abs(measured - vehicle.preferred_rad[2]) > 10 * LOCK_HALF_BAND_RAD
    assert np.all(np.abs(result.command[at:, 2] - measured) <= LOCK_HALF_BAND_RAD + FLOAT32_RAD)
    assert np.ptp(result.command[:at, 2]) > 10 * LOCK_HALF_BAND_RAD              # it moved before
    assert set(result.method) == {"mpca"}   # a failure the run did not report needs no confirmation from it
    assert link._failure_mask == 1 << 2


def intrude_while_flying(allocator_processes, vehicle_id: str, intrude, duration_s: float):
    """Fly T1-1 in lockstep over Zenoh while ``intrude(client, link)`` runs in a thread from step 50 on; returns
    (the flight, the in-process solo flight, the allocator's last status, what ``intrude`` returned: first the
    number of demands it sent)."""
    scenario, vehicle, endpoint, _ = flight(allocator_processes, "T1-1", vehicle_id)
    session = open_session("peer", connect=[endpoint])
    client = Client(endpoint, vehicle_id)
    out = {}
    try:
        link = ZenohLink(session, vehicle, vehicle_id, clock="lockstep")
        assert link.wait_for_allocator(15.0) and client.alive.wait(15.0)

        def intruder():
            assert wait_until(lambda: link.sequence >= 50, 30.0)
            out["intruded"] = intrude(client, link)

        thread = threading.Thread(target=intruder)
        thread.start()
        flown = run(scenario, link, vehicle=vehicle, duration_s=duration_s)
        thread.join()
        assert link.stats.lost == 0 and link.stats.locked_out == 0
        status = client.latest_status(lambda s: s.answered == flown.metrics.steps and s.rejected >= out["intruded"][0]
                                      and s.received == s.answered + s.rejected, timeout_s=20.0)
        link.close()
    finally:
        client.close()
        session.close()
    solo = run(scenario, WireLink(vehicle), vehicle=vehicle, duration_s=duration_s)
    return flown, solo, status, out["intruded"]


def test_a_second_run_on_the_same_id_is_refused_while_the_first_flies_as_if_alone(allocator_processes):
    def second_run(client, link):
        other = open_session("peer", connect=[client.endpoint])
        try:   # a second simulator on the same vehicle id sees the run in flight: mpca-sim would not fly
            second = ZenohLink(other, link.vehicle, "shared", clock="lockstep", run_id=link.run_id + 1)
            assert second.wait_for_allocator(10.0)
            free = second.wait_until_free(0.5)
            owner = second.busy_with()
            second.close()
        finally:
            other.close()
        for k in range(100):   # and one that sends anyway, with its own run id
            client.put(keys.demand("shared"), client.demand(k, run_id=link.run_id + 2, lockstep=True))
        return 100, free, owner

    flown, solo, status, (sent, free, owner) = intrude_while_flying(allocator_processes, "shared", second_run,
                                                                     duration_s=50.0)
    np.testing.assert_array_equal(flown.command, solo.command)
    assert status.rejected_by_cause[wire.RejectCause.RUN_BUSY] == sent and status.rejected == sent
    assert not free and owner is not None


def test_a_flood_of_another_runs_demands_does_not_change_the_active_runs_commands(allocator_processes):
    rng = np.random.default_rng(17)
    packets = []
    for k in range(4000):   # well formed, random runs, sequences and flags, actuator states and effectiveness
        y = rng.normal(0, 5, 3)
        demand = Demand(y_des=y, effectiveness=G * rng.uniform(0.5, 2.0), preview=np.tile(y, (10, 1)),
                        actuator_state=np.concatenate([VEHICLE.preferred_rad + rng.normal(0, 0.05, 6), np.zeros(6)]))
        run_id = int(rng.integers(1, 2**32))
        packets.append((run_id, wire.encode_demand(demand, run_id=run_id, sequence=int(rng.integers(0, 2**32)),
                                                   time_usec=k, new_run=bool(rng.integers(2)),
                                                   lockstep=bool(rng.integers(2)))))

    def flood(client, link):
        flooder = client.session.declare_publisher(keys.demand("flooded"), **MUST_ARRIVE)   # every one arrives
        mine = [packet for run_id, packet in packets if run_id != link.run_id]   # another run's, all of them
        for burst in range(0, len(mine), 200):   # bounded bursts to 127.0.0.1
            for packet in mine[burst:burst + 200]:
                flooder.put(packet)
        flooder.undeclare()
        return (len(mine),)

    flown, solo, status, (sent,) = intrude_while_flying(allocator_processes, "flooded", flood, duration_s=50.0)
    np.testing.assert_array_equal(flown.command, solo.command)
    assert status.rejected_by_cause[wire.RejectCause.RUN_BUSY] == sent == 4000 and status.rejected == sent
    assert status.answered == flown.metrics.steps


def auth_files(tmp_path: Path) -> dict[str, Path]:
    """The README's set-up (docs/zenoh/*.json5) with passwords made for this test."""
    passwords = {name: secrets.token_urlsafe(16) for name in ("ALLOCATOR", "SIM", "WATCHER")}
    files = {}
    for name in ("allocator.json5", "sim.json5", "watcher.json5", "credentials.txt.example"):
        text = (ROOT / "docs" / "zenoh" / name).read_text()
        for placeholder, password in passwords.items():
            text = text.replace(f"{placeholder}-PASSWORD", password)
        target = tmp_path / name.removesuffix(".example")
        target.write_text(text.replace('"credentials.txt"', json.dumps(str(tmp_path / "credentials.txt"))))
        files[name.split(".")[0]] = target
    wrong = tmp_path / "wrong.json5"
    wrong.write_text(json.dumps({"transport": {"auth": {"usrpwd": {"user": "sim", "password": "guessed"}}}}))
    files["wrong"] = wrong
    return files


def test_only_the_authenticated_simulator_may_steer_the_allocator(allocator_processes, tmp_path):
    """The README's set-up: an unauthenticated session and one with a wrong password never reach the allocator; an
    authenticated watcher sees it but its demand is dropped by the access control; the simulator flies."""
    files = auth_files(tmp_path)
    scenario, vehicle, endpoint, _ = flight(allocator_processes, "T1-1", "guarded", "--zenoh-config",
                                            str(files["allocator"]))
    sim = open_session("peer", connect=[endpoint], config_file=files["sim"])
    watcher = Client(endpoint, "guarded", config_file=files["watcher"])
    outsiders = [Client(endpoint, "guarded"), Client(endpoint, "guarded", config_file=files["wrong"])]
    try:
        link = ZenohLink(sim, vehicle, "guarded", clock="lockstep")
        assert link.wait_for_allocator(15.0) and watcher.alive.wait(10.0)
        assert link.model_mismatch() is None           # the simulator may query the config
        flown = run(scenario, link, vehicle=vehicle, duration_s=1.0)
        assert link.stats.lost == 0 and set(flown.method) == {"mpca"}
        for intruder in (watcher, *outsiders):
            intruder.put(keys.demand("guarded"), intruder.demand(0, run_id=4242))
        replies = list(watcher.session.get(keys.timing("guarded"), timeout=5.0))   # after its demand, same session
        assert replies and replies[0].ok is not None   # the watcher may query
        asked_us = time.time() * 1e6
        status = watcher.latest_status(lambda s: s.time_usec > asked_us + 2 * 200_000)   # two status periods on
        assert status.received == status.answered == flown.metrics.steps and status.rejected == 0, status
        assert all(c.run_id == link.run_id for c in list(watcher.commands.queue))   # nothing answered run 4242
        assert not any(o.alive.is_set() for o in outsiders)   # they never got a session with the allocator
        link.close()
        cli = ["--scenario", "T1-1", "--allocator", "zenoh", "--connect", endpoint, "--id", "guarded",
               "--duration", "0.5", "--no-progress", "--wait-allocator", "5"]
        assert sim_cli.main(cli + ["--zenoh-config", str(files["sim"])]) == 0     # the command, as the README has it
        assert sim_cli.main(cli) == 2                                               # no credentials: no allocator
    finally:
        for c in (watcher, *outsiders):
            c.close()
        sim.close()
