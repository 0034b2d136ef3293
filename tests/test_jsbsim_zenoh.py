"""A JSBSim flight through the allocator daemon over real Zenoh on 127.0.0.1: the daemon loads the F-22's vehicle
file, and the lockstep run gives the in-process wire link's numbers bit for bit (both quantise to the wire's
float32) and the float64 in-process allocator's up to that rounding."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("jsbsim")

from mpca.service.allocator import Allocator  # noqa: E402
from mpca.schemas.vehicle import load_vehicle  # noqa: E402
from mpca.service.zenoh_session import open_session  # noqa: E402
from mpca.sim_client.loop import run, scenario_vehicle  # noqa: E402
from mpca.sim_client.scenarios import get_scenario  # noqa: E402
from mpca.sim_client.wire_link import WireLink  # noqa: E402
from mpca.sim_client.zenoh_link import ZenohLink  # noqa: E402
from tests.conftest import free_port  # noqa: E402
from tests.test_daemon_zenoh import actuators  # noqa: E402

F22 = Path(__file__).resolve().parent.parent / "schemas" / "vehicles" / "f22.toml"
DURATION_S = 4.0       # through the start of the pull-up (the command moves at 3 s)


def test_f22_over_zenoh_in_lockstep_gives_the_in_process_numbers(allocator_processes):
    base = load_vehicle(F22)
    scenario = get_scenario("T1-1")
    vehicle = scenario_vehicle(scenario, base)
    port = free_port()
    allocator_processes("--vehicle", str(F22), "--listen", f"tcp/127.0.0.1:{port}", "--id", "f22",
                        "--actuators", actuators(vehicle))
    session = open_session("peer", connect=[f"tcp/127.0.0.1:{port}"])
    try:
        link = ZenohLink(session, vehicle, "f22", clock="lockstep")
        assert link.wait_for_allocator(15.0)
        assert link.model_mismatch() is None          # the daemon models the F-22's four surfaces
        over_zenoh = run(scenario, link, DURATION_S, vehicle=base, fdm="jsbsim")
        link.close()
    finally:
        session.close()
    wire = run(scenario, WireLink(vehicle), DURATION_S, vehicle=base, fdm="jsbsim")
    float64 = run(scenario, Allocator(vehicle, "mpca"), DURATION_S, vehicle=base, fdm="jsbsim")
    assert link.stats.lost == 0 and over_zenoh.metrics.steps == int(DURATION_S / 0.02)
    np.testing.assert_array_equal(over_zenoh.command, wire.command)
    np.testing.assert_array_equal(over_zenoh.omega, wire.omega)
    assert np.max(np.abs(over_zenoh.omega[:, 1])) > np.radians(1.0)
    # float32 on the wire against float64 in-process: the QPs see inputs rounded to float32 and answer within
    # their tolerance (measured: commands 1.4e-6 rad apart, pitch MSE and max error 5.1e-5 and 2.0e-5 apart)
    command_gap = np.max(np.abs(over_zenoh.command - float64.command))
    assert command_gap < 1e-4, command_gap
    for name in ("pitch_mse", "pitch_max_error"):
        ours, theirs = getattr(over_zenoh.metrics, name), getattr(float64.metrics, name)
        assert ours == pytest.approx(theirs, rel=1e-3), (name, ours, theirs)
