"""The public API (service/allocator.py): demand checks at the boundary, what a result carries, settings by name."""
from dataclasses import replace

import numpy as np
import pytest

from mpca.service.allocation.effectiveness import LOCK_HALF_BAND_RAD
from mpca.service.allocation.settings import MOICSettings, MPCASettings
from mpca.schemas.contract import AllocationResult, Demand, Failure, FailureKind, Saturation, SolveStatus
from mpca.service.allocator import Allocator, DemandError
from mpca.schemas.vehicle import DEFAULT_VEHICLE, load_vehicle

VEHICLE = load_vehicle()
G = VEHICLE.effectiveness()
M = VEHICLE.m
METHODS = ["mpca", "moic"]
AT_REST = np.concatenate([VEHICLE.preferred_rad, np.zeros(M)])


def good_demands(count=6):
    rng = np.random.default_rng(0)
    out = []
    for k in range(count):
        y = G @ (VEHICLE.preferred_rad + np.radians(rng.uniform(-5, 5, M)))
        out.append(Demand(y_des=y, effectiveness=G * (1 + 0.01 * k), preview=np.tile(y, (4, 1)), sequence=k))
    return out


NAN, INF = float("nan"), float("inf")
BAD = {
    "y_des short": ({"y_des": np.zeros(2)}, "y_des"),
    "y_des long": ({"y_des": np.zeros(4)}, "y_des"),
    "y_des column": ({"y_des": np.zeros((3, 1))}, "y_des"),
    "y_des scalar": ({"y_des": 0.0}, "y_des"),
    "y_des None": ({"y_des": None}, "y_des"),
    "y_des nan": ({"y_des": np.array([0.0, NAN, 0.0])}, "y_des"),
    "y_des inf": ({"y_des": np.array([0.0, 0.0, -INF])}, "y_des"),
    "effectiveness transposed": ({"effectiveness": G.T}, "effectiveness"),
    "effectiveness one surface short": ({"effectiveness": G[:, :5]}, "effectiveness"),
    "effectiveness nan": ({"effectiveness": np.where(np.arange(18).reshape(3, 6) == 7, NAN, G)}, "effectiveness"),
    "effectiveness inf": ({"effectiveness": np.where(np.arange(18).reshape(3, 6) == 12, INF, G)}, "effectiveness"),
    "preview 11 rows": ({"preview": np.zeros((11, 3))}, "preview"),
    "preview flat": ({"preview": np.zeros(3)}, "preview"),
    "preview 4 columns": ({"preview": np.zeros((5, 4))}, "preview"),
    "preview nan": ({"preview": np.array([[0.0, 0.0, 0.0], [0.0, NAN, 0.0]])}, "preview"),
    "actuator_state short": ({"actuator_state": np.zeros(2 * M - 1)}, "actuator_state"),
    "actuator_state inf": ({"actuator_state": np.where(np.arange(2 * M) == 8, INF, AT_REST)}, "actuator_state"),
}


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("case", list(BAD))
def test_bad_demand_raises_demand_error_naming_the_field(method, case):
    change, field = BAD[case]
    allocator = Allocator(VEHICLE, method)
    with pytest.raises(DemandError, match=f"^{field}:"):
        allocator.step(replace(good_demands(1)[0], **change))


@pytest.mark.parametrize("method", METHODS)
def test_bad_demands_leave_no_trace(method):
    """good, bad…, good gives exactly the commands of good, good: a rejected demand changes nothing."""
    demands = good_demands(6)
    clean, dirty = Allocator(VEHICLE, method), Allocator(VEHICLE, method)
    want = [clean.step(d).command_rad for d in demands]
    got = []
    for k, d in enumerate(demands):
        for change, _ in list(BAD.values())[k::3]:
            with pytest.raises(DemandError):
                dirty.step(replace(d, **change))
        got.append(dirty.step(d).command_rad)
    for a, b in zip(got, want):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("method", METHODS)
def test_demand_error_is_a_value_error_and_the_input_is_not_modified(method):
    assert issubclass(DemandError, ValueError)
    demand = good_demands(1)[0]
    y, g, preview = demand.y_des.copy(), demand.effectiveness.copy(), demand.preview.copy()
    state = AT_REST.copy()
    Allocator(VEHICLE, method).step(replace(demand, actuator_state=state))
    np.testing.assert_array_equal(demand.y_des, y)
    np.testing.assert_array_equal(demand.effectiveness, g)
    np.testing.assert_array_equal(demand.preview, preview)
    np.testing.assert_array_equal(state, AT_REST)


@pytest.mark.parametrize("method", METHODS)
def test_lists_and_short_previews_are_accepted(method):
    allocator = Allocator(VEHICLE, method)
    d = good_demands(1)[0]
    result = allocator.step(Demand(y_des=d.y_des.tolist(), effectiveness=G.tolist(), preview=d.preview[:1].tolist(),
                                   actuator_state=AT_REST.tolist()))
    assert result.status == SolveStatus.SOLVED
    assert allocator.step(replace(d, preview=np.zeros((0, 3)))).status == SolveStatus.SOLVED


@pytest.mark.parametrize("method", METHODS)
def test_result_carries_time_flags_status_and_method(method):
    allocator = Allocator.from_vehicle_file(DEFAULT_VEHICLE, method)
    result = allocator.step(good_demands(1)[0])
    assert isinstance(result, AllocationResult)
    assert result.compute_time_s > 0.0
    assert result.command_rad.shape == (M,) and np.all(np.isfinite(result.command_rad))
    assert result.saturation.shape == (M,) and result.saturation.dtype == np.uint8
    assert result.status == SolveStatus.SOLVED and result.method == method
    assert result.unallocated.shape == (3,)
    assert result.iterations >= 0


@pytest.mark.parametrize("method", METHODS)
def test_saturation_flags_mark_the_surfaces_on_their_limits(method):
    """A demand far out of reach: every flagged surface is on the flagged limit, and some are flagged."""
    allocator = Allocator(VEHICLE, method)
    y = G @ np.radians([80.0, -80.0, 80.0, -80.0, 60.0, 90.0])
    previous = VEHICLE.preferred_rad.copy()
    position_seen = rate_seen = 0
    for _ in range(40):
        result = allocator.step(Demand(y_des=y, effectiveness=G))
        c, flags = result.command_rad, result.saturation
        upper = (flags & Saturation.POSITION_UPPER) != 0
        lower = (flags & Saturation.POSITION_LOWER) != 0
        assert np.all(np.abs(c[upper] - VEHICLE.upper_rad[upper]) <= 1e-6)
        assert np.all(np.abs(c[lower] - VEHICLE.lower_rad[lower]) <= 1e-6)
        position_seen += int(upper.sum() + lower.sum())
        rate = (flags & (Saturation.RATE_UPPER | Saturation.RATE_LOWER)) != 0
        if method == "moic":  # the command moved by a full rate step
            step = VEHICLE.rate_max_rad_s * 0.02
            assert np.all(np.abs(np.abs(c[rate] - previous[rate]) - step[rate]) <= 1e-6)
        rate_seen += int(rate.sum())
        previous = c
    assert position_seen > 0 and rate_seen > 0


def test_unknown_method_and_settings_raise_value_error():
    with pytest.raises(ValueError, match="'pid'"):
        Allocator(VEHICLE, "pid")
    with pytest.raises(ValueError, match="horizn"):
        Allocator(VEHICLE, "mpca", {"horizn": 10})
    with pytest.raises(ValueError, match="bogus"):
        Allocator(VEHICLE, "mpca", {"target": {"bogus": 1.0}})
    with pytest.raises(ValueError, match="eps"):
        Allocator(VEHICLE, "mpca", {"osqp": {"eps": 1e-4}})
    with pytest.raises(ValueError, match="horizon"):
        Allocator(VEHICLE, "moic", {"horizon": 10})   # an MPCA setting is unknown to MOIC


def test_settings_by_name_take_effect():
    allocator = Allocator(VEHICLE, "mpca", {"horizon": 5, "tracking": {"input_weight": 0.2}})
    assert isinstance(allocator.settings, MPCASettings)
    assert allocator.settings.horizon == 5 and allocator.settings.tracking.input_weight == 0.2
    assert allocator.step(good_demands(1)[0]).status == SolveStatus.SOLVED
    moic = Allocator(VEHICLE, "moic", {"lam": 0.02})
    assert isinstance(moic.settings, MOICSettings) and moic.settings.lam == 0.02


@pytest.mark.parametrize("method", METHODS)
def test_reset_gives_the_commands_of_a_new_allocator(method):
    """MPCA makes its solvers anew on reset: bit for bit a new allocator. MOIC keeps its HiGHS model and basis:
    measured ≤ 1e-15 rad from a new one (30 random runs), so it is held to 1e-12."""
    demands = good_demands(5)
    used = Allocator(VEHICLE, method)
    for d in demands[::-1]:
        used.step(d)
    used.reset()
    fresh = Allocator(VEHICLE, method)
    for d in demands:
        np.testing.assert_allclose(used.step(d).command_rad, fresh.step(d).command_rad, rtol=0,
                                   atol=0.0 if method == "mpca" else 1e-12)


def test_reset_treats_reported_failures_alike_for_both_methods():
    y = G @ np.radians([10.0, -10.0, 0.0, 0.0, 5.0, 20.0])
    kept = {}
    for method in METHODS:
        allocator = Allocator(VEHICLE, method)
        allocator.set_failure(Failure(0, FailureKind.LOCKED, position_rad=0.0))
        allocator.step(Demand(y_des=y, effectiveness=G))
        allocator.reset()
        commands = [allocator.step(Demand(y_des=y, effectiveness=G)).command_rad[0] for _ in range(20)]
        kept[method] = bool(np.max(np.abs(commands)) <= LOCK_HALF_BAND_RAD)
    assert kept["mpca"] == kept["moic"], kept


@pytest.mark.parametrize("value", [[0.0, 0.0, [0.0]], ["a", "b", "c"]], ids=["ragged", "strings"])
def test_malformed_array_raises_demand_error(value):
    allocator = Allocator(VEHICLE, "mpca")
    with pytest.raises(DemandError, match="^y_des"):
        allocator.step(replace(good_demands(1)[0], y_des=value))
