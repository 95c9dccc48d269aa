import math
import tomllib

import pytest

from failsafe.model.airframe import Airframe, load_airframe
from failsafe.model.specs import ConfigError, from_dict

from .conftest import FAILSAFE_DATA

PAPER = FAILSAFE_DATA / "airframes" / "paper.toml"


def paper_dict():
    with PAPER.open("rb") as fh:
        return tomllib.load(fh)


def test_paper_airframe_values(paper_airframe):
    af = paper_airframe
    assert af.mass_kg == 1.2
    assert af.inertia_diag_kg_m2 == (3.4e-3, 3.4e-3, 4.7e-3)
    assert math.isclose(af.hover_motor_speed_birotor_rad_s, 571.8, abs_tol=0.05)
    assert math.isclose(af.hover_motor_speed_birotor_rad_s * 60 / (2 * math.pi), 5461, abs_tol=1)


@pytest.mark.parametrize(
    "motor, opposite, plus, minus, beta_deg",
    [(1, 3, 4, 2, 90.0), (2, 4, 3, 1, 0.0), (3, 1, 4, 2, 90.0), (4, 2, 3, 1, 0.0)],
)
def test_plus_frame_pairs(paper_airframe, motor, opposite, plus, minus, beta_deg):
    b = paper_airframe.birotor(motor)
    assert paper_airframe.opposite(motor) == opposite
    assert (b.plus_motor, b.minus_motor) == (plus, minus)
    assert math.isclose(math.degrees(b.arm_angle_rad), beta_deg)


@pytest.mark.parametrize("motor, opposite", [(1, 2), (2, 1), (3, 4), (4, 3)])
def test_x_frame_pairs(paper_x_airframe, motor, opposite):
    assert paper_x_airframe.opposite(motor) == opposite


def test_every_value_has_unit_and_source_comment():
    for path in (FAILSAFE_DATA / "airframes").glob("*.toml"):
        for line in path.read_text().splitlines():
            code = line.split("#")[0].strip()
            if "=" in code and not code.startswith("name"):
                assert "#" in line, f"{path.name}: value without a unit/source comment: {line!r}"


def test_unknown_key_named():
    d = paper_dict()
    d["mass_lb"] = 2.6
    with pytest.raises(ConfigError, match=r"mass_lb = 2.6 is an unknown key"):
        from_dict(Airframe, d, "paper.toml")


def test_missing_key_named():
    d = paper_dict()
    del d["rotor_inertia_kg_m2"]
    with pytest.raises(ConfigError, match=r"rotor_inertia_kg_m2 = None is missing"):
        from_dict(Airframe, d, "paper.toml")


@pytest.mark.parametrize(
    "key, value, match",
    [
        ("mass_kg", -1.2, r"mass_kg = -1.2 is out of range \(allowed: > 0.0 and <= 100.0, in kg\)"),
        ("motor_speed_max_rad_s", 0.0, r"motor_speed_max_rad_s = 0.0 is out of range"),
        ("inertia_diag_kg_m2", [3.4e-3, 3.4e-3], r"inertia_diag_kg_m2 = \[0.0034, 0.0034\] has 2 elements"),
        ("inertia_diag_kg_m2", [3.4e-3, -1.0, 4.7e-3], r"inertia_diag_kg_m2\[1\] = -1.0 is out of range"),
        ("gravity_m_s2", "9.81", r"gravity_m_s2 = '9.81' is not a number"),
    ],
)
def test_bad_values_named(key, value, match):
    d = paper_dict()
    d[key] = value
    with pytest.raises(ConfigError, match=match):
        from_dict(Airframe, d, "paper.toml")


def test_bad_motor_fields_named():
    d = paper_dict()
    d["motors"][1]["spin"] = "clockwise"
    with pytest.raises(
        ConfigError, match=r"motors\[1\].spin = 'clockwise' is not an allowed choice \(allowed: one of 'cw', 'ccw'\)"
    ):
        from_dict(Airframe, d, "paper.toml")
    d = paper_dict()
    d["motors"][0]["angle_deg"] = 170.0
    with pytest.raises(ConfigError, match=r"motors\[0\].angle_deg = 170.0 has no opposite motor"):
        from_dict(Airframe, d, "paper.toml")
    d = paper_dict()
    d["motors"][0]["spin"] = "cw"
    with pytest.raises(ConfigError, match=r"motors\[0\].spin = 'cw' differs from its opposite motor"):
        from_dict(Airframe, d, "paper.toml")
    d = paper_dict()
    d["motors"][3]["number"] = 1
    with pytest.raises(ConfigError, match=r"motors = \[1, 1, 2, 3\] is not a set of four motors"):
        from_dict(Airframe, d, "paper.toml")


def test_missing_file_and_bad_toml(tmp_path):
    with pytest.raises(ConfigError, match=r"does not exist"):
        load_airframe(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("mass_kg = = 1\n")
    with pytest.raises(ConfigError, match=r"is not valid TOML"):
        load_airframe(bad)


def test_frozen(paper_airframe):
    with pytest.raises(AttributeError):
        paper_airframe.mass_kg = 2.0


def test_motor_out_of_range(paper_airframe):
    with pytest.raises(ValueError, match=r"motor number 5 is out of range \(allowed: 1..4\)"):
        paper_airframe.birotor(5)
