"""JSBSim aircraft as the simulator's truth (sim_client/jsbsim_fdm.py, jsbsim_model.py; schemas/vehicles/f22.toml,
t38.toml): the pass-through model, the trim, the identified G against JSBSim's own moments, closed-loop flights,
locked surfaces as JSBSim sees them, and mpca-sim --fdm jsbsim."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

jsbsim = pytest.importorskip("jsbsim")

from mpca.service.allocator import Allocator  # noqa: E402
from mpca.schemas.vehicle import VehicleFileError, load_vehicle, parse_vehicle  # noqa: E402
from mpca.sim_client.cli import main  # noqa: E402
from mpca.schemas.contract import SAMPLE_PERIOD_S  # noqa: E402
from mpca.sim_client.jsbsim_fdm import ACCELERATIONS, TRANSLATIONAL, JSBSimFDM, inertia  # noqa: E402
from mpca.sim_client import jsbsim_model  # noqa: E402
from mpca.sim_client.jsbsim_model import FCS_ACTIVE, ModelError, passthrough_model  # noqa: E402
from mpca.sim_client.loop import run, scenario_vehicle  # noqa: E402
from mpca.sim_client.scenarios import get_scenario, load_scenario_file  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
AIRCRAFT = {"f22": (ROOT / "schemas/vehicles/f22.toml", ROOT / "schemas/scenarios/f22_elevator_lock.toml"),
            "t38": (ROOT / "schemas/vehicles/t38.toml", ROOT / "schemas/scenarios/t38_aileron_lock.toml")}
MODELS = Path(jsbsim.get_default_root_dir()) / "aircraft"
MOMENTS = ("moments/l-total-lbsft", "moments/m-total-lbsft", "moments/n-total-lbsft")
LOCK_BAND_RAD = math.radians(0.05)       # the allocator's lock band (paper §IV.B)


def vehicle(name: str):
    return load_vehicle(AIRCRAFT[name][0])


# ---- the pass-through copy (pure) ---------------------------------------------------------------------------------
def test_passthrough_removes_what_writes_the_driven_surfaces_and_keeps_the_rest():
    text = (MODELS / "T38" / "T38.xml").read_text()
    driven = [s.jsbsim_property for s in vehicle("t38").surfaces]
    copy, removed, dropped, throttles = passthrough_model(text, driven)
    assert sorted(removed) == sorted(["Elevator Control", "Left Aileron Control", "Right Aileron Control",
                                      "Rudder Control", "Flaps Control", "Throttle1", "Throttle2"])
    assert throttles == ["fcs/throttle-pos-norm[0]", "fcs/throttle-pos-norm[1]"]
    assert "Flap Position Normalizer" in dropped     # fcs/flap-pos-norm: the aerodynamics read only the degrees
    assert "Gear Control" in copy                    # gear/gear-pos-norm: kept
    assert copy.count(f'execute="{FCS_ACTIVE}"') == copy.count("<channel ") > 0
    assert "<output" not in copy.split("</flight_control>")[1]   # no CSV logs


PRUNED = """<fdm_config><flight_control><channel name="law">
  <pure_gain name="fcs/gain"><input>fcs/elevator-cmd-norm</input><gain>2</gain></pure_gain>
  <summer name="fcs/error"><input>fcs/gain</input><input>-fcs/windup</input></summer>
  <integrator name="fcs/windup"><input>fcs/error</input><c1>1</c1></integrator>
  <pure_gain name="fcs/read-by-aero"><input>fcs/upstream</input><gain>1</gain></pure_gain>
  <pure_gain name="fcs/upstream"><input>velocities/q-rad_sec</input><gain>1</gain></pure_gain>
  <switch name="fcs/tested"><default value="0"/><test value="1">fcs/in-a-test GT 0</test></switch>
  <pure_gain name="fcs/in-a-test"><input>fcs/elevator-cmd-norm</input><gain>1</gain></pure_gain>
  <pure_gain name="fcs/engine-reads"><input>fcs/elevator-cmd-norm</input><gain>1</gain></pure_gain>
  <pure_gain name="fcs/throttle"><input>fcs/throttle-cmd-norm</input><output>fcs/throttle-pos-norm[1]</output>
    <gain>1</gain></pure_gain>
  <kinematic name="fcs/gear"><input>gear/gear-cmd-norm</input><output>gear/gear-pos-norm</output></kinematic>
  <sensor name="fcs/noisy"><input>velocities/q-rad_sec</input><noise variation="PERCENT">0.01</noise></sensor>
</channel><channel name="dead"><pure_gain name="fcs/alone"><input>fcs/x</input><gain>1</gain></pure_gain></channel>
</flight_control><aerodynamics><function><product><property>fcs/read-by-aero</property>
  <property>fcs/tested</property><property>fcs/elevator-pos-rad</property></product></function></aerodynamics>
</fdm_config>"""


def test_passthrough_drops_what_nothing_reads():
    copy, removed, dropped, _ = passthrough_model(PRUNED, ["fcs/elevator-pos-rad"], {"fcs/engine-reads"})
    assert removed == []
    assert sorted(dropped) == ["fcs/alone", "fcs/error", "fcs/gain", "fcs/windup"]   # a dead loop goes as a whole
    assert 'name="dead"' not in copy                                                 # so does an empty channel
    for kept in ("read-by-aero", "upstream", "tested", "in-a-test", "engine-reads", "throttle", "gear", "noisy"):
        assert f'name="fcs/{kept}"' in copy, kept


def test_passthrough_declares_what_the_fcs_does_not_bind():
    text = (MODELS / "f22" / "f22.xml").read_text()
    copy, removed, dropped, _ = passthrough_model(text, [s.jsbsim_property for s in vehicle("f22").surfaces])
    assert "fcs/tvc-position" in removed and "fcs/elevator-position" in removed
    fcs = copy.split("<flight_control")[1].split("</flight_control>")[0]
    assert ">fcs/tvc-pos-rad</property>" in fcs                          # declared: FGFCS has no such property
    assert ">fcs/elevator-pos-rad</property>" not in fcs                 # bound by FGFCS itself
    assert "fcs/pitch-rate-integrator" in dropped and "fcs/thrust-normalized" not in dropped   # CmDtv reads it


@pytest.mark.parametrize("text, driven, words", [
    ("<fdm_config><aerodynamics/></fdm_config>", ["fcs/x"], ["flight_control"]),
    ("<fdm_config><flight_control><channel name='a'/></flight_control><aerodynamics><function><property>"
     "fcs/elevator-pos-rad</property></function></aerodynamics></fdm_config>", ["fcs/elevatr-pos-rad"],
     ["fcs/elevatr-pos-rad", "never read"]),
    ("<fdm_config><flight_control><channel name='a' execute='x'/></flight_control></fdm_config>", [], ["execute"]),
    ("<fdm_config", [], ["XML"]),
])
def test_passthrough_refuses_what_it_cannot_bypass(text, driven, words):
    with pytest.raises(ModelError) as err:
        passthrough_model(text, driven)
    assert all(w in str(err.value) for w in words)


# ---- vehicle files -----------------------------------------------------------------------------------------------
def test_vehicle_files_name_the_properties_and_convert_units():
    f22, t38 = vehicle("f22"), vehicle("t38")
    assert f22.jsbsim.model == "f22" and t38.jsbsim.model == "T38"
    assert [s.name for s in f22.surfaces] == ["aileron", "elevator", "tvc", "rudder"]
    assert f22.surfaces[2].jsbsim_property == "fcs/tvc-pos-rad" and f22.surfaces[2].jsbsim_per_rad == 1.0
    elevator = t38.surfaces[2]
    assert elevator.jsbsim_unit == "norm" and elevator.max_rad * elevator.jsbsim_per_rad == pytest.approx(0.583, 1e-3)
    assert t38.surfaces[4].jsbsim_per_rad == pytest.approx(180 / math.pi)                      # flap in degrees


def _with(name: str, old: str, new: str) -> dict:
    import tomllib
    text = AIRCRAFT[name][0].read_text()
    assert old in text
    return tomllib.loads(text.replace(old, new, 1))


@pytest.mark.parametrize("data, words", [
    (_with("t38", 'jsbsim_unit = "norm"\njsbsim_deg_per_unit = 20.0  # assumed', 'jsbsim_unit = "norm"'),
     ["surface[0].jsbsim_deg_per_unit", "missing"]),
    (_with("t38", 'jsbsim_unit = "deg"', 'jsbsim_unit = "deg"\njsbsim_deg_per_unit = 1.0'),
     ["surface[4].jsbsim_deg_per_unit", "only for"]),
    (_with("f22", 'jsbsim_unit = "rad"', 'jsbsim_unit = "grad"'), ["surface[0].jsbsim_unit", "'grad'"]),
    (_with("f22", 'jsbsim_property = "fcs/tvc-pos-rad"', 'jsbsim_property = "fcs/elevator-pos-rad"'),
     ["jsbsim_property repeats"]),
    (_with("f22", "altitude_m = 9144.0", "altitude_m = 'high'"), ["jsbsim.altitude_m", "'high'"]),
])
def test_bad_jsbsim_keys_are_refused_by_name(data, words):
    with pytest.raises(VehicleFileError) as err:
        parse_vehicle(data, "v.toml")
    assert all(w in str(err.value) for w in words)


def test_jsbsim_keys_without_a_jsbsim_section_are_refused():
    data = _with("f22", "", "")
    del data["jsbsim"]
    with pytest.raises(VehicleFileError, match=r"surface\[0\].jsbsim_property = .*without a \[jsbsim\] section"):
        parse_vehicle(data, "v.toml")


# ---- trim and identification --------------------------------------------------------------------------------------
@pytest.fixture(scope="module", params=sorted(AIRCRAFT))
def trimmed(request):
    v = vehicle(request.param)
    fdm = JSBSimFDM(v, SAMPLE_PERIOD_S, 20)
    delta = fdm.initial_deflection()
    yield request.param, v, fdm, delta
    fdm.close()


def test_trim_is_steady_level_flight_with_the_surfaces_in_the_model(trimmed):
    name, v, fdm, delta = trimmed
    ex = fdm.exec
    assert np.max(np.abs([ex[p] for p in TRANSLATIONAL])) < 1e-5                     # ft/s²
    assert np.max(np.abs([ex[p] for p in ACCELERATIONS])) < 1e-7                     # rad/s²
    assert ex["velocities/vt-fps"] * 0.3048 == pytest.approx(v.jsbsim.airspeed_m_s, rel=1e-9)
    assert ex["position/h-sl-ft"] * 0.3048 == pytest.approx(v.jsbsim.altitude_m, abs=1e-6)
    assert abs(ex["flight-path/gamma-rad"]) < 1e-9 and ex["gear/gear-pos-norm"] == 0.0
    values = [ex[s.jsbsim_property] / s.jsbsim_per_rad for s in v.surfaces]
    np.testing.assert_allclose(values, delta, atol=1e-12)
    assert np.all((v.lower_rad <= delta) & (delta <= v.upper_rad))


def _moment_difference(fdm, delta: np.ndarray, i: int, h: float) -> np.ndarray:
    """J⁻¹ ∂M/∂δ_i by a central difference of JSBSim's total moments about the CG (integration suspended,
    FCS off, each side evaluated after three base evaluations so that α̇ and β̇ are the base point's)."""
    ex, sides = fdm.exec, []
    for sign in (1.0, -1.0):
        for _ in range(3):
            fdm._set_surfaces(delta)
            ex.run()
        moved = delta.copy()
        moved[i] += sign * h
        fdm._set_surfaces(moved)
        ex.run()
        sides.append(np.array([ex[p] for p in MOMENTS]))
    jac = inertia(ex)
    return np.linalg.solve(jac, (sides[0] - sides[1]) / (2 * h))


@pytest.mark.parametrize("name", sorted(AIRCRAFT))
def test_identified_effectiveness_matches_a_finite_difference_of_jsbsims_moments(name):
    v = vehicle(name)
    fdm = JSBSimFDM(v, SAMPLE_PERIOD_S, 20)
    scenario = get_scenario("T1-1")
    run(scenario, Allocator(scenario_vehicle(scenario, v), "wls"), duration_s=4.5, vehicle=v, fdm=fdm)
    now = np.array([fdm.exec[s.jsbsim_property] / s.jsbsim_per_rad for s in v.surfaces])   # mid pull-up
    assert abs(fdm.measure()[0][1]) > math.radians(1.0)
    ident = fdm.identify(now, np.ones(v.m))
    accelerations = [fdm.exec[p] for p in ACCELERATIONS]
    fdm.exec.suspend_integration()
    fdm.exec[FCS_ACTIVE] = 0.0
    try:
        reference = np.column_stack([_moment_difference(fdm, now, i, 1e-4) for i in range(v.m)])
    finally:
        fdm.exec[FCS_ACTIVE] = 1.0
        fdm.exec.resume_integration()
        fdm.close()
    error = np.abs(ident.effectiveness - reference) / np.linalg.norm(reference, axis=0)
    assert error.max() < 1e-3, error                   # measured 4.3e-6 (F-22: its CLadot), 4.7e-13 (T-38)
    # the controller's model at δ_k: f + ε + G δ_k is JSBSim's angular acceleration (the α̇ the last perturbation
    # leaves in the final evaluation: ~1e-7 rad/s²)
    np.testing.assert_allclose(fdm._f_k + ident.intercept + ident.effectiveness @ now, accelerations, atol=1e-6)


@pytest.mark.filterwarnings("ignore::PendingDeprecationWarning")   # jsbsim's bindings return np.matrix
def test_effectiveness_follows_the_model_tables():
    """Hand-computable columns: the T-38's ailerons and elevator act linearly on their normalised positions
    (T38.xml CldaL 0.0193, CldaR -0.0193, Cmde -0.195 and CLde 0.06 per unit); the elevator's lift acts at the
    aerodynamic reference point, so about the CG it adds r × F."""
    v = vehicle("t38")
    fdm = JSBSimFDM(v, SAMPLE_PERIOD_S, 20)
    try:
        delta = fdm.initial_deflection()
        g = fdm.identify(delta, np.ones(v.m)).effectiveness
        ex = fdm.exec
        qs, alpha = ex["aero/qbar-psf"] * ex["metrics/Sw-sqft"], ex["aero/alpha-rad"]
        jac = inertia(ex)
        aileron, elevator = v.surfaces[0].jsbsim_per_rad, v.surfaces[2].jsbsim_per_rad
        rp, cg = np.ravel(ex.get_aircraft().get_xyz_rp()), np.ravel(ex.get_mass_balance().get_xyz_cg())
        arm_x, arm_z = -(rp[0] - cg[0]) / 12.0, -(rp[2] - cg[2]) / 12.0     # structural inches → body ft
        lift = qs * 0.06 * elevator
        pitch = qs * ex["metrics/cbarw-ft"] * -0.195 * elevator + arm_z * lift * math.sin(alpha) \
            + arm_x * lift * math.cos(alpha)
        np.testing.assert_allclose(g[:, 0], np.linalg.solve(jac, [qs * ex["metrics/bw-ft"] * 0.0193 * aileron, 0, 0]),
                                   rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(g[:, 1], -g[:, 0], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(g[:, 2], np.linalg.solve(jac, [0.0, pitch, 0.0]), rtol=1e-6, atol=1e-9)
    finally:
        fdm.close()


# ---- flights ------------------------------------------------------------------------------------------------------
class PropertyLog:
    """A StepObserver that reads the JSBSim properties the surfaces drive, at each recorded step."""

    def __init__(self, fdm, v):
        self.fdm, self.surfaces, self.values = fdm, v.surfaces, []

    def failure(self, t_s, failure):
        pass

    def step(self, k, t_s, *args):
        self.values.append([self.fdm.exec[s.jsbsim_property] / s.jsbsim_per_rad for s in self.surfaces])


@pytest.mark.parametrize("name", sorted(AIRCRAFT))
def test_mpca_flies_the_pull_up_and_jsbsim_flies_the_actuators(name):
    v = vehicle(name)
    scenario = get_scenario("T1-1")
    fdm = JSBSimFDM(scenario_vehicle(scenario, v), SAMPLE_PERIOD_S, 20)
    log = PropertyLog(fdm, v)
    try:
        r = run(scenario, Allocator(scenario_vehicle(scenario, v), "mpca"), duration_s=6.0, vehicle=v, fdm=fdm,
                observer=log)
        assert fdm.exec.get_sim_time() == pytest.approx(6.0, abs=1e-9)
    finally:
        fdm.close()
    m = r.metrics
    assert not m.unstable and m.steps == 300
    assert np.max(np.abs(r.omega[:, 1])) > math.radians(4.0)       # it did pull up (5 deg/s commanded)
    assert m.pitch_max_error < 5e-3, m                            # rad/s; measured 1.7e-3 (F-22), 3.5e-4 (T-38)
    assert max(m.roll_max_error, m.yaw_max_error) < 1e-4, m
    np.testing.assert_allclose(log.values, r.deflection, atol=1e-12)  # what JSBSim flew = the truth actuators


@pytest.mark.parametrize("name", sorted(AIRCRAFT))
def test_the_fcs_nothing_reads_changes_no_bit_of_the_flight(name, monkeypatch):
    v = vehicle(name)
    scenario = get_scenario("T1-1")
    runs = []
    for prune in (True, False):
        if not prune:
            monkeypatch.setattr(jsbsim_model, "_prune", lambda fcs, read_outside: [])
        runs.append(run(scenario, Allocator(scenario_vehicle(scenario, v), "mpca"), duration_s=2.0, vehicle=v,
                        fdm="jsbsim"))
    for field in ("omega", "alpha", "beta", "intercept", "control_accel", "command", "deflection"):
        np.testing.assert_array_equal(getattr(runs[0], field), getattr(runs[1], field), err_msg=field)


@pytest.mark.parametrize("name", sorted(AIRCRAFT))
def test_a_locked_surface_stays_in_its_band_in_jsbsims_property(name):
    v = vehicle(name)
    scenario = load_scenario_file(AIRCRAFT[name][1], v)
    (_, failure), = scenario.failures
    fdm = JSBSimFDM(scenario_vehicle(scenario, v), SAMPLE_PERIOD_S, 20)
    log = PropertyLog(fdm, v)
    try:
        r = run(scenario, Allocator(scenario_vehicle(scenario, v), "mpca"), duration_s=5.0, vehicle=v, fdm=fdm,
                observer=log)
    finally:
        fdm.close()
    lock = r.failures[0][1].position_rad
    if not math.isnan(failure.position_rad):
        assert lock == pytest.approx(failure.position_rad)
    seen = np.array(log.values)[:, failure.surface]
    assert np.max(np.abs(seen - lock)) <= LOCK_BAND_RAD
    assert np.max(np.abs(r.command[:, failure.surface] - lock)) <= LOCK_BAND_RAD + 1e-12
    assert not r.metrics.unstable and np.max(np.abs(r.omega[:, 1])) > math.radians(4.0)
    assert r.metrics.pitch_max_error < 5e-3, r.metrics        # rad/s; measured 1.1e-3 (F-22 on TVC), 3.4e-4 (T-38)


# ---- the CLI ------------------------------------------------------------------------------------------------------
def test_cli_flies_jsbsim_without_a_scenario(tmp_path, capsys):
    out = tmp_path / "f22.json"
    assert main(["--fdm", "jsbsim", "--vehicle", str(AIRCRAFT["f22"][0]), "--allocator", "moic", "--duration", "1",
                 "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "JSBSim f22" in text and "trimmed level at 9144 m" in text and "T1-1" in text and "50 steps" in text
    data = json.loads(out.read_text())
    assert data["fdm"] == "jsbsim" and data["steps"] == 50 and data["unstable"] is False
    assert set(data["saturation"]["position_steps"]) == {"aileron", "elevator", "tvc", "rudder"}


@pytest.mark.parametrize("argv, words", [
    (["--fdm", "jsbsim", "--scenario", "T1-1"], ["x40a", "no [jsbsim] section"]),
    (["--fdm", "jsbsim", "--vehicle", str(AIRCRAFT["t38"][0]), "--flow-angles", "predict"], ["--flow-angles predict"]),
    (["--allocator", "mpca"], ["--scenario"]),
])
def test_cli_jsbsim_usage_errors_are_one_line(capsys, argv, words):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and all(w in err[0] for w in words)


# ---- the tools ----------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", sorted(AIRCRAFT))
def test_the_vehicle_files_linear_values_are_jsbsims_at_the_trim(name):
    """The numbers marked tools/jsbsim_derive.py in the vehicle files are what the tool identifies now."""
    import importlib.util
    spec = importlib.util.spec_from_file_location("jsbsim_derive", ROOT / "tools" / "jsbsim_derive.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    v = vehicle(name)
    derived = tool.derive(v)
    for s in v.surfaces:
        got = derived[f"surface {s.name}"]
        for key in ("cl_per_rad", "cm_per_rad", "cn_per_rad"):
            assert getattr(s, key) == pytest.approx(got[key], rel=5e-3, abs=1e-5), (s.name, key)
    assert math.degrees(v.alpha_rad) == pytest.approx(derived["flight_condition"]["alpha_deg"], abs=5e-3)
    assert v.dynamic_pressure_pa == pytest.approx(derived["flight_condition"]["dynamic_pressure_pa"], rel=1e-5)
    assert v.inertia_kg_m2[1, 1] == pytest.approx(derived["mass"]["iyy_kg_m2"], rel=1e-5)


def test_the_table_tool_writes_its_table_json_and_plot(tmp_path):
    import subprocess
    import sys
    md, js, png = tmp_path / "t.md", tmp_path / "t.json", tmp_path / "t.png"
    proc = subprocess.run([sys.executable, str(ROOT / "tools" / "jsbsim_table.py"), "--aircraft", "t38",
                           "--duration", "0.4", "--jobs", "1", "--md", str(md), "--json", str(js), "--plot", str(png)],
                          capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    cases = json.loads(js.read_text())["cases"]
    assert len(cases) == 4 and {(c["actuators"], c["failure"]) for c in cases} == {
        ("slow", True), ("fast", True), ("slow", False), ("fast", False)}
    assert all(c[m]["steps"] == 20 and c[m]["fdm"] == "jsbsim" for c in cases for m in ("mpca", "moic", "wls"))
    assert md.read_text().count("| T38 |") == 4 and png.stat().st_size > 10_000
