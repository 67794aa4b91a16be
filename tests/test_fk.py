"""Forward kinematics against the ros2_kortex Gen3 table, computed independently."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kinematics.description import RobotDescription
from kinematics.fk import ForwardKinematics
from kinematics.rotations import rpy_to_matrix

PI = math.pi
GEN3_CHAIN = [  # (xyz, rpy) of joint_1..joint_7 and the fixed end-effector joint
    ((0, 0, 0.15643), (PI, 0, 0)),
    ((0, 0.005375, -0.12838), (PI / 2, 0, 0)),
    ((0, -0.21038, -0.006375), (-PI / 2, 0, 0)),
    ((0, 0.006375, -0.21038), (PI / 2, 0, 0)),
    ((0, -0.20843, -0.006375), (-PI / 2, 0, 0)),
    ((0, 0.00017505, -0.10593), (PI / 2, 0, 0)),
    ((0, -0.10593, -0.00017505), (-PI / 2, 0, 0)),
    ((0, 0, -0.061525), (PI, 0, 0)),
]


def table_fk(q: np.ndarray) -> np.ndarray:
    """T_armbase_ee from the table alone: origin transform, then rotation about z."""
    T = np.eye(4)
    for k, (xyz, rpy) in enumerate(GEN3_CHAIN):
        A = np.eye(4)
        A[:3, :3] = rpy_to_matrix(*rpy)
        A[:3, 3] = xyz
        T = T @ A
        if k < 7:
            c, s = math.cos(q[k]), math.sin(q[k])
            Rz = np.eye(4)
            Rz[:2, :2] = [[c, -s], [s, c]]
            T = T @ Rz
    return T


def arm_fk(fk: ForwardKinematics, description: RobotDescription, side: str, q_arm: np.ndarray) -> np.ndarray:
    q = np.array(description.rest)
    q[description.group_indices(f"{side}_arm")] = q_arm
    fk.update(q)
    T_base_armbase = fk.transform(f"{side}_base_link")
    T_base_ee = fk.transform(getattr(description.frames, f"{side}_end_effector"))
    return np.linalg.inv(T_base_armbase) @ T_base_ee


@pytest.mark.parametrize("side", ["left", "right"])
def test_zero_configuration_matches_the_table(description: RobotDescription, side: str) -> None:
    fk = ForwardKinematics(description)
    T = arm_fk(fk, description, side, np.zeros(7))
    assert np.allclose(T[:3, 3], [0.0, -0.02485, 1.18738], atol=1e-5)


@pytest.mark.parametrize("side", ["left", "right"])
def test_random_configurations_match_an_independent_chain(description: RobotDescription, side: str) -> None:
    fk = ForwardKinematics(description)
    idx = description.group_indices(f"{side}_arm")
    rng = np.random.default_rng(3)
    for _ in range(50):
        q_arm = rng.uniform(description.lower[idx], description.upper[idx])
        assert np.allclose(arm_fk(fk, description, side, q_arm), table_fk(q_arm), atol=1e-9)


def test_head_camera_frames(description: RobotDescription) -> None:
    fk = ForwardKinematics(description)
    fk.update(description.rest)
    f = description.frames
    cam = fk.transform(f.head_camera)
    optical = fk.transform(f.head_camera_optical)
    assert np.allclose(cam[:3, 0], [1, 0, 0])  # REP-103 camera looks forward at rest
    assert np.allclose(optical[:3, 2], cam[:3, 0])  # optical z = camera forward
    assert np.allclose(optical[:3, 0], -cam[:3, 1])  # optical x = camera right
    assert np.allclose(optical[:3, 1], -cam[:3, 2])  # optical y = camera down
    q = np.array(description.rest)
    q[description.index("neck_yaw")] = 0.5
    fk.update(q)
    forward = fk.transform(f.head_camera)[:3, 0]
    assert np.allclose(forward, [math.cos(0.5), math.sin(0.5), 0])  # positive yaw looks left


def test_bad_joint_vectors_are_refused(description: RobotDescription) -> None:
    from kinematics.errors import InvalidTargetError

    fk = ForwardKinematics(description)
    with pytest.raises(InvalidTargetError):
        fk.update(np.zeros(3))
    with pytest.raises(InvalidTargetError):
        fk.update(np.full(description.n_joints, np.nan))
