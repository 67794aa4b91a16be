"""The retargeting on Python floats gives what its numpy version gave (a copy of that version is kept here to compare with).

Random operator streams: head turns past the neck's range both ways (the unwrapped heading), clutching, lost
tracking, missing controllers, re-centring and re-anchoring, the face and the gaze.
"""

# ruff: noqa: D102, D107

from __future__ import annotations

import math

import numpy as np
import pytest

from kinematics.description import RobotDescription
from kinematics.fk import ForwardKinematics
from kinematics.rotations import axis_angle_to_quaternion, matrix_to_quaternion, quaternion_multiply, quaternion_to_matrix
from kinematics.targets import BodyTargets, Pose
from teleop_rt.face import gaze_angles, map_face
from teleop_rt.operator.sample import BLEND_SHAPES, ControllerInput, OperatorSample, TrackedPose
from teleop_rt.retarget import SIDES, HeadReach, RetargetConfig, Retargeter, RetargetResult, _head_yaw_range

FloatArray = np.ndarray


def _zyx(R):  # type: ignore[no-untyped-def]
    yaw = math.atan2(R[1, 0], R[0, 0])
    pitch = math.atan2(-R[2, 0], math.hypot(R[2, 1], R[2, 2]))
    roll = math.atan2(R[2, 1], R[2, 2])
    return yaw, pitch, roll


def _rot_z(a):  # type: ignore[no-untyped-def]
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _yaw_only(R):  # type: ignore[no-untyped-def]
    yaw = float(np.arctan2(R[1, 0], R[0, 0]))
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class NumpyRetargeter:
    """teleop_rt.retarget.Retargeter as it was at main 988170b: rotations as (3, 3) numpy arrays."""

    def __init__(self, description: RobotDescription, config: RetargetConfig | None = None) -> None:
        """Args:
        description: the robot (its rest pose gives the head anchor and the gripper axes).
        config: mapping settings.
        """
        self.description = description
        self.config = config or RetargetConfig()
        fk = ForwardKinematics(description)
        fk.update(description.rest)
        f = description.frames
        T_cam = fk.transform(f.head_camera)
        self._anchor = T_cam[:3, 3].copy()  # the robot's "eyes" stand for the operator's
        self._R_head_rest = fk.transform(f.head)[:3, :3]
        # A controller at identity (pointing forward, level) maps to each gripper's rest orientation.
        self._R_ctrl_to_ee = {side: fk.transform(getattr(f, f"{side}_end_effector"))[:3, :3] for side in SIDES}
        self._R_neutral_yaw = np.eye(3)  # heading of the neutral head pose: where "forward" is
        self._calibrated = False
        self._offset_p = {side: np.zeros(3) for side in SIDES}  # [m] clutch re-anchoring
        self._offset_R = {side: np.eye(3) for side in SIDES}
        self._held: dict[str, Pose | None] = {side: None for side in SIDES}
        self._last: dict[str, Pose | None] = {side: None for side in SIDES}
        self._last_head = matrix_to_quaternion(self._R_head_rest)
        self._yaw_range = self.config.head_yaw_range or _head_yaw_range(description, self.config.head_yaw_margin_rad)
        self._yaw_raw: float | None = None  # previous wrapped heading, to unwrap the next
        self._yaw_unwrapped = 0.0
        self.reach = HeadReach(0.0, 0.0, self._yaw_range, None)

    @property
    def calibrated(self) -> bool:
        """True once a neutral head pose has been taken."""
        return self._calibrated

    def recentre(self, sample: OperatorSample) -> None:
        """Take the operator's current heading as neutral; hands map absolutely again.

        Only the heading: the headset's tracking space is gravity-aligned, so
        pitch and roll are already absolute. An operator who calibrates while
        looking down at the table keeps the robot looking down at it.
        """
        self._R_neutral_yaw = _yaw_only(quaternion_to_matrix(sample.head.orientation))
        self._calibrated = True
        self._yaw_raw = None  # forward is here now: the turn count starts again
        self._yaw_unwrapped = 0.0
        self.reach = HeadReach(0.0, 0.0, self._yaw_range, None)
        for side in SIDES:
            self._offset_p[side] = np.zeros(3)
            self._offset_R[side] = np.eye(3)
            self._held[side] = None

    def anchor_hands(self, sample: OperatorSample, poses: dict[str, Pose]) -> None:
        """Re-anchor so ``sample`` maps exactly onto ``poses`` (e.g. where the robot's hands are).

        Used when the loop re-engages after a hold: the arms continue from where
        they are instead of jumping to the operator's absolute hand positions.
        """
        if not self._calibrated:
            self.recentre(sample)
        for side in SIDES:
            controller: ControllerInput | None = getattr(sample, side)
            if controller is None or side not in poses:
                continue
            p, R = self._map_hand(side, controller, sample.head.position, with_offset=False)
            self._offset_p[side] = poses[side].position - p
            self._offset_R[side] = quaternion_to_matrix(poses[side].orientation) @ R.T
            self._held[side] = None

    def retarget(self, sample: OperatorSample) -> RetargetResult:
        """Targets for one sample.

        Raises:
            InvalidTargetError: the mapped targets are out of range (a corrupt
                but schema-valid sample); the caller keeps its last targets.
        """
        if not self._calibrated:
            self.recentre(sample)
        if sample.head.tracked:
            R_head = self._within_reach(self._R_neutral_yaw.T @ quaternion_to_matrix(sample.head.orientation))
            head_q = matrix_to_quaternion(self._R_head_rest @ R_head)
            self._last_head = head_q
        else:
            head_q = self._last_head  # lost head tracking: keep looking where we looked
        hands: dict[str, Pose | None] = {}
        clutched = []
        for side in SIDES:
            pose, frozen = self._hand_target(side, getattr(sample, side), sample.head.position)
            hands[side] = pose
            clutched.append(frozen)
        gaze = None if sample.gaze is None else gaze_angles(sample.gaze, sample.head.orientation)
        face = map_face(sample.face, gaze, self.config.face)
        targets = BodyTargets(
            head_orientation=head_q,
            left_hand=hands["left"],
            right_hand=hands["right"],
            ears=face.ears,
            left_eye=face.left_eye,
            right_eye=face.right_eye,
            stamp_ns=sample.receive_ns,
        )
        return RetargetResult(
            targets=targets, clutched=(clutched[0], clutched[1]), clamped_blend_shapes=face.clamped, head_beyond=self.reach.beyond
        )

    def _within_reach(self, R_head: FloatArray) -> FloatArray:
        """R_head (relative to neutral) with its heading unwrapped and clamped to the neck's yaw range."""
        yaw, pitch, roll = _zyx(R_head)
        if self._yaw_raw is None:
            self._yaw_unwrapped = yaw
        else:
            step = (yaw - self._yaw_raw + math.pi) % (2 * math.pi) - math.pi  # the short way from the previous heading
            self._yaw_unwrapped += step
        self._yaw_raw = yaw
        lo, hi = self._yaw_range
        held = min(max(self._yaw_unwrapped, lo), hi)
        beyond = "left" if self._yaw_unwrapped > hi else "right" if self._yaw_unwrapped < lo else None
        self.reach = HeadReach(self._yaw_unwrapped, held, self._yaw_range, beyond)
        if beyond is None:
            return R_head
        # Same pitch and roll, the heading held at the limit: R = Rz(held) Ry(pitch) Rx(roll) = Rz(held - yaw) R_head.
        return _rot_z(held - yaw) @ R_head

    def _map_hand(
        self, side: str, controller: ControllerInput, head_position: FloatArray, with_offset: bool = True
    ) -> tuple[FloatArray, FloatArray]:
        """Hand position [m] and rotation in the robot base frame."""
        p_rel = self._R_neutral_yaw.T @ (controller.pose.position - head_position)
        p = self._anchor + self.config.hand_scale * p_rel
        R = self._R_neutral_yaw.T @ quaternion_to_matrix(controller.pose.orientation) @ self._R_ctrl_to_ee[side]
        if with_offset:
            p = p + self._offset_p[side]
            R = self._offset_R[side] @ R
        return p, R

    def _hand_target(self, side: str, controller: ControllerInput | None, head_position: FloatArray) -> tuple[Pose | None, bool]:
        if controller is None:
            return self._last[side], False
        frozen = controller.grip > self.config.clutch_threshold or not controller.pose.tracked
        if frozen:
            if self._held[side] is None:
                self._held[side] = self._last[side]
            return self._held[side], True
        if self._held[side] is not None:  # clutch released: continue from the held pose
            held = self._held[side]
            p, R = self._map_hand(side, controller, head_position, with_offset=False)
            if held is not None:
                self._offset_p[side] = held.position - p
                self._offset_R[side] = quaternion_to_matrix(held.orientation) @ R.T
            self._held[side] = None
        p, R = self._map_hand(side, controller, head_position)
        pose = Pose.make(p, matrix_to_quaternion(R), f"{side}_hand")
        self._last[side] = pose
        return pose, False


def random_stream(n: int, seed: int) -> list[OperatorSample]:
    """Head sweeps past the neck's yaw range both ways, hands in reach, grips and tracking toggling, face and gaze."""
    rng = np.random.default_rng(seed)
    out = []
    head_p = np.array([0.0, 0.0, 1.6])
    for k in range(n):
        yaw = 3.5 * math.sin(k / 40.0) + 0.3 * rng.standard_normal()  # beyond +-pi: the unwrapped heading counts turns
        pitch = 0.4 * math.sin(k / 17.0)
        head_q = quaternion_multiply(axis_angle_to_quaternion([0, 0, 1], yaw), axis_angle_to_quaternion([0, 1, 0], pitch))
        head_p = head_p + 0.01 * rng.standard_normal(3)

        def controller(offset: list[float], head_p: np.ndarray = head_p) -> ControllerInput | None:
            if rng.uniform() < 0.05:
                return None
            q = axis_angle_to_quaternion(rng.standard_normal(3), rng.uniform(-math.pi, math.pi))
            pose = TrackedPose(head_p + offset + 0.1 * rng.standard_normal(3), q, tracked=bool(rng.uniform() > 0.05))
            return ControllerInput(pose, trigger=float(rng.uniform()), grip=float(rng.uniform() < 0.15))

        face = {name: float(rng.uniform(-0.2, 1.2)) for name in BLEND_SHAPES if rng.uniform() < 0.9}
        gaze = None if rng.uniform() < 0.1 else quaternion_multiply(head_q, axis_angle_to_quaternion(rng.standard_normal(3), 0.3))
        out.append(
            OperatorSample(
                receive_ns=k,
                protocol="v1",
                seq=k,
                sent_ns=None,
                head=TrackedPose(head_p.copy(), head_q, tracked=bool(rng.uniform() > 0.05)),
                left=controller([0.3, 0.2, -0.4]),
                right=controller([0.3, -0.2, -0.4]),
                face=face,
                gaze=gaze,
            )
        )
    return out


def assert_same_pose(a: Pose | None, b: Pose | None) -> None:
    assert (a is None) == (b is None)
    if a is not None and b is not None:
        np.testing.assert_allclose(a.position, b.position, rtol=0, atol=1e-12)
        np.testing.assert_allclose(a.orientation, b.orientation, rtol=0, atol=1e-12)
        assert not a.position.flags.writeable and not a.orientation.flags.writeable


def assert_same(a: RetargetResult, b: RetargetResult) -> None:
    ta, tb = a.targets, b.targets
    np.testing.assert_allclose(ta.head_orientation, tb.head_orientation, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ta.head_matrix, tb.head_matrix, rtol=0, atol=1e-12)
    assert_same_pose(ta.left_hand, tb.left_hand)
    assert_same_pose(ta.right_hand, tb.right_hand)
    assert (ta.ears, ta.left_eye, ta.right_eye, ta.stamp_ns) == (tb.ears, tb.left_eye, tb.right_eye, tb.stamp_ns)
    assert (a.clutched, a.clamped_blend_shapes, a.head_beyond) == (b.clutched, b.clamped_blend_shapes, b.head_beyond)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_streams_give_the_numpy_retargeters_targets(description: RobotDescription, seed: int) -> None:
    new, old = Retargeter(description), NumpyRetargeter(description)
    rng = np.random.default_rng(100 + seed)
    stream = random_stream(800, seed)
    beyond = set()
    for k, sample in enumerate(stream):
        if k % 200 == 100:  # the operator re-centres
            new.recentre(sample), old.recentre(sample)
        if k % 150 == 75:  # the loop re-engages: continue from where the robot's hands are
            poses = {
                side: Pose.make(0.3 * rng.standard_normal(3) + [0.3, 0.0, 1.0], axis_angle_to_quaternion(rng.standard_normal(3), 1.0))
                for side in SIDES
            }
            new.anchor_hands(sample, poses), old.anchor_hands(sample, poses)
        a, b = new.retarget(sample), old.retarget(sample)
        assert_same(a, b)
        assert new.reach == old.reach or (
            math.isclose(new.reach.operator_yaw_rad, old.reach.operator_yaw_rad, abs_tol=1e-12)
            and math.isclose(new.reach.robot_yaw_rad, old.reach.robot_yaw_rad, abs_tol=1e-12)
            and new.reach.beyond == old.reach.beyond
        )
        beyond.add(a.head_beyond)
    assert beyond == {None, "left", "right"}  # the streams reach past the neck's range on both sides


def test_corrupt_quaternions_are_refused_as_before(description: RobotDescription) -> None:
    new, old = Retargeter(description), NumpyRetargeter(description)
    good = random_stream(1, 0)[0]
    new.retarget(good), old.retarget(good)
    for bad in ([0.0, 0.0, 0.0, 3.0], [np.nan, 0.0, 0.0, 1.0]):
        head = TrackedPose(good.head.position, np.array(bad))
        sample = OperatorSample(receive_ns=1, protocol="v1", seq=1, sent_ns=None, head=head, left=good.left, right=good.right, face={})
        errors = []
        for r in (new, old):
            with pytest.raises(Exception) as info:
                r.retarget(sample)
            errors.append((type(info.value), str(info.value)))
        assert errors[0] == errors[1]
