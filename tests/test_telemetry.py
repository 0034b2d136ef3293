"""Rerun telemetry (sim_client/telemetry.py): recordings read back with rerun's own reader, the modes' checks.

Every recording goes to a file (``--rerun save=``) or a 127.0.0.1 server; no test starts a viewer.
"""
import math
import os
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import rerun as rr

from mpca.schemas.contract import AllocationResult, Failure, FailureKind
from mpca.service.allocator import Allocator
from mpca.sim_client.cli import main
from mpca.sim_client.loop import run
from mpca.sim_client.report import load_base_vehicle, run_case
from mpca.sim_client.scenarios import Scenario, get_scenario, scenario_vehicle
from mpca.sim_client.telemetry import (DEFAULT_CONNECT_URL, RerunMode, Telemetry, TelemetryError, integrate_attitude,
                                  parse_rerun_mode, rerun_executable)
from mpca.sim_client.telemetry_scene import per_step_paths

from .conftest import free_port

NAMES = ["right_flap", "left_flap", "right_tail", "left_tail", "body_flap", "speed_brake"]


def read_recording(path: Path) -> dict:
    """entity path (no leading '/') -> {"t": sim_time s, "step": k, column name: values}, rows in time order;
    static chunks under "static". Read with rerun.chunk.RrdReader."""
    reader = rr.chunk.RrdReader(path)
    assert len(reader.recordings()) == 1
    rows: dict = defaultdict(lambda: defaultdict(list))
    for chunk in reader.stream().to_chunks():
        batch = chunk.to_record_batch()
        entity = chunk.entity_path.lstrip("/")
        if chunk.is_static:
            rows["static"][entity].append(batch.schema.names)
            continue
        for name in batch.schema.names:
            if name == "sim_time":
                rows[entity]["t"] += [ns / 1e9 for ns in batch.column(name).cast(pa.int64()).to_pylist()]
            elif name != "rerun.controls.RowId":
                rows[entity][name] += batch.column(name).to_pylist()
    out = {}
    for entity, cols in rows.items():
        if entity == "static":
            out[entity] = dict(cols)
            continue
        order = np.argsort(cols["t"], kind="stable")
        out[entity] = {k: [v[i] for i in order] for k, v in cols.items()}
    return out


def flat(rows: list) -> list:
    """One value per row (text logs, state changes: a batch of one each)."""
    assert all(len(row) == 1 for row in rows)
    return [row[0] for row in rows]


def test_cli_save_has_every_entity_one_row_per_step(tmp_path, capsys):
    rrd = tmp_path / "t26.rrd"
    assert main(["--scenario", "T2-6", "--duration", "2", "--rerun", f"save={rrd}"]) == 0
    out = capsys.readouterr().out
    assert f"recording saved to {rrd}" in out and "100 steps" in out and "logging per step p50" in out
    rec = read_recording(rrd)
    assert len(rr.chunk.RrdReader(rrd).blueprints()) == 1   # the layout travels with the file
    for path in per_step_paths(NAMES):
        assert len(rec[path]["t"]) == 100, path
        assert rec[path]["step"] == list(range(100)), path
        np.testing.assert_allclose(rec[path]["t"], 0.02 * np.arange(100), rtol=0, atol=1e-12)   # exact ns
    assert len(rec["rates/q"]["Scalars:scalars"][0]) == 3 and len(rec["accel/q"]["Scalars:scalars"][0]) == 2
    assert all(row == [20.0] for row in rec["timing/budget"]["Scalars:scalars"])
    # T2-6: right tail locked at -1.5 deg from t = 0: the event, the band shrunk to +-0.05 deg there, drawn red
    texts = flat(rec["events"]["TextLog:text"])
    assert any("FAILURE right_tail locked at -1.5 deg" in t for t in texts)
    assert any("allocator method MPCA" in t for t in texts) and texts[-1].startswith("end after 100 steps")
    lim = rec["surfaces/right_tail/limits"]
    assert lim["Measurements:values"][50] == [pytest.approx(-1.5)]
    assert lim["Measurements:variances"][50] == [pytest.approx(0.05 ** 2)]
    healthy = rec["surfaces/right_flap/limits"]
    assert healthy["Measurements:values"][50] == [pytest.approx(0.0)]
    assert healthy["Measurements:variances"][50] == [pytest.approx(30.0 ** 2)]
    colours = rec["world/vehicle/surfaces/right_tail/plate/shape"]["Boxes3D:colors"]
    assert colours[-1] != rec["world/vehicle/surfaces/right_flap/plate/shape"]["Boxes3D:colors"][-1]
    assert rec["timing/method"]["StateChange:state"] == [["mpca"]]
    static = rec["static"]
    assert {"world", "world/vehicle/body", "world/vehicle/surfaces/right_tail/plate/shape"} <= set(static)


def test_logged_values_are_the_runs_own(tmp_path):
    scenario, base = get_scenario("T2-6"), load_base_vehicle(None)
    rrd = tmp_path / "values.rrd"
    telemetry = Telemetry(RerunMode("save", path=rrd), scenario_vehicle(scenario, base), scenario_id="T2-6",
                          allocator="mpca", max_batch_steps=40)   # several batches
    rep = run_case(scenario, "mpca", 3.0, base, telemetry=telemetry)
    telemetry.close(rep.result)
    r, rec = rep.result, read_recording(rrd)
    assert telemetry.stats.steps == 150 and telemetry.stats.batches >= 4
    rates = np.array(rec["rates/q"]["Scalars:scalars"])
    np.testing.assert_allclose(rates, np.degrees(np.stack([r.omega_cmd[:, 1], r.omega_m[:, 1], r.omega[:, 1]], 1)))
    np.testing.assert_allclose(np.array(rec["errors/p"]["Scalars:scalars"])[:, 0],
                               np.degrees(r.omega_m[:, 0] - r.omega[:, 0]), atol=1e-12)
    accel = np.array(rec["accel/r"]["Scalars:scalars"])
    np.testing.assert_allclose(accel[:, 0], np.degrees(r.y_des[:, 2]))
    np.testing.assert_allclose(accel[:, 1], np.degrees(r.control_accel[:, 2] - r.intercept[:, 2]))
    surf = np.array(rec["surfaces/body_flap"]["Scalars:scalars"])
    np.testing.assert_allclose(surf, np.degrees(np.stack([r.command[:, 4], r.deflection[:, 4]], 1)))
    timing = np.array(rec["timing/compute"]["Scalars:scalars"])
    np.testing.assert_allclose(timing, np.stack([r.compute_time_s, r.call_time_s], 1) * 1e3)
    quats = np.array(rec["world/vehicle"]["Transform3D:quaternion"])[:, 0, :]
    expected, _ = integrate_attitude([0.0, math.sin(base.alpha_rad / 2), 0.0, math.cos(base.alpha_rad / 2)],
                                     r.omega, 0.02)
    np.testing.assert_allclose(quats, expected, atol=1e-6)   # stored as float32
    plate = np.array(rec["world/vehicle/surfaces/left_flap/plate"]["Transform3D:quaternion"])[:, 0, :]
    np.testing.assert_allclose(2 * np.arctan2(plate[:, 1], plate[:, 3]), r.deflection[:, 1], atol=1e-6)


def test_unstable_run_logs_its_steps_and_the_instability(tmp_path):
    scenario, base = get_scenario("T2-4"), load_base_vehicle(None)   # MOIC goes unstable here (paper and ours)
    rrd = tmp_path / "unstable.rrd"
    telemetry = Telemetry(RerunMode("save", path=rrd), scenario_vehicle(scenario, base), allocator="moic")
    rep = run_case(scenario, "moic", None, base, telemetry=telemetry)
    telemetry.close(rep.result)
    m = rep.result.metrics
    assert m.unstable and 100 < m.steps < 2500
    rec = read_recording(rrd)
    for path in per_step_paths(NAMES):
        assert len(rec[path]["t"]) == m.steps, path
    unstable = [t for t in flat(rec["events"]["TextLog:text"]) if "UNSTABLE" in t]
    assert len(unstable) == 1 and f"after {m.steps} steps" in unstable[0]
    assert "ERROR" in flat(rec["events"]["TextLog:level"])


class FallbackLink:
    """MPCA, except on steps 30..39, where the MOIC allocator answers, and 40..44, where the last command is
    held: the sequence of methods the deadline monitor produces when MPCA overruns and then MOIC fails too."""

    def __init__(self, vehicle):
        self.mpca, self.moic, self.k, self.last = Allocator(vehicle, "mpca"), Allocator(vehicle, "moic"), 0, None

    def set_failure(self, failure):
        self.mpca.set_failure(failure)
        self.moic.set_failure(failure)

    def step(self, demand):
        k, self.k = self.k, self.k + 1
        result = (self.moic if 30 <= k < 40 else self.mpca).step(demand)
        if 40 <= k < 45:
            result = AllocationResult(self.last, result.unallocated, result.saturation, result.status, 0, "hold")
        self.last = result.command_rad
        return result


def test_method_changes_are_state_changes_and_events(tmp_path):
    scenario, base = get_scenario("T1-1"), load_base_vehicle(None)
    vehicle = scenario_vehicle(scenario, base)
    rrd = tmp_path / "fallback.rrd"
    telemetry = Telemetry(RerunMode("save", path=rrd), vehicle, allocator="mpca")
    result = run(scenario, FallbackLink(vehicle), duration_s=1.2, vehicle=base, observer=telemetry)
    telemetry.close(result)
    rec = read_recording(rrd)
    method = rec["timing/method"]
    assert method["StateChange:state"] == [["mpca"], ["moic"], ["hold"], ["mpca"]]
    assert method["step"] == [0, 30, 40, 45]
    events = dict(zip(rec["events"]["step"][1:], zip(flat(rec["events"]["TextLog:level"])[1:],
                                                     flat(rec["events"]["TextLog:text"])[1:])))
    assert events[30][0] == "WARN" and "mpca -> MOIC fallback" in events[30][1]
    assert events[40][0] == "WARN" and "HOLD" in events[40][1]
    assert events[45][0] == "INFO" and "-> MPCA" in events[45][1]


def test_observer_sees_exactly_the_recorded_rows():
    class Collect:
        def __init__(self):
            self.rows, self.failures = [], []

        def failure(self, t_s, failure):
            self.failures.append((t_s, failure))

        def step(self, k, t_s, omega_cmd, omega_m, omega, y_des, intercept, control_accel, command, deflection,
                 result, call_time_s):
            self.rows.append((k, t_s, omega.copy(), command.copy(), deflection.copy(), result.method, call_time_s))

    scenario = Scenario("lock", 0.7, 20, 12, 10, failures=((0.5, Failure(2, FailureKind.LOCKED, float("nan"))),))
    base = load_base_vehicle(None)
    seen = Collect()
    r = run(scenario, Allocator(scenario_vehicle(scenario, base), "moic"), duration_s=1.0, observer=seen)
    assert [row[0] for row in seen.rows] == list(range(50))
    np.testing.assert_array_equal(np.array([row[2] for row in seen.rows]), r.omega)
    np.testing.assert_array_equal(np.array([row[3] for row in seen.rows]), r.command)
    np.testing.assert_array_equal(np.array([row[4] for row in seen.rows]), r.deflection)
    np.testing.assert_array_equal([row[6] for row in seen.rows], r.call_time_s)
    assert seen.failures == list(r.failures) and seen.failures[0][0] == pytest.approx(0.5)


def test_rrd_verify_accepts_the_recording(tmp_path):
    rrd = tmp_path / "verify.rrd"
    assert main(["--scenario", "T2-8", "--duration", "1", "--rerun", f"save={rrd}"]) == 0
    exe = rerun_executable()
    assert exe is not None
    # the rerun CLI keeps an analytics config; keep it in tmp_path and switched off
    env = {**os.environ, "XDG_CONFIG_HOME": str(tmp_path / "config"), "XDG_DATA_HOME": str(tmp_path / "data")}
    subprocess.run([exe, "analytics", "disable"], env=env, capture_output=True, timeout=60, check=True)
    done = subprocess.run([exe, "rrd", "verify", str(rrd)], env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "1 file verified without error" in done.stdout + done.stderr


@pytest.mark.parametrize("text, expected", [
    ("off", RerunMode("off")),
    ("save=out/run.rrd", RerunMode("save", path=Path("out/run.rrd"))),
    ("connect", RerunMode("connect", url=DEFAULT_CONNECT_URL)),
    ("connect=rerun+http://10.0.0.2:9877/proxy", RerunMode("connect", url="rerun+http://10.0.0.2:9877/proxy")),
    ("serve", RerunMode("serve", port=9876)),
    ("serve=9999", RerunMode("serve", port=9999)),
    ("spawn", RerunMode("spawn", port=9876)),
])
def test_modes_parse(text, expected):
    assert parse_rerun_mode(text) == expected
    assert parse_rerun_mode(str(expected)) == expected


@pytest.mark.parametrize("text, words", [
    ("on", ["expected one of", "save=FILE"]),
    ("save", ["save=FILE"]),
    ("save=", ["save=FILE"]),
    ("connect=http://127.0.0.1:9876/proxy", ["rerun+http://HOST:PORT/proxy"]),
    ("connect=rerun+http://127.0.0.1:9876/", ["path /proxy"]),
    ("serve=0", ["1..65535"]),
    ("serve=http", ["1..65535"]),
    ("spawn=", ["give a port"]),
])
def test_bad_modes_say_what_is_wrong(text, words):
    with pytest.raises(TelemetryError) as err:
        parse_rerun_mode(text)
    for word in words:
        assert word in str(err.value)


def test_cli_bad_mode_and_missing_directory_are_one_line_exit_2(tmp_path, capsys):
    assert main(["--scenario", "T1-1", "--rerun", "loud"]) == 2
    err = capsys.readouterr().err
    assert "--rerun" in err and "expected one of" in err and "Traceback" not in err
    missing = tmp_path / "nowhere" / "x.rrd"
    assert main(["--scenario", "T1-1", "--rerun", f"save={missing}"]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and "does not exist" in captured.err and len(captured.err.strip().splitlines()) == 1
    assert not missing.parent.exists()


def test_connect_without_a_viewer_is_refused(capsys):
    port = free_port()   # nothing listens there
    assert main(["--scenario", "T1-1", "--rerun", f"connect=rerun+http://127.0.0.1:{port}/proxy"]) == 2
    assert "no Rerun viewer or server answers" in capsys.readouterr().err


def test_spawn_without_a_display_is_refused_before_anything_starts(monkeypatch, capsys):
    if not sys.platform.startswith("linux"):
        pytest.skip("the display check is Linux's DISPLAY/WAYLAND_DISPLAY")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    port = free_port()
    assert main(["--scenario", "T1-1", "--duration", "1", "--rerun", f"spawn={port}"]) == 2
    assert "needs a display" in capsys.readouterr().err
    with pytest.raises(OSError):   # no viewer came up on the port
        import socket
        socket.create_connection(("127.0.0.1", port), timeout=0.5).close()


def _listening(port: int) -> set[str]:
    """Local addresses (hex, as /proc/net/tcp{,6} writes them) listening on ``port``."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        if not Path(table).exists():
            continue
        for line in Path(table).read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            addr, hex_port = local.rsplit(":", 1)
            if state == "0A" and int(hex_port, 16) == port:
                found.add(addr)
    return found


@pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="reads the kernel's socket table")
def test_serve_binds_loopback_only(tmp_path):
    port = free_port()
    vehicle = scenario_vehicle(get_scenario("T1-1"), load_base_vehicle(None))
    telemetry = Telemetry(RerunMode("serve", port=port), vehicle, allocator="mpca")
    try:
        assert _listening(port) == {"0100007F"}   # 127.0.0.1 only, on no other address
        with pytest.raises(TelemetryError, match="in use"):
            Telemetry(RerunMode("serve", port=port), vehicle)
        telemetry.close()
    finally:
        telemetry.shutdown()


def test_attitude_integrates_a_constant_pitch_rate():
    q0 = [0.0, math.sin(0.05), 0.0, math.cos(0.05)]   # pitch 0.1 rad
    quats, q_end = integrate_attitude(q0, np.tile([0.0, 0.2, 0.0], (50, 1)), 0.02)
    pitch = 2 * np.arctan2(quats[:, 1], quats[:, 3])
    np.testing.assert_allclose(pitch, 0.1 + 0.2 * 0.02 * np.arange(50), atol=1e-12)
    assert 2 * math.atan2(q_end[1], q_end[3]) == pytest.approx(0.1 + 0.2 * 1.0)
    np.testing.assert_allclose(np.linalg.norm(quats, axis=1), 1.0)
    # a roll rate turns about body x whatever the pitch: the pitch stays, the roll grows
    quats, _ = integrate_attitude([0.0, 0.0, 0.0, 1.0], np.tile([0.5, 0.0, 0.0], (10, 1)), 0.02)
    np.testing.assert_allclose(2 * np.arctan2(quats[:, 0], quats[:, 3]), 0.5 * 0.02 * np.arange(10), atol=1e-12)
