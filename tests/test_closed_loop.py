"""The closed loop with the real allocators: T1-1 flies with both, and MPCA tracks better."""
import pytest

from mpca.service.allocator import Allocator
from mpca.sim_client.loop import run, scenario_vehicle
from mpca.sim_client.scenarios import get_scenario


@pytest.mark.parametrize("case", ["T1-1", "T2-6"])
def test_both_allocators_fly_the_case_and_mpca_tracks_better(case):
    scenario = get_scenario(case)
    vehicle = scenario_vehicle(scenario)
    metrics = {m: run(scenario, Allocator(vehicle, m), duration_s=8.0, vehicle=vehicle).metrics
               for m in ("moic", "mpca")}
    for m in metrics.values():
        assert not m.unstable and m.steps == 400
    assert metrics["mpca"].pitch_mse < metrics["moic"].pitch_mse
    assert metrics["mpca"].pitch_max_error < metrics["moic"].pitch_max_error
