"""The model file's issue-12 sections: handedness, rigid ends, [twist], [range]; the rig's
[geometry] handedness and rigid_end_mm. Old files load unchanged; bad values are one line."""

from __future__ import annotations

import numpy as np
import pytest

from hsa_cli.errors import ConfigError
from hsa_cli.kinematics import TwistLaw
from hsa_cli.model import DEFAULT_HANDEDNESS, Model, Twist, builtin_text, load_model, load_rig

from .test_model import set_key, write

OLD_MODEL = """\
[geometry]
hsa_spacing_mm = 43.68

[coupling]
beta0_mm_per_deg = [[0.1, 0, 0, 0], [0, 0.1, 0, 0], [0, 0, 0.1, 0], [0, 0, 0, 0.1]]
beta1_mm = [120.0, 121.0, 122.0, 123.0]

[provenance]
structure = "full"
"""


def full_model() -> Model:
    return Model(
        43.68,
        np.arange(16.0).reshape(4, 4) / 100,
        np.array([120.0, 121, 122, 123]),
        {"provenance": {"n_states": 7}},
        rigid_end_mm=6.5,
        handedness=(-1.0, 1.0, -1.0, 1.0),
        structure="symmetric",
        twist=Twist(0.05, -1.5, 360.0, (0.1, -0.2, 0.3, -0.4), (1.0, 2.0, 3.0, 4.0)),
        theta_min_deg=np.array([0.0, 1.0, 2.0, 3.0]),
        theta_max_deg=np.array([170.0, 175.0, 180.0, 180.0]),
        tau_min_deg=-300.0,
        tau_max_deg=310.0,
    )


def test_an_old_model_file_loads_unchanged(tmp_path):
    m = load_model(write(tmp_path, OLD_MODEL))
    assert m.rigid_end_mm == 0.0 and m.handedness == DEFAULT_HANDEDNESS
    assert m.twist is None and not m.has_twist and not m.has_range
    assert m.theta_min_deg is None and m.tau_min_deg is None
    assert m.structure == "full"  # from [provenance] when [coupling] does not say
    assert m.law() == TwistLaw()  # all zeros: the paper's model exactly
    assert np.array_equal(m.beta1_mm, [120.0, 121.0, 122.0, 123.0])
    assert set(m.extra) == {"provenance"}
    # the built-in default is such a file too
    assert load_model().law() == TwistLaw() and not load_model().has_twist


def test_round_trip_of_every_section(tmp_path):
    m = full_model()
    p = write(tmp_path, m.to_toml("fitted"))
    back = load_model(p)
    for name in (
        "hsa_spacing_mm",
        "rigid_end_mm",
        "handedness",
        "structure",
        "twist",
        "tau_min_deg",
        "tau_max_deg",
    ):
        assert getattr(back, name) == getattr(m, name), name
    for name in ("beta0_mm_per_deg", "beta1_mm", "theta_min_deg", "theta_max_deg"):
        assert np.array_equal(getattr(back, name), getattr(m, name)), name
    assert back.extra == {"provenance": {"n_states": 7}}
    law = back.law()
    assert law == TwistLaw(
        0.05, -1.5, (0.1, -0.2, 0.3, -0.4), (1.0, 2.0, 3.0, 4.0), 360.0, 6.5, (-1.0, 1.0, -1.0, 1.0)
    )
    text = p.read_text()
    assert 'handedness = ["left", "right", "left", "right"]' in text
    assert "[twist]" in text and "[range]" in text and 'structure = "symmetric"' in text
    # and a second trip is the same text
    assert (
        load_model(write(tmp_path, back.to_toml("fitted"), "again.toml")).to_toml("fitted") == text
    )


def test_range_without_tau_defaults_to_the_box():
    text = (
        OLD_MODEL + "\n[range]\ntheta_min_deg = [0, 0, 0, 0]\ntheta_max_deg = [180, 90, 180, 90]\n"
    )
    m = Model.from_dict(__import__("tomllib").loads(text), "m.toml")
    # tau = A - B + C - D: from -(90 + 90) to 180 + 180
    assert (m.tau_min_deg, m.tau_max_deg) == (-180.0, 360.0)


def test_a_twist_section_with_defaults():
    m = Model.from_dict(__import__("tomllib").loads(OLD_MODEL + "\n[twist]\n"), "m.toml")
    assert m.has_twist and m.twist == Twist()


BAD_MODEL = [
    ("geometry", "handedness", '["right", "left", "right"]', "expected 4 strings"),
    (
        "geometry",
        "handedness",
        '["right", "left", "up", "left"]',
        'has \'up\' for HSA C, expected 4 strings "right" or "left"',
    ),
    ("geometry", "handedness", '"right"', "expected 4 strings"),
    ("geometry", "handedness", "[1, -1, 1, -1]", "has 1 for HSA A"),
    ("geometry", "rigid_end_mm", "-1", "expected 0..50 mm"),
    ("geometry", "rigid_end_mm", "51", "expected 0..50 mm"),
    ("geometry", "rigid_end_mm", "nan", "expected a finite number"),
    ("geometry", "rigid_end_mm", '"5"', "expected a number"),
    ("twist", "yaw_deg_per_deg", "11", "expected -10..10 deg/deg"),
    ("twist", "yaw0_deg", "inf", "expected a finite number"),
    ("twist", "yaw0_deg", "181", "expected -180..180 deg"),
    ("twist", "tau_scale_deg", "0", "expected 1..1440 deg"),
    ("twist", "length_e_mm", "[0, 0, 0]", "expected 4 numbers"),
    ("twist", "length_c_mm", "[0, 0, 0, 101]", "expected every element -100..100 mm"),
    ("range", "theta_min_deg", "[0, 0, -1, 0]", "expected every element 0..360 deg"),
    ("range", "theta_max_deg", "[180, 180, 180, true]", "contains True"),
    ("range", "tau_min_deg", "-2000", "expected -1440..1440 deg"),
    ("coupling", "structure", "3", "expected a string"),
    ("creep", "tau_s", "-0.1", "expected 0..60 s"),
    ("creep", "tau_s", "61", "expected 0..60 s"),
    ("creep", "tau_s", "nan", "expected a finite number"),
    ("creep", "tau_s", '"0.3"', "expected a number"),
]


@pytest.mark.parametrize("section,key,literal,message", BAD_MODEL)
def test_bad_new_model_values_are_one_line(tmp_path, section, key, literal, message):
    text = (
        OLD_MODEL
        + ("\n[twist]\n" if section == "twist" else "")
        + ("\n[creep]\ntau_s = 0.3\n" if section == "creep" else "")
        + (
            "\n[range]\ntheta_min_deg = [0, 0, 0, 0]\ntheta_max_deg = [180, 180, 180, 180]\n"
            if section == "range"
            else ""
        )
    )
    p = write(tmp_path, set_key(text, section, key, literal), "model.toml")
    with pytest.raises(ConfigError) as exc:
        load_model(p)
    msg = str(exc.value)
    assert msg.startswith(f"{p}: ") and "\n" not in msg and message in msg, msg
    assert f"'{section}.{key}'" in msg, msg


def test_range_max_below_min_and_sections_that_are_not_tables(tmp_path):
    text = (
        OLD_MODEL + "\n[range]\ntheta_min_deg = [0, 50, 0, 0]\ntheta_max_deg = [180, 40, "
        "180, 180]\n"
    )
    with pytest.raises(ConfigError, match=r"theta_max_deg\[1\] \(40\) is below .* HSA B"):
        load_model(write(tmp_path, text))
    text = (
        OLD_MODEL + "\n[range]\ntheta_min_deg = [0, 0, 0, 0]\ntheta_max_deg = [180, 180, "
        "180, 180]\ntau_min_deg = 10\ntau_max_deg = 5\n"
    )
    with pytest.raises(ConfigError, match="tau_max_deg .5. is below"):
        load_model(write(tmp_path, text))
    with pytest.raises(ConfigError, match="key 'twist' = 3, expected a table"):
        load_model(write(tmp_path, "twist = 3\n" + OLD_MODEL))
    with pytest.raises(ConfigError, match="key 'range' = 'x', expected a table"):
        load_model(write(tmp_path, 'range = "x"\n' + OLD_MODEL))
    with pytest.raises(ConfigError, match="key 'creep' = 0.3, expected a table"):
        load_model(write(tmp_path, "creep = 0.3\n" + OLD_MODEL))
    with pytest.raises(ConfigError, match="missing key 'creep.tau_s'"):
        load_model(write(tmp_path, OLD_MODEL + "\n[creep]\n"))


def test_creep_section_round_trip_and_absent_means_none(tmp_path):
    """[creep] tau_s: absent = no creep (today's behaviour); 0 = a file that says none;
    a time constant round-trips exactly and is not kept among the report sections."""
    m = load_model(write(tmp_path, OLD_MODEL))
    assert m.creep_tau_s is None and not m.has_creep and "[creep]" not in m.to_toml()
    m = load_model(write(tmp_path, OLD_MODEL + "\n[creep]\ntau_s = 0\n", "zero.toml"))
    assert m.creep_tau_s == 0.0 and not m.has_creep
    assert "[creep]\ntau_s = 0.0" in m.to_toml()
    m = full_model().replace(creep_tau_s=0.2999)
    back = load_model(write(tmp_path, m.to_toml("fitted"), "creep.toml"))
    assert back.creep_tau_s == 0.2999 and back.has_creep
    assert "creep" not in back.extra and back.extra == {"provenance": {"n_states": 7}}


def test_rig_geometry_handedness_and_rigid_end(tmp_path):
    rig = load_rig()
    assert rig.handedness == DEFAULT_HANDEDNESS and rig.rigid_end_mm == 0.0
    assert rig.uncoupled_model().handedness == DEFAULT_HANDEDNESS
    good = builtin_text("rig.toml")
    text = set_key(
        set_key(good, "geometry", "handedness", '["left", "right", "left", "right"]'),
        "geometry",
        "rigid_end_mm",
        "7.5",
    )
    rig = load_rig(write(tmp_path, text, "rig.toml"))
    assert rig.handedness == (-1.0, 1.0, -1.0, 1.0) and rig.rigid_end_mm == 7.5
    assert rig.uncoupled_model().handedness == (-1.0, 1.0, -1.0, 1.0)
    for key, literal, message in [
        ("handedness", '["right", "left", "right", "sideways"]', "for HSA D"),
        ("handedness", '["right", "left"]', "expected 4 strings"),
        ("rigid_end_mm", "60", "expected 0..50 mm"),
        ("rigid_end_mm", "-0.5", "expected 0..50 mm"),
        ("rigid_end_mm", "true", "expected a number"),
    ]:
        p = write(tmp_path, set_key(good, "geometry", key, literal), "rig.toml")
        with pytest.raises(ConfigError) as exc:
            load_rig(p)
        msg = str(exc.value)
        assert msg.startswith(f"{p}: ") and "\n" not in msg and message in msg, msg
        assert f"'geometry.{key}'" in msg, msg


def test_law_refuses_twist_terms_that_are_not_four_numbers():
    # mypy --check-untyped-defs: law() built its 4-tuples with tuple(generator); a Twist made
    # in code with one term would broadcast it over all four HSAs, none would vanish
    one = full_model().replace(twist=Twist(length_e_mm=(0.5,)))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="expected 4 numbers"):
        one.law()
    assert full_model().law().e_mm == (0.1, -0.2, 0.3, -0.4)
