"""The robot description: URDF generation, the Gen3 table, groups and limits."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from kinematics.description import DEFAULT_DESCRIPTION_PATH, RobotDescription, load_description
from kinematics.errors import DescriptionError
from kinematics.robot import generate_urdf

PI = math.pi

# ros2_kortex gen3_macro.xacro: (xyz, rpy, limit or None = continuous, velocity)
GEN3_TABLE = {
    "joint_1": ((0, 0, 0.15643), (PI, 0, 0), None, 1.3963),
    "joint_2": ((0, 0.005375, -0.12838), (PI / 2, 0, 0), 2.24, 1.3963),
    "joint_3": ((0, -0.21038, -0.006375), (-PI / 2, 0, 0), None, 1.3963),
    "joint_4": ((0, 0.006375, -0.21038), (PI / 2, 0, 0), 2.57, 1.3963),
    "joint_5": ((0, -0.20843, -0.006375), (-PI / 2, 0, 0), None, 1.2218),
    "joint_6": ((0, 0.00017505, -0.10593), (PI / 2, 0, 0), 2.09, 1.2218),
    "joint_7": ((0, -0.10593, -0.00017505), (-PI / 2, 0, 0), None, 1.2218),
}


def test_committed_urdf_matches_generator() -> None:
    assert generate_urdf.URDF_PATH.read_text() == generate_urdf.build_urdf(), "run python -m kinematics.robot.generate_urdf"
    import json

    assert json.loads(generate_urdf.COLLISIONS_PATH.read_text()) == generate_urdf.build_collision_pairs()


@pytest.mark.parametrize("side", ["left", "right"])
def test_urdf_arm_is_the_official_gen3(side: str) -> None:
    root = ET.parse(generate_urdf.URDF_PATH).getroot()
    joints = {j.get("name"): j for j in root.iter("joint")}
    for name, (xyz, rpy, limit, velocity) in GEN3_TABLE.items():
        joint = joints[f"{side}_{name}"]
        assert joint.get("type") == "revolute"
        origin = joint.find("origin")
        assert np.allclose([float(v) for v in origin.get("xyz").split()], xyz, atol=1e-12)
        assert np.allclose([float(v) for v in origin.get("rpy").split()], rpy, atol=1e-9)
        assert [float(v) for v in joint.find("axis").get("xyz").split()] == [0, 0, 1]
        lim = joint.find("limit")
        bound = 2 * PI if limit is None else limit
        assert float(lim.get("lower")) == pytest.approx(-bound)
        assert float(lim.get("upper")) == pytest.approx(bound)
        assert float(lim.get("velocity")) == pytest.approx(velocity)
    ee = joints[f"{side}_end_effector"]
    assert ee.get("type") == "fixed"
    assert np.allclose([float(v) for v in ee.find("origin").get("xyz").split()], [0, 0, -0.061525])


def test_every_moving_link_has_collision_geometry() -> None:
    root = ET.parse(generate_urdf.URDF_PATH).getroot()
    collisions = {link.get("name") for link in root.iter("link") if link.find("collision") is not None}
    for link, _, _, _ in generate_urdf.GEN3_COLLISION:
        assert {f"left_{link}", f"right_{link}"} <= collisions
    assert {"torso_link", "head_link", "base_link", "left_ear_link", "right_ear_link"} <= collisions


def test_default_description(description: RobotDescription) -> None:
    d = description
    assert d.n_joints == 20
    assert {g: len(j) for g, j in d.groups.items()} == {"torso": 1, "left_arm": 7, "right_arm": 7, "neck": 3, "ears": 2}
    assert list(d.joint_names) == [j for group in d.groups.values() for j in group]
    assert np.all(d.lower < d.upper)
    for arr in (d.velocity, d.acceleration, d.jerk):
        assert np.all(arr > 0) and not arr.flags.writeable
    assert d.within_limits(d.rest)
    assert d.index("neck_yaw") == list(d.joint_names).index("neck_yaw")
    assert list(d.group_indices("ears")) == [d.index("left_ear"), d.index("right_ear")]
    assert d.velocity[d.index("left_joint_5")] == pytest.approx(1.2218)
    assert d.upper[d.index("right_joint_1")] == pytest.approx(2 * PI)
    with pytest.raises(DescriptionError):
        d.index("no_such_joint")
    with pytest.raises(DescriptionError):
        d.group_indices("tail")


def _write_variant(tmp_path: Path, replace: dict[str, str]) -> Path:
    text = DEFAULT_DESCRIPTION_PATH.read_text()
    text = text.replace('urdf = "teleop_robot.urdf"', f'urdf = "{generate_urdf.URDF_PATH}"')
    text = text.replace('collision_pairs = "collisions.json"', f'collision_pairs = "{generate_urdf.COLLISIONS_PATH}"')
    for old, new in replace.items():
        assert old in text, old
        text = text.replace(old, new)
    path = tmp_path / "robot.toml"
    path.write_text(text)
    return path


def test_a_lab_description_can_tighten_limits(tmp_path: Path) -> None:
    path = _write_variant(
        tmp_path,
        {"[limits.groups.ears]": "[limits.joints.neck_yaw]\nvelocity = 0.5\nlower = -0.8\nupper = 9.0\n\n[limits.groups.ears]"},
    )
    d = load_description(path)
    i = d.index("neck_yaw")
    assert d.velocity[i] == pytest.approx(0.5)
    assert d.lower[i] == pytest.approx(-0.8)
    assert d.upper[i] == pytest.approx(1.4)  # widening beyond the URDF is ignored


@pytest.mark.parametrize(
    "replace, message",
    [
        ({'ears = ["left_ear", "right_ear"]': 'ears = ["left_ear"]'}, "in no group"),
        ({'ears = ["left_ear", "right_ear"]': 'ears = ["left_ear", "right_ear", "tail"]'}, "tail"),
        ({'ears = ["left_ear", "right_ear"]': 'ears = ["left_ear", "right_ear", "neck_yaw"]'}, "two groups"),
        ({'neck = ["neck_yaw", "neck_pitch", "neck_roll"]': 'head = ["neck_yaw", "neck_pitch", "neck_roll"]'}, "missing joint groups"),
        ({'head = "head_link"': 'head = "no_head"'}, "no_head"),
        ({"acceleration = 30.0": "acceleration = -1.0"}, "must be > 0"),
        ({"jerk = 300.0": ""}, "acceleration and jerk"),
        ({"left_joint_2 = -1.507": "left_joint_2 = -3.0"}, "outside"),
        ({"[robot]": "[robot]\n[robot.x]\n= broken"}, "invalid TOML"),
    ],
)
def test_bad_descriptions_are_refused(tmp_path: Path, replace: dict[str, str], message: str) -> None:
    with pytest.raises(DescriptionError, match=message):
        load_description(_write_variant(tmp_path, replace))


def test_missing_files_are_refused(tmp_path: Path) -> None:
    with pytest.raises(DescriptionError, match="not found"):
        load_description(tmp_path / "nope.toml")
    path = _write_variant(tmp_path, {})
    path.write_text(path.read_text().replace(str(generate_urdf.URDF_PATH), str(tmp_path / "missing.urdf")))
    with pytest.raises(DescriptionError, match="URDF not found"):
        load_description(path)
