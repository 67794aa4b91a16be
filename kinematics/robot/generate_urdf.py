"""Generate the teleop-rt robot URDF and its self-collision pair list.

Run ``python -m kinematics.robot.generate_urdf`` after editing the dimensions
below; the generated ``teleop_robot.urdf`` and ``collisions.json`` are
committed, and a test checks they match this script's output.

Dimensions of the torso, neck, head and ears are ours (a MOVO-like mobile
bimanual robot: arms mounted on the sides of the torso, pointing outwards).
The Kinova Gen3 7-DoF chain is the official ros2_kortex ``gen3_macro.xacro``
kinematics; its "continuous" joints are written as revolute +-2*pi, as the
external-cable variant does, because Placo needs nq == nv.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

PI = math.pi
HERE = Path(__file__).resolve().parent
URDF_PATH = HERE / "teleop_robot.urdf"
COLLISIONS_PATH = HERE / "collisions.json"

# Kinova Gen3 7-DoF, ros2_kortex gen3_macro.xacro (every axis is z).
# (name, parent, child, xyz, rpy, limit or None for "continuous", vel [rad/s], effort [Nm])
GEN3_JOINTS = (
    ("joint_1", "base_link", "shoulder_link", (0, 0, 0.15643), (PI, 0, 0), None, 1.3963, 39),
    ("joint_2", "shoulder_link", "half_arm_1_link", (0, 0.005375, -0.12838), (PI / 2, 0, 0), 2.24, 1.3963, 39),
    ("joint_3", "half_arm_1_link", "half_arm_2_link", (0, -0.21038, -0.006375), (-PI / 2, 0, 0), None, 1.3963, 39),
    ("joint_4", "half_arm_2_link", "forearm_link", (0, 0.006375, -0.21038), (PI / 2, 0, 0), 2.57, 1.3963, 39),
    ("joint_5", "forearm_link", "spherical_wrist_1_link", (0, -0.20843, -0.006375), (-PI / 2, 0, 0), None, 1.2218, 9),
    ("joint_6", "spherical_wrist_1_link", "spherical_wrist_2_link", (0, 0.00017505, -0.10593), (PI / 2, 0, 0), 2.09, 1.2218, 9),
    ("joint_7", "spherical_wrist_2_link", "bracelet_link", (0, -0.10593, -0.00017505), (-PI / 2, 0, 0), None, 1.2218, 9),
)
GEN3_EE_XYZ = (0, 0, -0.061525)
GEN3_EE_RPY = (PI, 0, 0)
CONTINUOUS_LIMIT = 2 * PI

# Collision cylinders of the Gen3 links, in each link's frame:
# (link, radius, length, axis of extension "-y" or "-z").
GEN3_COLLISION = (
    ("shoulder_link", 0.055, 0.128, "-z"),
    ("half_arm_1_link", 0.055, 0.210, "-y"),
    ("half_arm_2_link", 0.050, 0.210, "-z"),
    ("forearm_link", 0.050, 0.208, "-y"),
    ("spherical_wrist_1_link", 0.045, 0.106, "-z"),
    ("spherical_wrist_2_link", 0.045, 0.106, "-y"),
    ("bracelet_link", 0.045, 0.062, "-z"),
)

# Our body: metres.
PEDESTAL_HEIGHT = 0.80  # base column up to the torso joint
TORSO_SIZE = (0.24, 0.26, 0.46)  # box (x, y, z) above the torso joint
SHOULDER_Z = 0.38  # arm mount height above the torso joint
SHOULDER_Y = 0.13 + 0.01  # half torso width plus a spacer
NECK_Z = 0.48  # neck yaw joint above the torso joint
HEAD_SIZE = (0.16, 0.20, 0.16)
HEAD_CENTER = (0.02, 0.0, 0.10)  # in head_link
CAMERA_XYZ = (0.105, 0.0, 0.12)  # head camera in head_link
FACE_XYZ = (0.101, 0.0, 0.08)  # eye display plane in head_link
EAR_XYZ = (0.0, 0.105, 0.17)  # +-y in head_link


@dataclass(frozen=True)
class _Limit:
    lower: float
    upper: float
    velocity: float  # [rad/s]
    effort: float  # [Nm]


def _fmt(values: tuple[float, ...]) -> str:
    return " ".join(f"{v:.10g}" for v in values)


def _link(name: str, collisions: list[str] | None = None, mass: float = 0.5) -> str:
    body = "".join(collisions or [])
    # Inertia is only used by the MuJoCo stand-in; a small sphere-like one suffices.
    inertia = 0.4 * mass * 0.05**2
    return (
        f'  <link name="{name}">\n'
        f'    <inertial><origin xyz="0 0 0"/><mass value="{mass:.4g}"/>'
        f'<inertia ixx="{inertia:.4g}" iyy="{inertia:.4g}" izz="{inertia:.4g}" ixy="0" ixz="0" iyz="0"/></inertial>\n'
        f"{body}"
        f"  </link>\n"
    )


def _cylinder(radius: float, length: float, xyz: tuple[float, ...], rpy: tuple[float, ...]) -> str:
    geo = f'<cylinder radius="{radius:.4g}" length="{length:.4g}"/>'
    return _geometry(geo, xyz, rpy)


def _box(size: tuple[float, ...], xyz: tuple[float, ...]) -> str:
    return _geometry(f'<box size="{_fmt(size)}"/>', xyz, (0, 0, 0))


def _geometry(geo: str, xyz: tuple[float, ...], rpy: tuple[float, ...]) -> str:
    origin = f'<origin xyz="{_fmt(xyz)}" rpy="{_fmt(rpy)}"/>'
    return f"    <visual>{origin}<geometry>{geo}</geometry></visual>\n    <collision>{origin}<geometry>{geo}</geometry></collision>\n"


def _joint(
    name: str,
    parent: str,
    child: str,
    xyz: tuple[float, ...],
    rpy: tuple[float, ...],
    axis: tuple[float, ...] | None,
    limit: _Limit | None,
) -> str:
    kind = "fixed" if limit is None else "revolute"
    text = (
        f'  <joint name="{name}" type="{kind}">\n'
        f'    <parent link="{parent}"/><child link="{child}"/>\n'
        f'    <origin xyz="{_fmt(xyz)}" rpy="{_fmt(rpy)}"/>\n'
    )
    if limit is not None and axis is not None:
        text += (
            f'    <axis xyz="{_fmt(axis)}"/>\n'
            f'    <limit lower="{limit.lower:.10g}" upper="{limit.upper:.10g}" '
            f'velocity="{limit.velocity:.10g}" effort="{limit.effort:.10g}"/>\n'
        )
    return text + "  </joint>\n"


def _arm(side: str, sign: float) -> str:
    """One Gen3 arm mounted on the torso side; ``sign`` is +1 left, -1 right."""
    p = f"{side}_"
    text = _link(p + "base_link", [_cylinder(0.05, 0.156, (0, 0, 0.078), (0, 0, 0))], mass=1.7)
    # Mount: the arm base z axis points outwards (+y left, -y right).
    text += _joint(p + "arm_mount", "torso_link", p + "base_link", (0, sign * SHOULDER_Y, SHOULDER_Z), (-sign * PI / 2, 0, 0), None, None)
    geoms = {}
    for link, radius, length, direction in GEN3_COLLISION:
        if direction == "-z":
            geoms[link] = _cylinder(radius, length, (0, 0, -length / 2), (0, 0, 0))
        else:
            geoms[link] = _cylinder(radius, length, (0, -length / 2, 0), (PI / 2, 0, 0))
    for name, parent, child, xyz, rpy, lim, vel, effort in GEN3_JOINTS:
        bound = CONTINUOUS_LIMIT if lim is None else lim
        text += _link(p + child, [geoms[child]], mass=1.0)
        text += _joint(p + name, p + parent, p + child, xyz, rpy, (0, 0, 1), _Limit(-bound, bound, vel, effort))
    text += _link(p + "end_effector_link", mass=0.01)
    text += _joint(p + "end_effector", p + "bracelet_link", p + "end_effector_link", GEN3_EE_XYZ, GEN3_EE_RPY, None, None)
    return text


def _head() -> str:
    text = _link("neck_yaw_link", [_cylinder(0.04, 0.06, (0, 0, 0.03), (0, 0, 0))], mass=0.3)
    text += _joint("neck_yaw", "torso_link", "neck_yaw_link", (0, 0, NECK_Z), (0, 0, 0), (0, 0, 1), _Limit(-1.4, 1.4, 1.5, 10))
    text += _link("neck_pitch_link", mass=0.3)
    text += _joint("neck_pitch", "neck_yaw_link", "neck_pitch_link", (0, 0, 0.06), (0, 0, 0), (0, 1, 0), _Limit(-0.6, 0.6, 1.5, 10))
    text += _link("head_link", [_box(HEAD_SIZE, HEAD_CENTER)], mass=0.8)
    text += _joint("neck_roll", "neck_pitch_link", "head_link", (0, 0, 0), (0, 0, 0), (1, 0, 0), _Limit(-0.5, 0.5, 1.5, 10))
    text += _link("head_camera_link", mass=0.01)
    text += _joint("head_camera", "head_link", "head_camera_link", CAMERA_XYZ, (0, 0, 0), None, None)
    # ROS optical convention (z forward, x right, y down) for image consumers.
    text += _link("head_camera_optical_frame", mass=0.01)
    text += _joint("head_camera_optical", "head_camera_link", "head_camera_optical_frame", (0, 0, 0), (-PI / 2, 0, -PI / 2), None, None)
    text += _link("face_screen_link", mass=0.01)
    text += _joint("face_screen", "head_link", "face_screen_link", FACE_XYZ, (0, 0, 0), None, None)
    for side, sign in (("left", 1.0), ("right", -1.0)):
        ear = _box((0.02, 0.012, 0.09), (0, 0, 0.045))
        text += _link(f"{side}_ear_link", [ear], mass=0.05)
        text += _joint(
            f"{side}_ear",
            "head_link",
            f"{side}_ear_link",
            (EAR_XYZ[0], sign * EAR_XYZ[1], EAR_XYZ[2]),
            (0, 0, 0),
            (1, 0, 0),
            _Limit(-PI / 2, PI / 2, 4.0, 1),
        )
    return text


def build_urdf() -> str:
    """Return the robot URDF as text."""
    pedestal = _box((0.36, 0.36, PEDESTAL_HEIGHT), (0, 0, PEDESTAL_HEIGHT / 2))
    torso = _box(TORSO_SIZE, (0, 0, TORSO_SIZE[2] / 2))
    text = '<?xml version="1.0"?>\n<!-- Generated by kinematics/robot/generate_urdf.py; do not edit by hand. -->\n'
    text += '<robot name="teleop_rt_robot">\n'
    text += _link("base_link", [pedestal], mass=30.0)
    text += _link("torso_link", [torso], mass=8.0)
    text += _joint("torso_yaw", "base_link", "torso_link", (0, 0, PEDESTAL_HEIGHT), (0, 0, 0), (0, 0, 1), _Limit(-1.0, 1.0, 0.6, 100))
    text += _arm("left", 1.0)
    text += _arm("right", -1.0)
    text += _head()
    return text + "</robot>\n"


def build_collision_pairs() -> list[list[str]]:
    """Self-collision pairs: distal arm links against the body and the other arm."""
    distal = ("half_arm_2_link", "forearm_link", "spherical_wrist_1_link", "spherical_wrist_2_link", "bracelet_link")
    body = ("torso_link", "head_link", "base_link")
    pairs: list[list[str]] = []
    for side in ("left", "right"):
        for link in distal[1:]:
            for other in body:
                pairs.append([f"{side}_{link}", other])
    for a in distal:
        for b in distal:
            pairs.append([f"left_{a}", f"right_{b}"])
    return pairs


def main() -> None:
    """Write the URDF and collision pairs next to this file."""
    URDF_PATH.write_text(build_urdf())
    COLLISIONS_PATH.write_text(json.dumps(build_collision_pairs(), indent=1) + "\n")


if __name__ == "__main__":
    main()
