"""Scenarios (sim_client/scenarios.py): the paper's tables, custom files and their errors."""
import math

import pytest

from mpca.schemas.contract import FailureKind
from mpca.schemas.vehicle import load_vehicle
from mpca.sim_client.scenarios import (PAPER_RESULTS, SCENARIO_IDS, ScenarioFileError, get_scenario, load_scenario_file,
                                  scenario_vehicle)

BASE = load_vehicle()


def test_all_ids_load_with_the_tables_parameters():
    assert SCENARIO_IDS == tuple(f"T1-{i}" for i in range(1, 7)) + tuple(f"T2-{i}" for i in range(1, 9))
    table = {"T1-1": (0.7, 20, 12, 10), "T1-2": (0.7, 12, 8, 5), "T1-3": (0.7, 10, 8, 5), "T1-4": (0.5, 20, 12, 10),
             "T1-5": (0.5, 12, 8, 5), "T1-6": (0.5, 10, 8, 5), "T2-1": (0.7, 20, 12, 10), "T2-2": (0.7, 12, 8, 5),
             "T2-3": (0.5, 20, 12, 10), "T2-4": (0.5, 12, 8, 5), "T2-5": (0.7, 20, 12, 10), "T2-6": (0.7, 12, 8, 5),
             "T2-7": (0.5, 20, 12, 10), "T2-8": (0.5, 12, 8, 5)}
    for sid in SCENARIO_IDS:
        s = get_scenario(sid)
        assert (s.zeta, s.omega_n_wing, s.omega_n_tail, s.omega_n_body) == table[sid]
        assert s.duration_s == 50.0
        v = scenario_vehicle(s, BASE)
        for surf in v.surfaces:
            assert surf.zeta == s.zeta and surf.omega_n_rad_s == s.omega_n[surf.group]
        assert scenario_vehicle(s, v) == v  # idempotent
        if sid.startswith("T1"):
            assert s.failures == ()
        else:
            ((t, f),) = s.failures
            assert t == 0.0 and f.kind == FailureKind.LOCKED
            n = int(sid[3:])
            assert (f.surface, f.position_rad) == ((0, 0.0) if n <= 4 else (2, math.radians(-1.5)))
        assert sid in PAPER_RESULTS
    assert PAPER_RESULTS["T2-4"].moic_unstable and PAPER_RESULTS["T2-4"].moic_mse is None
    assert PAPER_RESULTS["T2-8"].moic_max_error == 2.53 and PAPER_RESULTS["T1-1"].mpca_mse == 3.07e-3
    with pytest.raises(KeyError, match="T1-1"):
        get_scenario("T3-1")


def write(tmp_path, text, name="case.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_custom_file(tmp_path):
    p = write(tmp_path, """
[scenario]
description = "right tail locks mid-flight"
base = "T1-4"
duration_s = 30.0
[actuators]
omega_n_tail_rad_s = 9.0
[[failure]]
surface = "right_tail"
kind = "locked"
time_s = 20.0
[[failure]]
surface = 0
kind = "loss"
time_s = 5.0
loss_fraction = 0.25
[[failure]]
surface = "body_flap"
kind = "floating"
time_s = 0
""", "tail_lock.toml")
    s = load_scenario_file(p)
    assert s.id == "tail_lock" and s.duration_s == 30.0 and s.description == "right tail locks mid-flight"
    assert (s.zeta, s.omega_n_wing, s.omega_n_tail, s.omega_n_body) == (0.5, 20.0, 9.0, 10.0)
    assert [t for t, _ in s.failures] == [0.0, 5.0, 20.0]  # sorted by time
    (_, fl), (_, loss), (_, lock) = s.failures
    assert fl.kind == FailureKind.FLOATING and fl.surface == 4
    assert loss.kind == FailureKind.LOSS and loss.loss_fraction == 0.25
    assert lock.kind == FailureKind.LOCKED and lock.surface == 2 and math.isnan(lock.position_rad)
    p2 = write(tmp_path, """
[scenario]
id = "full"
[actuators]
zeta = 0.6
omega_n_wing_rad_s = 15
omega_n_tail_rad_s = 10
omega_n_body_rad_s = 6
[[failure]]
surface = "right_tail"
kind = "locked"
time_s = 1.0
position_deg = -1.5
""")
    s2 = load_scenario_file(p2)
    assert s2.id == "full" and s2.failures[0][1].position_rad == pytest.approx(math.radians(-1.5))


@pytest.mark.parametrize("text, fragment", [
    ("[scenario]\nbase = 'T1-1'\ncolour = 'red'\n", "colour"),
    ("[scenario]\nbase = 'T9-9'\n", "scenario.base = 'T9-9'"),
    ("[actuators]\nzeta = 0.7\nomega_n_wing_rad_s = 20\nomega_n_tail_rad_s = 12\n", "omega_n_body_rad_s: missing"),
    ("[scenario]\nbase = 'T1-1'\n[actuators]\nzeta = -0.7\n", "actuators.zeta = -0.7"),
    ("[scenario]\nbase = 'T1-1'\n[actuators]\nzeta = 'high'\n", "actuators.zeta = 'high'"),
    ("[scenario]\nbase = 'T1-1'\n[actuators]\nomega_n_fin_rad_s = 3\n", "omega_n_fin_rad_s"),
    ("[scenario]\nbase = 'T1-1'\n[[failure]]\nsurface = 'canard'\nkind = 'locked'\ntime_s = 1\n", "surface = 'canard'"),
    ("[scenario]\nbase = 'T1-1'\n[[failure]]\nsurface = 7\nkind = 'locked'\ntime_s = 1\n", "surface = 7"),
    ("[scenario]\nbase = 'T1-1'\n[[failure]]\nsurface = 0\nkind = 'stuck'\ntime_s = 1\n", "kind = 'stuck'"),
    ("[scenario]\nbase = 'T1-1'\n[[failure]]\nsurface = 0\nkind = 'locked'\ntime_s = 60\n", "time_s = 60"),
    ("[scenario]\nbase = 'T1-1'\n[[failure]]\nsurface = 0\nkind = 'locked'\n", "time_s: missing"),
    ("[scenario]\nbase = 'T1-1'\n[[failure]]\nsurface = 0\nkind = 'locked'\ntime_s = 1\nposition_deg = 45\n",
     "position_deg = 45"),
    ("[scenario]\nbase = 'T1-1'\n[[failure]]\nsurface = 0\nkind = 'loss'\ntime_s = 1\n", "loss_fraction: missing"),
    ("[scenario]\nbase = 'T1-1'\n[[failure]]\nsurface = 0\nkind = 'loss'\ntime_s = 1\nloss_fraction = 1.5\n",
     "loss_fraction = 1.5"),
    ("[scenario]\nbase = 'T1-1'\n[[failure]]\nsurface = 0\nkind = 'floating'\ntime_s = 1\nposition_deg = 2\n",
     "position_deg = 2"),
    ("[scenario]\nbase = 'T1-1'\n[[failure]]\nsurface = 0\nkind = 'locked'\ntime_s = 1\n"
     "[[failure]]\nsurface = 'right_flap'\nkind = 'loss'\ntime_s = 2\nloss_fraction = 0.5\n", "repeats"),
    ("[scenario\nbase = 'T1-1'\n", "not valid TOML"),
])
def test_bad_file_gives_a_clear_error(tmp_path, text, fragment):
    with pytest.raises(ScenarioFileError, match=None) as err:
        load_scenario_file(write(tmp_path, text))
    assert fragment in str(err.value)
    assert isinstance(err.value, ValueError)


def test_missing_file(tmp_path):
    with pytest.raises(ScenarioFileError, match="no such scenario file"):
        load_scenario_file(tmp_path / "nope.toml")
