"""Robot descriptions (`models/robot.py`): what comes from the URDF, what a robot file may
override, and clear errors for bad robot files and names."""

import tomllib
import xml.etree.ElementTree as ET

import pytest

from safecoop.models import robot as robots
from safecoop.models import scenario as scenarios
from safecoop.models.errors import InputError

A1_URDF = "robots/a1_description/urdf/a1.urdf"
GO2_URDF = "robots/go2_description/urdf/go2.urdf"


def test_the_a1_is_derived_from_its_urdf_alone():
    """Nothing in a1.toml but the URDF: the derived heights are the values the paper runs used."""
    a1 = robots.load("a1")
    assert (a1.start_height, a1.nominal_height, a1.fall_height) == (0.27, 0.26, 0.15)
    assert a1.torque_limits == (33.5,) * 12 and a1.foot_radius == 0.02 and a1.trunk == "trunk"


def test_go1_and_go2_limits_are_the_urdfs_per_joint():
    assert robots.load("go1").torque_limits[:3] == (23.7, 23.7, 35.55)
    go2 = robots.load("go2")
    assert go2.torque_limits[:3] == (23.7, 23.7, 45.43) and go2.trunk == "base"


def test_overrides_replace_derived_values(tmp_path):
    path = tmp_path / "tall.toml"
    path.write_text(f'urdf = "{A1_URDF}"\nstart_height = 0.3\nstanding_joints = {{ thigh = 0.8, calf = -1.6 }}\n')
    tall = robots.from_file(path)
    assert tall.name == "tall" and tall.start_height == 0.3 and tall.nominal_height == pytest.approx(0.29)
    assert tall.standing_joints == {"hip": 0.0, "thigh": 0.8, "calf": -1.6}


@pytest.mark.parametrize("text, field, message", [
    (f'urdf = "{A1_URDF}"\nfoot_radiu = 0.02\n', "foot_radiu", "unknown key"),
    ('foot_radius = 0.02\n', "urdf", "required"),
    (f'urdf = "{GO2_URDF}"\n', "foot_radius", "no (common) collision sphere"),
    (f'urdf = "{A1_URDF}"\nfoot_radius = -1\n', "foot_radius", "must be a number"),
    (f'urdf = "{A1_URDF}"\nrod_mount = [0, 0]\n', "rod_mount", "three numbers"),
    (f'urdf = "{A1_URDF}"\nstanding_joints = {{ knee = 1 }}\n', "standing_joints", "keys among"),
    (f'urdf = "{A1_URDF}"\nfall_height = 0.5\n', "nominal_height", "fall < nominal"),
    ('urdf = "robots/none/none.urdf"\n', "urdf", "no such file"),
    ('urdf = = 1\n', None, "not valid TOML"),
], ids=["unknown-key", "no-urdf", "mesh-feet", "negative-radius", "short-mount", "bad-joint", "heights",
        "missing-urdf", "bad-toml"])
def test_bad_robot_files_name_file_field_and_rule(tmp_path, text, field, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(Exception) as err:
        robots.from_file(path)
    assert message in str(err.value)
    if field is not None:
        assert isinstance(err.value, InputError) and err.value.field == field and str(path) in str(err.value)


def test_unknown_robot_names_list_the_known_ones():
    for name in ("spot", "../robots/a1", "A1"):
        with pytest.raises(InputError, match="a1, go1, go2"):
            robots.load(name)


def test_a_robot_name_must_be_a_c_identifier_and_a_broken_urdf_one_line(tmp_path):
    """The name becomes part of generated C symbols; a URDF missing a tag or a number is an
    InputError naming the robot file, not a traceback."""
    bad_name = tmp_path / "b2-w.toml"
    bad_name.write_text(f'urdf = "{A1_URDF}"\n')
    with pytest.raises(InputError, match="must match"):
        robots.from_file(bad_name)
    text = robots.load("a1").urdf.read_text().replace('effort="33.5"', 'effort="strong"', 1)
    (tmp_path / "broken.urdf").write_text(text)
    (tmp_path / "broken.toml").write_text('urdf = "broken.urdf"\n')
    with pytest.raises(InputError, match="malformed") as err:
        robots.from_file(tmp_path / "broken.toml")
    assert err.value.field == "urdf" and len(str(err.value).splitlines()) == 1


def test_clean_urdf_keeps_the_kinematics_and_makes_the_feet_spheres():
    go2 = robots.load("go2")
    root = ET.fromstring(robots.clean_urdf(go2))
    assert not root.findall(".//mesh") and not root.findall(".//visual")
    urdf = robots.Urdf(go2.urdf)
    for leg in robots.LEGS:
        foot = root.find(f"link[@name='{urdf.foot_link(leg)}']")
        assert float(foot.find("collision/geometry/sphere").get("radius")) == go2.foot_radius
    assert len(root.findall("joint")) == len(urdf.joints)


def test_rod_mounts_are_level_for_a_mixed_pair():
    a1, go2 = robots.load("a1"), robots.load("go2")
    mounts = robots.rod_mounts([a1, go2])
    assert a1.start_height + mounts[0][2] == pytest.approx(go2.start_height + mounts[1][2])
    assert a1.nominal_height + mounts[0][2] == pytest.approx(go2.nominal_height + mounts[1][2])
    assert mounts[1] == go2.rod_mount  # the taller robot keeps its post
    assert robots.rod_mounts([a1, a1]) == (a1.rod_mount, a1.rod_mount)


def test_scenario_agents_name_their_robot():
    text = scenarios.resolve("paper-4").read_text().replace("[[agents]]  # agent 2\n",
                                                            '[[agents]]  # agent 2\nrobot = "go2"\n')
    s = scenarios.parse(tomllib.loads(text), "mixed.toml")
    assert s.robots == ("a1", "go2")
    with pytest.raises(InputError, match=r"agents\[1\]\.robot: 'spot' is not allowed: one of a1, go1, go2"):
        scenarios.parse(tomllib.loads(text.replace('"go2"', '"spot"')), "mixed.toml")
