"""Between :class:`~kinematics.targets.BodyTargets` and the 32-value task-space vector of ``action`` / ``observation.state``."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinematics.targets import BodyTargets, EyeParams, Pose
from policy.dataset.features import EYE_FIELDS, TASK_NAMES, TASK_SLICES

FloatArray = NDArray[np.float64]


def pose_vector(pose: Pose) -> FloatArray:
    """(7,) position + quaternion (x, y, z, w)."""
    return np.concatenate([pose.position, pose.orientation])


def task_vector(
    head_orientation: ArrayLike,
    left: Pose,
    right: Pose,
    ears: tuple[float, float],
    left_eye: EyeParams,
    right_eye: EyeParams,
) -> FloatArray:
    """The task-space layout of :data:`~policy.dataset.features.TASK_NAMES`."""
    v = np.empty(len(TASK_NAMES))
    v[TASK_SLICES["head"]] = np.asarray(head_orientation, dtype=np.float64)
    v[TASK_SLICES["left_ee"]] = pose_vector(left)
    v[TASK_SLICES["right_ee"]] = pose_vector(right)
    v[TASK_SLICES["ears"]] = ears
    v[TASK_SLICES["left_eye"]] = left_eye.as_array()
    v[TASK_SLICES["right_eye"]] = right_eye.as_array()
    return v


def action_vector(targets: BodyTargets, measured_left: Pose, measured_right: Pose) -> tuple[FloatArray, NDArray[np.bool_]]:
    """``action`` and ``action.hand_active`` of one row.

    An arm without a target (held by the IK) is filled with its measured pose.
    """
    left = targets.left_hand if targets.left_hand is not None else measured_left
    right = targets.right_hand if targets.right_hand is not None else measured_right
    v = task_vector(targets.head_orientation, left, right, targets.ears, targets.left_eye, targets.right_eye)
    return v, np.array([targets.left_hand is not None, targets.right_hand is not None])


def _eye(values: FloatArray) -> EyeParams:
    lo_hi = EyeParams.RANGES
    return EyeParams(**{name: float(np.clip(values[i], *lo_hi[name])) for i, name in enumerate(EYE_FIELDS)})


def targets_from_action(action: ArrayLike, hand_active: ArrayLike = (True, True), stamp_ns: int = 0) -> BodyTargets:
    """Rebuild the :class:`BodyTargets` of an ``action`` row (for replay and for a policy's output).

    Values stored as float32 are re-normalised (quaternions) and clipped into
    the eye ranges, so a row read back always gives valid targets.

    Raises:
        kinematics.errors.InvalidTargetError: a malformed vector.
    """
    a = np.asarray(action, dtype=np.float64)
    active = np.asarray(hand_active, dtype=bool)
    left = Pose.make(a[4:7], a[7:11], "left_hand") if active[0] else None
    right = Pose.make(a[11:14], a[14:18], "right_hand") if active[1] else None
    return BodyTargets(
        head_orientation=a[TASK_SLICES["head"]],
        left_hand=left,
        right_hand=right,
        ears=(float(a[18]), float(a[19])),
        left_eye=_eye(a[TASK_SLICES["left_eye"]]),
        right_eye=_eye(a[TASK_SLICES["right_eye"]]),
        stamp_ns=int(stamp_ns),
    )
