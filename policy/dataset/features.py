"""What one 10 Hz row of a teleop-rt demonstration holds: feature names, shapes and layouts.

Every vector feature has per-element ``names`` (as LeRobot expects), so a
reader never needs this module to know what a column means. Rotations are
quaternions ``(x, y, z, w)``; a policy derives 6D rotations itself
(:func:`kinematics.rotations.quaternion_to_rotation_6d`).

Layouts (robot base frame, REP-103, metres, radians):

* ``observation.state`` and ``action`` share one task-space layout
  (:data:`TASK_NAMES`, 32 values): head orientation (4), left end-effector
  position (3) + orientation (4), right end-effector pose (7), ears (2),
  left eye (6), right eye (6). In ``observation.state`` these are measured
  (forward kinematics of the joint state, the eye parameters last shown); in
  ``action`` they are the :class:`~kinematics.targets.BodyTargets` sent to IK.
  An arm the operator holds (clutch, no controller) has no target: its
  ``action`` pose is then the measured one and ``action.hand_active`` is false.
* ``observation.joint_position`` / ``observation.joint_velocity``: the joint
  state, names from the robot description (never hard-coded here).
* ``operator.*``: the raw operator signals in robot axes (the headset's
  tracking space, converted from Unity), before retargeting.
* ``latency.*``: operator sample age when the row was taken, and the angle
  between the commanded (operator) and measured robot head orientation.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from kinematics.targets import EyeParams

CODEBASE_VERSION = "v3.0"
FPS = 10
ROBOT_TYPE = "teleop_rt_bimanual"

#: Emotion labels in the one-hot order of the authors' recordings; the task_index of a mood is its position here.
#: (Same tuple as ``teleop_rt.operator.sample.MOODS``; policy/ may not import teleop_rt, a test keeps them equal.)
MOODS = ("calm", "angry", "sad", "happy", "curious", "fear", "bored")
#: The seven Quest Pro blend-shapes (same as ``teleop_rt.operator.sample.BLEND_SHAPES``).
BLEND_SHAPES = ("EyesClosedL", "EyesClosedR", "DimplerL", "DimplerR", "ChinRaiserB", "BrowLowererL", "BrowLowererR")

QUAT = ("qx", "qy", "qz", "qw")
POSE = ("x", "y", "z", *QUAT)
EYE_FIELDS = tuple(EyeParams.RANGES)  # upper_lid, lower_lid, rotation, scale, gaze_x, gaze_y


def _pref(prefix: str, names: Sequence[str]) -> list[str]:
    return [f"{prefix}.{n}" for n in names]


TASK_NAMES: tuple[str, ...] = tuple(
    _pref("head", QUAT)
    + _pref("left_ee", POSE)
    + _pref("right_ee", POSE)
    + ["left_ear", "right_ear"]
    + _pref("left_eye", EYE_FIELDS)
    + _pref("right_eye", EYE_FIELDS)
)
#: Slices of the task-space layout.
TASK_SLICES = {
    "head": slice(0, 4),
    "left_ee": slice(4, 11),
    "right_ee": slice(11, 18),
    "ears": slice(18, 20),
    "left_eye": slice(20, 26),
    "right_eye": slice(26, 32),
}
CONTROLLER_NAMES = (*POSE, "trigger", "grip")
PRESENT_NAMES = ("head_tracked", "left", "right", "left_tracked", "right_tracked", "gaze", "face", "target_object")

#: LeRobot's standard columns, in its order.
DEFAULT_FEATURES: dict[str, dict[str, Any]] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}


def build_features(joint_names: Sequence[str]) -> dict[str, dict[str, Any]]:
    """The ``features`` block of ``meta/info.json`` for a robot with ``joint_names`` (description order)."""
    joints = list(joint_names)
    f: dict[str, dict[str, Any]] = {
        "observation.state": {"dtype": "float32", "shape": [len(TASK_NAMES)], "names": list(TASK_NAMES)},
        "observation.joint_position": {"dtype": "float32", "shape": [len(joints)], "names": joints},
        "observation.joint_velocity": {"dtype": "float32", "shape": [len(joints)], "names": joints},
        "observation.target_pose": {"dtype": "float32", "shape": [7], "names": list(POSE)},
        "observation.target_valid": {"dtype": "bool", "shape": [1], "names": None},
        "action": {"dtype": "float32", "shape": [len(TASK_NAMES)], "names": list(TASK_NAMES)},
        "action.hand_active": {"dtype": "bool", "shape": [2], "names": ["left", "right"]},
        "operator.head": {"dtype": "float32", "shape": [7], "names": list(POSE)},
        "operator.left_controller": {"dtype": "float32", "shape": [9], "names": list(CONTROLLER_NAMES)},
        "operator.right_controller": {"dtype": "float32", "shape": [9], "names": list(CONTROLLER_NAMES)},
        "operator.blend_shapes": {"dtype": "float32", "shape": [len(BLEND_SHAPES)], "names": list(BLEND_SHAPES)},
        "operator.gaze": {"dtype": "float32", "shape": [4], "names": list(QUAT)},
        "operator.target_object": {"dtype": "float32", "shape": [7], "names": list(POSE)},
        "operator.present": {"dtype": "bool", "shape": [len(PRESENT_NAMES)], "names": list(PRESENT_NAMES)},
        "operator.mood_index": {"dtype": "int64", "shape": [1], "names": None},  # per-sample label, -1: none
        "operator.seq": {"dtype": "int64", "shape": [1], "names": None},  # -1: no sample yet
        "latency.sample_age_s": {"dtype": "float32", "shape": [1], "names": None},  # NaN-free: -1 without a sample
        "latency.head_mismatch_rad": {"dtype": "float32", "shape": [1], "names": None},
        # the runtime's own telemetry at the row's tick (teleop_rt.telemetry), newest values; -1: not measured
        "latency.arrival_to_command_s": {"dtype": "float32", "shape": [1], "names": None},
        "latency.command_to_state_s": {"dtype": "float32", "shape": [1], "names": None},
        "time.loop_ns": {"dtype": "int64", "shape": [1], "names": None},  # loop clock (monotonic) of the tick the row was taken at
        "time.sample_receive_ns": {"dtype": "int64", "shape": [1], "names": None},  # monotonic; -1: none
        "time.sample_sent_ns": {"dtype": "int64", "shape": [1], "names": None},  # sender's realtime clock (v1); -1: none
    }
    return {**DEFAULT_FEATURES, **f}


#: Columns a caller provides per row (the rest, timestamp and indices, the writer fills).
def row_keys(features: dict[str, dict[str, Any]]) -> list[str]:
    """Feature names a recorded row must carry (everything except LeRobot's index columns)."""
    return [k for k in features if k not in DEFAULT_FEATURES]


#: numpy dtype of each feature ``dtype`` the datasets use (the one table: the writer, the reader and row checks).
NUMPY_DTYPES: dict[str, type[np.generic]] = {"float32": np.float32, "float64": np.float64, "int64": np.int64, "bool": np.bool_}


class RowError(ValueError):
    """A row that does not fit the features (missing or unknown key, wrong shape, non-finite value)."""


def check_row(row: dict[str, Any], features: dict[str, dict[str, Any]]) -> dict[str, NDArray[Any] | int | float | bool]:
    """Validate one row against ``features``; returns it with numpy values of the declared dtypes.

    Raises:
        RowError: names the first offending field.
    """
    keys = row_keys(features)
    missing = [k for k in keys if k not in row]
    if missing:
        raise RowError(f"missing field(s): {', '.join(missing)}")
    unknown = [k for k in row if k not in features]
    if unknown:
        raise RowError(f"unknown field(s): {', '.join(unknown)}")
    out: dict[str, Any] = {}
    for k in keys:
        spec = features[k]
        dtype = NUMPY_DTYPES[spec["dtype"]]
        try:
            arr = np.asarray(row[k], dtype=dtype).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise RowError(f"{k}: not {spec['dtype']} ({exc})") from None
        if arr.shape != (spec["shape"][0],):
            raise RowError(f"{k}: expected {spec['shape'][0]} value(s), got {arr.size}")
        if dtype is not np.bool_ and not np.all(np.isfinite(arr)):
            raise RowError(f"{k}: contains NaN or inf")
        out[k] = arr[0].item() if spec["shape"] == [1] else arr
    return out


def mood_index(mood: str | None) -> int:
    """Task index of ``mood`` (position in :data:`MOODS`), -1 for None.

    Raises:
        ValueError: an unknown label (the message lists the seven).
    """
    if mood is None:
        return -1
    label = str(mood).strip().lower()
    if label not in MOODS:
        raise ValueError(f"unknown mood {mood!r}; expected one of {', '.join(MOODS)}")
    return MOODS.index(label)
