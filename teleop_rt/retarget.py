"""Operator -> robot retargeting (paper, "Mixed-Reality Data-Collection Platform").

* Head: only the operator head's orientation drives the robot head,
  relative to the neutral heading taken at calibration (re-centre); pitch
  and roll are absolute (the headset's tracking space is gravity-aligned).
* Arms: each controller's position, expressed in the operator's head frame
  and scaled by 1.5, is placed relative to the robot's head (camera) frame;
  the controller orientation is matched directly (a controller pointing
  forward = a gripper pointing forward).
* Face: :mod:`teleop_rt.face`.

Head beyond reach: the operator can turn around, the neck cannot. The
operator's heading (relative to neutral) is tracked *unwrapped* (a turn past
180 deg keeps counting: 200 deg, not -160 deg) and clamped to the neck's yaw
range (the description's neck yaw joint, less a small margin); pitch and roll
keep following. So the robot holds its yaw at the limit on the side the
operator turned to, never wraps to the other side and never swings through
the back; :attr:`Retargeter.reach` says so (``beyond``: the side, and the hint
"turn back ..."), for the status. Turning back (or a re-centre) ends it.

Because the robot head follows the operator head, "in the head frame, then
relative to the robot head" comes down to
``p_hand = anchor + s * R_yaw^T (p_ctrl - p_head)``, with ``anchor`` the robot
head camera at rest and ``R_yaw`` the heading of the neutral head pose:
turning the head alone does not move the hands.

Clutch: while a controller's grip is held (or its tracking is lost), that
arm's target freezes; on release the mapping is re-anchored so the arm
continues from where it stopped instead of jumping. The same re-anchoring
happens when the loop re-engages after a hold.

Pure: no clock, no I/O; the loop calls it once per tick with the newest sample.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from kinematics.description import RobotDescription
from kinematics.fk import ForwardKinematics
from kinematics.rotations import (
    Rows,
    as_floats,
    as_rows,
    quaternion_to_rows,
    rows_apply,
    rows_multiply,
    rows_to_quaternion,
    rows_transposed,
)
from kinematics.targets import BodyTargets, Pose
from teleop_rt.face import FaceMappingConfig, gaze_angles, map_face
from teleop_rt.operator.sample import ControllerInput, OperatorSample

FloatArray = NDArray[np.float64]
SIDES = ("left", "right")


@dataclass(frozen=True)
class RetargetConfig:
    """How operator motion maps onto the robot."""

    hand_scale: float = 1.5  # the paper's factor: the robot reaches further than the operator
    clutch_threshold: float = 0.5  # grip above this holds the arm (the clutch)
    face: FaceMappingConfig = field(default_factory=FaceMappingConfig)
    # Head yaw range [rad] relative to neutral; None: the neck yaw joint's limits less ``head_yaw_margin_rad``.
    head_yaw_range: tuple[float, float] | None = None
    head_yaw_margin_rad: float = 0.05


@dataclass(frozen=True)
class RetargetResult:
    """Targets for one sample, with what the retargeting did to get them."""

    targets: BodyTargets
    clutched: tuple[bool, bool]  # (left, right) arm frozen this tick
    clamped_blend_shapes: int
    head_beyond: str | None = None  # "left" / "right": the operator's heading is past the neck's yaw range that way


@dataclass(frozen=True)
class HeadReach:
    """Where the operator's heading is relative to what the neck can follow (the status's ``head_reach``)."""

    operator_yaw_rad: float  # unwrapped heading relative to neutral (+: left, may pass +-pi)
    robot_yaw_rad: float  # what the head is asked for: the heading clamped to the range
    yaw_range: tuple[float, float]
    beyond: str | None  # None, "left" or "right"

    @property
    def hint(self) -> str | None:
        """What to tell the operator: "turn back right" when beyond on the left, and vice versa."""
        return None if self.beyond is None else f"turn back {'right' if self.beyond == 'left' else 'left'}"

    def status(self) -> dict[str, object]:
        return {
            "beyond": self.beyond,
            "hint": self.hint,
            "operator_yaw_deg": round(math.degrees(self.operator_yaw_rad), 1),
            "robot_yaw_deg": round(math.degrees(self.robot_yaw_rad), 1),
            "yaw_range_deg": [round(math.degrees(v), 1) for v in self.yaw_range],
        }


def _zyx(R: FloatArray) -> tuple[float, float, float]:
    """(yaw, pitch, roll) of R (3, 3) = Rz(yaw) Ry(pitch) Rx(roll)."""
    return _zyx_rows(as_rows(R))


def _zyx_rows(R: Rows) -> tuple[float, float, float]:
    """:func:`_zyx` of R given as rows."""
    yaw = math.atan2(R[3], R[0])
    pitch = math.atan2(-R[6], math.hypot(R[7], R[8]))
    roll = math.atan2(R[7], R[8])
    return yaw, pitch, roll


def _rot_z(a: float) -> Rows:
    c, s = math.cos(a), math.sin(a)
    return (c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)


_IDENTITY: Rows = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
_ZERO3 = (0.0, 0.0, 0.0)


def _head_yaw_range(description: RobotDescription, margin: float) -> tuple[float, float]:
    """The neck yaw joint's range less ``margin`` (a robot without one: no limit)."""
    neck = description.groups.get("neck", ())
    yaw_joints = [n for n in neck if "yaw" in n]
    if not yaw_joints:
        return (-math.inf, math.inf)
    i = description.joint_names.index(yaw_joints[0])
    rest = float(description.rest[i])
    return (float(description.lower[i]) - rest + margin, float(description.upper[i]) - rest - margin)


def _yaw_only(R: Rows) -> Rows:
    """The rotation about z that points R's forward axis the same way, level."""
    return _rot_z(math.atan2(R[3], R[0]))


class Retargeter:
    """Maps :class:`OperatorSample` to :class:`BodyTargets`, with calibration and clutch state."""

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
        # The tick composes its rotations on nine Python floats (kinematics.rotations.Rows), not (3, 3) arrays: paced at
        # 120 Hz each numpy call starts cold, and a sample took ~30 of them.
        T_cam = fk.transform(f.head_camera)
        ax, ay, az = T_cam[:3, 3].tolist()
        self._anchor = (ax, ay, az)  # the robot's "eyes" stand for the operator's
        self._R_head_rest = as_rows(fk.transform(f.head)[:3, :3])
        # A controller at identity (pointing forward, level) maps to each gripper's rest orientation.
        self._R_ctrl_to_ee = {side: as_rows(fk.transform(getattr(f, f"{side}_end_effector"))[:3, :3]) for side in SIDES}
        self._R_neutral_yaw_T = _IDENTITY  # the transpose of the neutral head pose's heading: where "forward" is
        self._calibrated = False
        self._offset_p = {side: _ZERO3 for side in SIDES}  # [m] clutch re-anchoring
        self._offset_R = {side: _IDENTITY for side in SIDES}
        self._held: dict[str, Pose | None] = {side: None for side in SIDES}
        self._last: dict[str, Pose | None] = {side: None for side in SIDES}
        self._last_head = np.array(rows_to_quaternion(self._R_head_rest))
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
        self._R_neutral_yaw_T = rows_transposed(_yaw_only(quaternion_to_rows(sample.head.orientation)))
        self._calibrated = True
        self._yaw_raw = None  # forward is here now: the turn count starts again
        self._yaw_unwrapped = 0.0
        self.reach = HeadReach(0.0, 0.0, self._yaw_range, None)
        for side in SIDES:
            self._offset_p[side] = _ZERO3
            self._offset_R[side] = _IDENTITY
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
            self._anchor_to(side, poses[side], controller, sample.head.position)

    def retarget(self, sample: OperatorSample) -> RetargetResult:
        """Targets for one sample.

        Raises:
            InvalidTargetError: the mapped targets are out of range (a corrupt
                but schema-valid sample); the caller keeps its last targets.
        """
        if not self._calibrated:
            self.recentre(sample)
        if sample.head.tracked:
            R_head = self._within_reach(rows_multiply(self._R_neutral_yaw_T, quaternion_to_rows(sample.head.orientation)))
            head_q = np.array(rows_to_quaternion(rows_multiply(self._R_head_rest, R_head)))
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

    def _within_reach(self, R_head: Rows) -> Rows:
        """R_head (relative to neutral) with its heading unwrapped and clamped to the neck's yaw range."""
        yaw, pitch, roll = _zyx_rows(R_head)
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
        return rows_multiply(_rot_z(held - yaw), R_head)

    def _map_hand(
        self, side: str, controller: ControllerInput, head_position: FloatArray, with_offset: bool = True
    ) -> tuple[tuple[float, float, float], Rows]:
        """Hand position [m] and rotation (rows) in the robot base frame."""
        cx, cy, cz = as_floats(controller.pose.position, 3, "controller.position")
        hx, hy, hz = as_floats(head_position, 3, "head.position")
        rx, ry, rz = rows_apply(self._R_neutral_yaw_T, (cx - hx, cy - hy, cz - hz))
        ax, ay, az = self._anchor
        scale = self.config.hand_scale
        p = (ax + scale * rx, ay + scale * ry, az + scale * rz)
        R = rows_multiply(rows_multiply(self._R_neutral_yaw_T, quaternion_to_rows(controller.pose.orientation)), self._R_ctrl_to_ee[side])
        if with_offset:
            ox, oy, oz = self._offset_p[side]
            p = (p[0] + ox, p[1] + oy, p[2] + oz)
            R = rows_multiply(self._offset_R[side], R)
        return p, R

    def _anchor_to(self, side: str, pose: Pose, controller: ControllerInput, head_position: FloatArray) -> None:
        """Offsets that map ``controller`` exactly onto ``pose`` (re-anchoring)."""
        p, R = self._map_hand(side, controller, head_position, with_offset=False)
        px, py, pz = as_floats(pose.position, 3, "pose.position")
        self._offset_p[side] = (px - p[0], py - p[1], pz - p[2])
        self._offset_R[side] = rows_multiply(quaternion_to_rows(pose.orientation), rows_transposed(R))
        self._held[side] = None

    def _hand_target(self, side: str, controller: ControllerInput | None, head_position: FloatArray) -> tuple[Pose | None, bool]:
        if controller is None:
            return self._last[side], False
        frozen = controller.grip > self.config.clutch_threshold or not controller.pose.tracked
        if frozen:
            if self._held[side] is None:
                self._held[side] = self._last[side]
            return self._held[side], True
        held = self._held[side]
        if held is not None:  # clutch released: continue from the held pose
            self._anchor_to(side, held, controller, head_position)
        p, R = self._map_hand(side, controller, head_position)
        pose = Pose.make(p, rows_to_quaternion(R), f"{side}_hand")
        self._last[side] = pose
        return pose, False
