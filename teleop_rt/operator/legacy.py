"""The authors' Quest app protocol (legacy, unversioned, token-less): parser and encoder.

What the app sends (text WebSocket messages):

* ``Hello from Unity!`` once connected, ``start_transmit`` / ``stop_transmit``
  around a recording;
* JSON frames at 10 Hz: ``TargetObject``, ``LeftHand``, ``RightHand`` (each
  ``{"position": {x, y, z}, "rotation": {x, y, z, w}}``), ``Head``
  (``rotation``, optionally ``position``), ``Eye`` (``rotation``),
  ``ActionName`` (the mood) and ``FacialExpression`` (the seven
  blend-shapes). Unity world frame: left-handed, x right, y up, z forward,
  metres.

It carries no sequence number, send time, buttons or tracking flags: the
parsed sample gets the ``seq`` the caller (the server) assigns,
``sent_ns=None``, trigger and grip 0, ``tracked=True``. Only ``Head`` (with
its rotation) is required; a missing hand or target object is ``None``, a
missing ``FacialExpression`` is ``{}``, a missing, null or empty
``ActionName`` is no mood. Keys the reader does not know are ignored (the
app may send more than we use); the keys it knows are checked by
``schema/legacy.schema.json``.

In autonomous mode the app animates its virtual robot from frames of the same
shape sent back by the runtime: :func:`legacy_robot_frame` builds one from
robot-axes values, :func:`legacy_frame_of` from one policy step's targets.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal, Protocol

import numpy as np
from numpy.typing import ArrayLike

from kinematics.targets import BodyTargets
from teleop_rt.operator import errors as R
from teleop_rt.operator.errors import RejectedMessage
from teleop_rt.operator.sample import BLEND_SHAPES, ControllerInput, OperatorSample
from teleop_rt.operator.wire import (
    LEGACY_SCHEMA_FILE,
    CompiledSchema,
    decode_json,
    face_values,
    mood_label,
    robot_position_to_unity,
    robot_quaternion_to_unity,
    tracked_pose_from_unity,
    unity_orientation_to_robot,
)

HELLO_TEXT = "Hello from Unity!"
START_TEXT = "start_transmit"
STOP_TEXT = "stop_transmit"
ControlKind = Literal["hello", "start_transmit", "stop_transmit"]
CONTROL_TEXTS: dict[str, ControlKind] = {HELLO_TEXT: "hello", START_TEXT: "start_transmit", STOP_TEXT: "stop_transmit"}

_FRAME_SCHEMA = CompiledSchema(LEGACY_SCHEMA_FILE)


@dataclass(frozen=True)
class LegacyControl:
    """One of the app's plain-text control messages."""

    kind: ControlKind
    receive_ns: int


def is_legacy_control_text(message: str | bytes) -> bool:
    """True for ``Hello from Unity!``, ``start_transmit``, ``stop_transmit`` (surrounding whitespace ignored)."""
    if isinstance(message, (bytes, bytearray, memoryview)):
        try:
            message = bytes(message).decode("utf-8")
        except UnicodeDecodeError:
            return False
    return message.strip() in CONTROL_TEXTS


def parse_legacy(text: str | bytes, receive_ns: int, seq: int) -> OperatorSample | LegacyControl:
    """Parse one message of the authors' app.

    Args:
        text: the WebSocket message (text; a binary message is read as UTF-8).
        receive_ns: ``time.monotonic_ns()`` at receipt.
        seq: the sequence number the server assigns to this sample.

    Raises:
        RejectedMessage: with one of the reasons of :mod:`teleop_rt.operator.errors`.
    """
    if isinstance(text, (bytes, bytearray, memoryview)):
        try:
            text = bytes(text).decode("utf-8")
        except UnicodeDecodeError as exc:
            raise RejectedMessage(R.MALFORMED_JSON, f"not UTF-8 ({exc})") from None
    kind = CONTROL_TEXTS.get(text.strip())
    if kind is not None:
        return LegacyControl(kind, receive_ns)
    return parse_legacy_frame(decode_json(text), receive_ns, seq)


def parse_legacy_frame(obj: Any, receive_ns: int, seq: int) -> OperatorSample:
    """Validate and convert one decoded JSON frame of the authors' app (see :func:`parse_legacy`)."""
    _FRAME_SCHEMA.check(obj)
    head = obj["Head"]
    mood = mood_label(obj.get("ActionName"), case_insensitive=True)
    return OperatorSample(
        receive_ns=receive_ns,
        protocol="legacy",
        seq=seq,
        sent_ns=None,
        head=tracked_pose_from_unity(head.get("position"), head["rotation"], True, "Head"),
        left=_hand(obj.get("LeftHand"), "LeftHand"),
        right=_hand(obj.get("RightHand"), "RightHand"),
        face=face_values(obj.get("FacialExpression")),
        gaze=unity_orientation_to_robot(obj["Eye"]["rotation"], "Eye.rotation") if "Eye" in obj else None,
        mood=mood,
        target_object=_pose(obj.get("TargetObject"), "TargetObject"),
        recentre=False,
    )


def _pose(obj: Mapping[str, Any] | None, field: str):  # -> TrackedPose | None
    if obj is None:
        return None
    return tracked_pose_from_unity(obj["position"], obj["rotation"], True, field)


def _hand(obj: Mapping[str, Any] | None, field: str) -> ControllerInput | None:
    pose = _pose(obj, field)
    return None if pose is None else ControllerInput(pose=pose, trigger=0.0, grip=0.0)


# ---------------------------------------------------------------- runtime -> app (autonomous mode)


class PoseLike(Protocol):
    @property
    def position(self) -> Any: ...

    @property
    def orientation(self) -> Any: ...


def _unity_vector(p: ArrayLike) -> dict[str, float]:
    x, y, z = robot_position_to_unity(p)
    return {"x": float(x), "y": float(y), "z": float(z)}


def _unity_rotation(q: ArrayLike) -> dict[str, float]:
    x, y, z, w = robot_quaternion_to_unity(q)
    return {"x": float(x), "y": float(y), "z": float(z), "w": float(w)}


def _unity_pose(pose: PoseLike | tuple[ArrayLike, ArrayLike]) -> dict[str, dict[str, float]]:
    if isinstance(pose, tuple):
        position, orientation = pose
    else:
        position, orientation = pose.position, pose.orientation
    return {"position": _unity_vector(position), "rotation": _unity_rotation(orientation)}


def legacy_robot_frame(
    *,
    head_orientation: ArrayLike,
    left_hand: PoseLike | tuple[ArrayLike, ArrayLike],
    right_hand: PoseLike | tuple[ArrayLike, ArrayLike],
    eye_orientation: ArrayLike | None = None,
    face: Mapping[str, float] | None = None,
    head_position: ArrayLike | None = None,
    mood: str | None = None,
) -> dict[str, Any]:
    """The dict the authors' app animates its virtual robot from, built from robot-axes values.

    Args:
        head_orientation: (4,) quaternion ``(x, y, z, w)`` of the robot head, robot axes.
        left_hand, right_hand: end-effector poses in robot axes (anything with
            ``position`` and ``orientation``, e.g. ``kinematics.targets.Pose``,
            or a ``(position, quaternion)`` tuple).
        eye_orientation: gaze quaternion in robot axes; default: the head's.
        face: blend-shape values by name (:data:`BLEND_SHAPES`); missing ones are 0.
        head_position: optional head position [m] in robot axes.
        mood: optional label, sent as ``ActionName``.

    Returns:
        ``{"Head", "Eye", "LeftHand", "RightHand", "FacialExpression"[, "ActionName"]}``
        in Unity axes; serialise it with ``json.dumps`` (all values are finite floats).

    Raises:
        kinematics.errors.InvalidTargetError: a non-finite value, wrong shape or non-unit quaternion.
        ValueError: an unknown blend-shape name or a non-finite face value.
    """
    head: dict[str, Any] = {"rotation": _unity_rotation(head_orientation)}
    if head_position is not None:
        head["position"] = _unity_vector(head_position)
    face = dict(face or {})
    unknown = set(face) - set(BLEND_SHAPES)
    if unknown:
        raise ValueError(f"unknown blend-shapes {sorted(unknown)}; expected {BLEND_SHAPES}")
    expression = {name: float(face.get(name, 0.0)) for name in BLEND_SHAPES}
    if not all(np.isfinite(list(expression.values()))):
        raise ValueError("face values must be finite")
    frame: dict[str, Any] = {
        "Head": head,
        "Eye": {"rotation": _unity_rotation(head_orientation if eye_orientation is None else eye_orientation)},
        "LeftHand": _unity_pose(left_hand),
        "RightHand": _unity_pose(right_hand),
        "FacialExpression": expression,
    }
    if mood is not None:
        frame["ActionName"] = mood
    return frame


def blend_shapes_of(targets: BodyTargets) -> dict[str, float]:
    """Approximate inverse of :func:`teleop_rt.face.map_face`: the seven blend-shapes for the authors' app's virtual face."""
    le, re = targets.left_eye, targets.right_eye
    ear_l, ear_r = targets.ears
    # upper_lid = -(H_c + H_b) / 2, ear_L = pi/2 (H_b - H_c), ear_R = -pi/2 (H_b - H_c)
    diff_l, diff_r = 2.0 * ear_l / math.pi, -2.0 * ear_r / math.pi
    sum_l, sum_r = -2.0 * le.upper_lid, -2.0 * re.upper_lid
    chin = ((sum_l - diff_l) + (sum_r - diff_r)) / 4.0

    def c(v: float) -> float:
        return float(min(1.0, max(0.0, v)))

    return {
        "EyesClosedL": c((1.0 - le.scale) / 0.9),
        "EyesClosedR": c((1.0 - re.scale) / 0.9),
        "DimplerL": c(le.lower_lid),
        "DimplerR": c(re.lower_lid),
        "ChinRaiserB": c(chin),
        "BrowLowererL": c((sum_l + diff_l) / 2.0),
        "BrowLowererR": c((sum_r + diff_r) / 2.0),
    }


def legacy_frame_of(targets: BodyTargets, mood: str | None = None) -> dict[str, Any]:
    """The authors' app's autonomous-mode frame of one policy step (a missing hand: at the origin, unrotated)."""
    origin = (np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]))
    left = targets.left_hand if targets.left_hand is not None else origin
    right = targets.right_hand if targets.right_hand is not None else origin
    return legacy_robot_frame(
        head_orientation=targets.head_orientation, left_hand=left, right_hand=right, face=blend_shapes_of(targets), mood=mood
    )
