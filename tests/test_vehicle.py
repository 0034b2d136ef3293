"""Vehicle files (schemas/vehicle.py): the default loads with the paper's numbers; every malformed file raises
VehicleFileError whose message names the key (or section, or file) and the offending value."""
import math
import re

import numpy as np
import pytest

from mpca.schemas.vehicle import DEFAULT_VEHICLE, MAX_SURFACES, VehicleFileError, load_vehicle

TEXT = DEFAULT_VEHICLE.read_text(encoding="utf-8")
FIRST_SURFACE = TEXT.index("[[surface]]")
SURFACE_BLOCK = TEXT[FIRST_SURFACE:TEXT.index("[[surface]]", FIRST_SURFACE + 1)]


def write(tmp_path, text, name="vehicle.toml"):
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def in_first_surface(old, new):
    """The default file with one line of the first [[surface]] (right_flap) replaced."""
    assert re.search(old, SURFACE_BLOCK, flags=re.M), old
    return TEXT[:FIRST_SURFACE] + re.sub(old, new, SURFACE_BLOCK, count=1, flags=re.M) + \
        TEXT[FIRST_SURFACE + len(SURFACE_BLOCK):]


def test_default_vehicle_has_the_papers_limits_in_radians():
    v = load_vehicle()
    assert v.m == 6
    assert [s.name for s in v.surfaces] == ["right_flap", "left_flap", "right_tail", "left_tail", "body_flap",
                                            "speed_brake"]
    np.testing.assert_allclose(np.degrees(v.lower_rad), [-30, -30, -30, -30, -20, 0])
    np.testing.assert_allclose(np.degrees(v.upper_rad), [30, 30, 30, 30, 25, 70])
    np.testing.assert_allclose(np.degrees(v.rate_max_rad_s), 60.0)
    np.testing.assert_allclose(v.omega_n_rad_s, [20, 20, 12, 12, 10, 10])
    np.testing.assert_allclose(v.zeta, 0.7)
    np.testing.assert_allclose(np.diag(v.inertia_kg_m2), [500, 4000, 4200])
    assert v.alpha_rad == pytest.approx(math.radians(6.0))
    # G = I⁻¹ q̄ S [b Cl; c̄ Cm; b Cn]: right flap pitch entry by hand
    assert v.effectiveness()[1, 0] == pytest.approx(7500 * 6.5 * 2.0 * -0.15 / 4000)


def test_a_valid_edited_file_loads(tmp_path):
    path = write(tmp_path, in_first_surface(r"^min_deg = -30\.0", "min_deg = -25"))
    assert math.degrees(load_vehicle(path).lower_rad[0]) == pytest.approx(-25.0)


def _malformed():
    """(id, file text, fragments the message must contain)."""
    yield "missing key", in_first_surface(r"^zeta = 0\.7.*$", ""), ["surface[0].zeta", "missing"]
    yield "unknown key", in_first_surface(r"^zeta = 0\.7", "zeta = 0.7\ncolour = 'red'"), ["surface[0]", "colour"]
    yield "non-number", in_first_surface(r"^omega_n_rad_s = 20\.0", 'omega_n_rad_s = "fast"'), \
        ["surface[0].omega_n_rad_s", "'fast'", "number"]
    yield "boolean for a number", in_first_surface(r"^cl_per_rad = -0\.05", "cl_per_rad = true"), \
        ["surface[0].cl_per_rad", "True"]
    yield "nan", in_first_surface(r"^cm_per_rad = -0\.15", "cm_per_rad = nan"), ["surface[0].cm_per_rad", "nan"]
    yield "inf", TEXT.replace("span_m = 3.66", "span_m = inf"), ["geometry.span_m", "inf"]
    yield "min equal to max", in_first_surface(r"^min_deg = -30\.0", "min_deg = 30.0"), \
        ["surface[0].min_deg", "30.0", "max_deg"]
    yield "min above max", in_first_surface(r"^min_deg = -30\.0", "min_deg = 45.0"), \
        ["surface[0].min_deg", "45.0", "max_deg = 30.0"]
    yield "preferred outside limits", in_first_surface(r"^preferred_deg = 0\.0", "preferred_deg = 31.0"), \
        ["surface[0].preferred_deg", "31.0"]
    yield "zero rate limit", in_first_surface(r"^rate_max_deg_s = 60\.0", "rate_max_deg_s = 0"), \
        ["surface[0].rate_max_deg_s", "0", "> 0"]
    yield "negative mass", TEXT.replace("mass_kg = 1180.0", "mass_kg = -1180.0"), ["mass.mass_kg", "-1180.0"]
    yield "bad group", in_first_surface(r'^group = "wing"', 'group = "canard"'), \
        ["surface[0].group", "'canard'", "wing"]
    yield "empty name", in_first_surface(r'^name = "right_flap"', 'name = ""'), ["surface[0].name", "''"]
    yield "repeated names", in_first_surface(r'^name = "right_flap"', 'name = "left_flap"'), \
        ["names repeat", "left_flap"]
    extra = "".join(SURFACE_BLOCK.replace('name = "right_flap"', f'name = "extra_{i}"')
                    for i in range(MAX_SURFACES - 6 + 1))
    yield "too many surfaces", TEXT + "\n" + extra, [f"{MAX_SURFACES + 1} surfaces", f"at most {MAX_SURFACES}"]
    yield "no surfaces", TEXT[:FIRST_SURFACE], ["[[surface]]"]
    yield "missing section", TEXT.replace("[truth]", "[truth_model]"), ["truth"]
    yield "unknown section", TEXT + "\n[extras]\nx = 1\n", ["extras"]
    yield "inertia not positive definite", TEXT.replace("ixz_kg_m2 = 0.0", "ixz_kg_m2 = 5000.0"), \
        ["mass.ixz_kg_m2", "5000.0"]
    yield "unreadable TOML", TEXT.replace("[geometry]", "[geometry"), ["not valid TOML"]
    yield "duplicate key", TEXT.replace("span_m = 3.66", "span_m = 3.66\nspan_m = 4.0"), ["not valid TOML"]


MALFORMED = list(_malformed())


@pytest.mark.parametrize("text, fragments", [(t, f) for _, t, f in MALFORMED], ids=[i for i, _, _ in MALFORMED])
def test_malformed_file_raises_vehicle_file_error_naming_key_and_value(tmp_path, text, fragments):
    path = write(tmp_path, text)
    with pytest.raises(VehicleFileError) as err:
        load_vehicle(path)
    message = str(err.value)
    assert str(path) in message
    for fragment in fragments:
        assert fragment in message, (fragment, message)


def test_missing_file(tmp_path):
    path = tmp_path / "nowhere.toml"
    with pytest.raises(VehicleFileError, match="nowhere.toml"):
        load_vehicle(path)


def test_vehicle_file_error_is_a_value_error():
    assert issubclass(VehicleFileError, ValueError)


def test_file_that_is_not_utf8_gives_vehicle_file_error(tmp_path):
    path = tmp_path / "latin1.toml"
    path.write_bytes(TEXT.encode("utf-8").replace(b"X-40A-class", b"X-40A-cl\xe4ss"))  # a Latin-1 byte
    with pytest.raises(VehicleFileError, match="latin1.toml"):
        load_vehicle(path)


def test_path_that_is_a_directory_gives_vehicle_file_error(tmp_path):
    with pytest.raises(VehicleFileError, match=str(tmp_path)):
        load_vehicle(tmp_path)


def test_surface_entry_that_is_not_a_table_gives_vehicle_file_error(tmp_path):
    path = write(tmp_path, "surface = [1, 2]\n" + TEXT[:FIRST_SURFACE])  # a root key, before any [section]
    with pytest.raises(VehicleFileError, match="surface"):
        load_vehicle(path)
