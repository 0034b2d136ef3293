"""The daemon's own side in Rerun: ``mpca-allocator --rerun save=FILE`` logs one row per answered demand
under allocator/, on the simulator's timelines, in the run's recording; the file verifies and reads back."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from mpca.schemas.keys import recording_id
from mpca.service.zenoh_session import open_session
from mpca.sim_client.loop import run, scenario_vehicle
from mpca.sim_client.scenarios import get_scenario
from mpca.sim_client.zenoh_link import ZenohLink
from tests.conftest import STARTUP_S, free_port
from tests.test_telemetry import read_recording

RERUN = Path(sys.executable).parent / "rerun"


def test_daemon_logs_its_side_of_each_step(allocator_processes, tmp_path):
    scenario = get_scenario("T1-1")
    vehicle = scenario_vehicle(scenario)
    rrd = tmp_path / "daemon.rrd"
    port = free_port()
    process = allocator_processes("--listen", f"tcp/127.0.0.1:{port}", "--id", "tele", "--actuators", "0.7,20,12,10",
                                  "--rerun", f"save={rrd}")
    session = open_session("peer", connect=[f"tcp/127.0.0.1:{port}"])
    try:
        link = ZenohLink(session, vehicle, "tele", clock="lockstep")
        assert link.wait_for_allocator(STARTUP_S)
        result = run(scenario, link, vehicle=vehicle, duration_s=2.0)
        link.close()
    finally:
        session.close()
    process.stop()   # SIGTERM: the daemon flushes and closes its recording
    assert process.proc.returncode == 0
    rows = read_recording(rrd)
    steps = result.metrics.steps
    for path in ("allocator/target/p", "allocator/target/q", "allocator/target/r", "allocator/iterations",
                 "allocator/compute", "allocator/method"):
        assert len(rows[path]["t"]) == steps, path
    np.testing.assert_allclose(rows["allocator/target/q"]["t"], np.arange(steps) * 0.02, rtol=0, atol=1e-9)  # sim_time
    target = np.array(rows["allocator/target/q"]["Scalars:scalars"])   # y_des, r_{k+1}, y^r_1 in deg/s²
    assert np.all(np.isfinite(target)) and np.max(np.abs(target[:, 2] - target[:, 1])) < 1.0
    import rerun as rr
    assert [r.recording_id for r in rr.chunk.RrdReader(rrd).recordings()] == [recording_id(link.run_id)]
    verify = subprocess.run([str(RERUN), "rrd", "verify", str(rrd)], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr
