"""mpca.schemas.keys: the Zenoh key expressions of docs/design.md §5, and vehicle ids that would break them are refused."""
import pytest

from mpca.schemas import keys


def test_keys_of_one_vehicle():
    assert keys.all_keys("x40a-1") == {
        "demand": "mpca/x40a-1/demand", "failure": "mpca/x40a-1/failure", "surfaces": "mpca/x40a-1/surfaces",
        "status": "mpca/x40a-1/status", "alive_allocator": "mpca/x40a-1/alive/allocator",
        "alive_sim": "mpca/x40a-1/alive/sim", "config": "mpca/x40a-1/config"}


@pytest.mark.parametrize("bad", ["", "a/b", "*", "x**", "$x", "a#", "what?", "two words", "tab\t", "new\nline",
                                 "nul\x00"])
def test_bad_vehicle_ids_are_refused_with_a_clear_message(bad):
    with pytest.raises(ValueError, match="vehicle id"):
        keys.demand(bad)


def test_a_vehicle_id_must_be_a_string():
    with pytest.raises(ValueError, match="must be a str"):
        keys.status(7)
