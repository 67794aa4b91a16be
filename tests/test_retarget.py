"""Retargeting: head orientation only, head-relative hands scaled by 1.5, clutch, re-anchoring."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kinematics.description import RobotDescription
from kinematics.fk import ForwardKinematics
from kinematics.rotations import axis_angle_to_quaternion, quaternion_angle, quaternion_multiply, quaternion_to_matrix
from kinematics.targets import Pose
from teleop_rt.operator.sample import ControllerInput, OperatorSample, TrackedPose
from teleop_rt.retarget import Retargeter

HEAD_P = np.array([0.0, 0.0, 1.6])  # operator head in tracking space [m]
IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])


def sample(head_q=IDENTITY, head_p=HEAD_P, left=None, right=None, grip=(0.0, 0.0), tracked=(True, True), t=0) -> OperatorSample:
    def controller(p, g, tr):
        return None if p is None else ControllerInput(TrackedPose(np.asarray(p, float), IDENTITY, tracked=tr), grip=g)

    return OperatorSample(
        receive_ns=t,
        protocol="v1",
        seq=t,
        sent_ns=None,
        head=TrackedPose(np.asarray(head_p, float), np.asarray(head_q, float)),
        left=controller(left, grip[0], tracked[0]),
        right=controller(right, grip[1], tracked[1]),
        face={},
    )


@pytest.fixture()
def rt(description: RobotDescription) -> Retargeter:
    return Retargeter(description)


def camera_anchor(description: RobotDescription) -> np.ndarray:
    fk = ForwardKinematics(description)
    return fk.frame_transform(description.rest, description.frames.head_camera)[:3, 3]


def test_head_orientation_only_relative_to_neutral(rt: Retargeter) -> None:
    neutral = axis_angle_to_quaternion([0, 0, 1], 0.8)  # operator faces somewhere in the room
    rt.recentre(sample(head_q=neutral))
    turn = quaternion_multiply(neutral, axis_angle_to_quaternion([0, 0, 1], 0.3))
    out = rt.retarget(sample(head_q=turn, head_p=HEAD_P + [1.0, 2.0, 0.3]))  # translation is ignored
    assert quaternion_angle(out.targets.head_orientation, axis_angle_to_quaternion([0, 0, 1], 0.3)) < 1e-9


def test_hands_are_head_relative_and_scaled(description: RobotDescription, rt: Retargeter) -> None:
    anchor = camera_anchor(description)
    rt.recentre(sample())
    out = rt.retarget(sample(right=HEAD_P + [0.30, -0.20, -0.40], left=HEAD_P + [0.2, 0.2, -0.3]))
    right = out.targets.right_hand
    assert right is not None and out.targets.left_hand is not None
    assert np.allclose(right.position, anchor + 1.5 * np.array([0.30, -0.20, -0.40]))
    # Moving the controller 10 cm moves the target 15 cm; moving head and hands together moves nothing.
    moved = rt.retarget(sample(right=HEAD_P + [0.40, -0.20, -0.40], left=HEAD_P + [0.2, 0.2, -0.3]))
    assert moved.targets.right_hand is not None
    assert np.allclose(moved.targets.right_hand.position - right.position, [0.15, 0, 0])
    shift = np.array([0.5, -0.3, 0.0])
    together = rt.retarget(sample(head_p=HEAD_P + shift, right=HEAD_P + shift + [0.30, -0.20, -0.40]))
    assert together.targets.right_hand is not None
    assert np.allclose(together.targets.right_hand.position, right.position)


def test_room_heading_is_calibrated_away(description: RobotDescription, rt: Retargeter) -> None:
    yaw = axis_angle_to_quaternion([0, 0, 1], math.pi / 2)  # operator faces +y of the room
    rt.recentre(sample(head_q=yaw))
    out = rt.retarget(sample(head_q=yaw, right=HEAD_P + [0.0, 0.3, -0.4]))  # 0.3 m in front of them
    assert out.targets.right_hand is not None
    assert np.allclose(out.targets.right_hand.position, camera_anchor(description) + 1.5 * np.array([0.3, 0.0, -0.4]))


def test_controller_orientation_is_matched(description: RobotDescription, rt: Retargeter) -> None:
    fk = ForwardKinematics(description)
    R_rest = fk.frame_transform(description.rest, description.frames.left_end_effector)[:3, :3]
    rt.recentre(sample())
    roll = axis_angle_to_quaternion([1, 0, 0], 0.5)
    s = sample(left=HEAD_P + [0.3, 0.2, -0.4])
    s = OperatorSample(**{**s.__dict__, "left": ControllerInput(TrackedPose(s.left.pose.position, roll))})
    out = rt.retarget(s)
    assert out.targets.left_hand is not None
    assert np.allclose(quaternion_to_matrix(out.targets.left_hand.orientation), quaternion_to_matrix(roll) @ R_rest, atol=1e-9)


def test_clutch_freezes_the_arm_and_release_continues_without_a_jump(rt: Retargeter) -> None:
    rt.recentre(sample())
    p0 = HEAD_P + [0.3, -0.2, -0.4]
    before = rt.retarget(sample(right=p0)).targets.right_hand
    held = rt.retarget(sample(right=p0 + [0.0, 0.0, 0.2], grip=(0.0, 1.0)))  # re-position the hand
    assert held.clutched == (False, True)
    assert held.targets.right_hand is before  # frozen
    released = rt.retarget(sample(right=p0 + [0.0, 0.0, 0.2]))
    assert released.targets.right_hand is not None and before is not None
    assert np.allclose(released.targets.right_hand.position, before.position)  # no jump
    after = rt.retarget(sample(right=p0 + [0.1, 0.0, 0.2]))
    assert after.targets.right_hand is not None
    assert np.allclose(after.targets.right_hand.position - before.position, [0.15, 0, 0])  # relative again


def test_lost_tracking_freezes_like_the_clutch(rt: Retargeter) -> None:
    rt.recentre(sample())
    p0 = HEAD_P + [0.3, 0.2, -0.4]
    before = rt.retarget(sample(left=p0)).targets.left_hand
    lost = rt.retarget(sample(left=p0 + [1.0, 0, 0], tracked=(False, True)))
    assert lost.clutched[0] and lost.targets.left_hand is before


def test_anchor_hands_maps_the_sample_onto_given_poses(rt: Retargeter) -> None:
    s = sample(left=HEAD_P + [0.3, 0.2, -0.4], right=HEAD_P + [0.3, -0.2, -0.4])
    poses = {"left": Pose.make([0.4, 0.3, 1.0]), "right": Pose.make([0.5, -0.3, 0.9], axis_angle_to_quaternion([0, 1, 0], 0.2))}
    rt.anchor_hands(s, poses)
    out = rt.retarget(s)
    for side in ("left", "right"):
        got = getattr(out.targets, f"{side}_hand")
        assert np.allclose(got.position, poses[side].position)
        assert quaternion_angle(got.orientation, poses[side].orientation) < 1e-9
