"""`BodyTargets`: what the whole-body IK is asked to reach each tick.

Teleoperation and the policy are interchangeable producers of these. All
poses are in the robot base frame (REP-103). Construction validates every
field, so a ``BodyTargets`` that exists is finite, well-shaped and within
its documented ranges.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinematics.errors import InvalidTargetError
from kinematics.rotations import as_floats, pose_to_matrix, quaternion_to_rows, unit_quaternion

#: A target farther than this from the base frame origin is a malformed
#: message (a robot this size reaches ~1.5 m), not an ambitious operator.
MAX_TARGET_DISTANCE = 5.0  # [m]

IDENTITY_QUATERNION = (0.0, 0.0, 0.0, 1.0)


@dataclass(frozen=True)
class Pose:
    """A pose in the robot base frame.

    Attributes:
        position: (3,) [m].
        orientation: (4,) unit quaternion ``(x, y, z, w)``.
    """

    position: NDArray[np.float64]
    orientation: NDArray[np.float64]
    _matrix: NDArray[np.float64] | None = field(default=None, init=False, repr=False, compare=False)

    @classmethod
    def make(cls, position: ArrayLike, orientation: ArrayLike = IDENTITY_QUATERNION, field_name: str = "pose") -> Pose:
        """Validate and build a pose.

        Raises:
            InvalidTargetError: non-finite, wrong shape, farther than
                :data:`MAX_TARGET_DISTANCE`, or a non-unit quaternion.
        """
        # Checked on Python floats (kinematics.rotations.as_floats): the loop builds two poses a tick.
        x, y, z = as_floats(position, 3, f"{field_name}.position")
        distance = math.sqrt(x * x + y * y + z * z)
        if distance > MAX_TARGET_DISTANCE:
            raise InvalidTargetError(f"{field_name}.position", f"{distance:.3g} m from the base exceeds {MAX_TARGET_DISTANCE} m")
        qx, qy, qz, qw = as_floats(orientation, 4, f"{field_name}.orientation")
        p = np.array((x, y, z))
        p.setflags(write=False)
        q = np.array(unit_quaternion(qx, qy, qz, qw, f"{field_name}.orientation"))
        q.setflags(write=False)
        # Both fields are validated just above: skip __post_init__'s second check.
        pose = object.__new__(cls)
        object.__setattr__(pose, "position", p)
        object.__setattr__(pose, "orientation", q)
        object.__setattr__(pose, "_matrix", None)
        return pose

    def __post_init__(self) -> None:
        for name, size in (("position", 3), ("orientation", 4)):
            value = getattr(self, name)
            if not isinstance(value, np.ndarray) or value.shape != (size,) or not np.isfinite(value).all():
                raise InvalidTargetError(f"pose.{name}", "use Pose.make(); got a malformed array")

    def as_matrix(self) -> NDArray[np.float64]:
        """Homogeneous transform (4, 4) ``T_base_frame`` (computed once, read-only)."""
        T = self._matrix
        if T is None:
            T = pose_to_matrix(self.position, self.orientation)  # a new array: only frozen
            T.setflags(write=False)
            object.__setattr__(self, "_matrix", T)
        return T


@dataclass(frozen=True)
class EyeParams:
    """Shape, scale and position of one eye on the face display.

    The paper's eye DoFs (vertexUp_y, vertexLow_y, r_Eye, s_Eye, p_Eye).
    Ranges are checked at construction.
    """

    upper_lid: float = 0.0  # vertexUp_y: upper vertex displacement, [-1, 0] (negative = lowered)
    lower_lid: float = 0.0  # vertexLow_y: lower vertex displacement, [0, 1] (positive = raised)
    rotation: float = 0.0  # r_Eye [rad], [-pi/2, pi/2]
    scale: float = 1.0  # s_Eye vertical scale, [0.1, 1] (1 - 0.9 * closedness)
    gaze_x: float = 0.0  # p_Eye_x, [-1, 1] of the eye's travel on the display
    gaze_y: float = 0.0  # p_Eye_y, [-1, 1]

    RANGES: ClassVar[dict[str, tuple[float, float]]] = {
        "upper_lid": (-1.0, 0.0),
        "lower_lid": (0.0, 1.0),
        "rotation": (-math.pi / 2, math.pi / 2),
        "scale": (0.1, 1.0),
        "gaze_x": (-1.0, 1.0),
        "gaze_y": (-1.0, 1.0),
    }

    def __post_init__(self) -> None:
        for name, (lo, hi) in self.RANGES.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise InvalidTargetError(f"eye.{name}", f"expected a number, got {type(value).__name__}")
            if not math.isfinite(value):
                raise InvalidTargetError(f"eye.{name}", "not finite")
            if not lo - 1e-9 <= value <= hi + 1e-9:
                raise InvalidTargetError(f"eye.{name}", f"{value:.4g} outside [{lo:.4g}, {hi:.4g}]")

    def as_array(self) -> NDArray[np.float64]:
        """The six values in field order."""
        return np.array([getattr(self, name) for name in self.RANGES], dtype=np.float64)


@dataclass(frozen=True)
class BodyTargets:
    """Targets for one tick, all in the robot base frame.

    Attributes:
        head_orientation: (4,) quaternion ``(x, y, z, w)`` of the head frame.
        left_hand, right_hand: end-effector poses; ``None`` holds that arm
            where the IK last put it (e.g. while the operator clutches).
        ears: (left, right) ear angles [rad].
        left_eye, right_eye: eye display parameters.
        stamp_ns: ``time.monotonic_ns()`` of the source sample these came
            from, so the loop can tell stale targets.
    """

    head_orientation: NDArray[np.float64]
    left_hand: Pose | None = None
    right_hand: Pose | None = None
    ears: tuple[float, float] = (0.0, 0.0)
    left_eye: EyeParams = field(default_factory=EyeParams)
    right_eye: EyeParams = field(default_factory=EyeParams)
    stamp_ns: int = 0
    head_matrix: NDArray[np.float64] = field(init=False, repr=False, compare=False)  # (3, 3) of head_orientation

    def __post_init__(self) -> None:
        x, y, z, w = as_floats(self.head_orientation, 4, "head_orientation")
        unit = unit_quaternion(x, y, z, w, "head_orientation")
        q_head = np.array(unit)
        q_head.setflags(write=False)
        object.__setattr__(self, "head_orientation", q_head)
        m = quaternion_to_rows(unit)
        head_matrix = np.array((m[0:3], m[3:6], m[6:9]))
        head_matrix.setflags(write=False)
        object.__setattr__(self, "head_matrix", head_matrix)
        for name in ("left_hand", "right_hand"):
            value = getattr(self, name)
            if value is not None and not isinstance(value, Pose):
                raise InvalidTargetError(name, f"expected Pose or None, got {type(value).__name__}")
        left_ear, right_ear = as_floats(self.ears, 2, "ears")
        if abs(left_ear) > math.pi or abs(right_ear) > math.pi:
            raise InvalidTargetError("ears", f"angles {[left_ear, right_ear]} outside [-pi, pi]")
        object.__setattr__(self, "ears", (left_ear, right_ear))
        for name in ("left_eye", "right_eye"):
            if not isinstance(getattr(self, name), EyeParams):
                raise InvalidTargetError(name, "expected EyeParams")
        if isinstance(self.stamp_ns, bool) or not isinstance(self.stamp_ns, int):
            raise InvalidTargetError("stamp_ns", "expected an int [ns]")
