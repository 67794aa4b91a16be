"""A synthesised operator: head, controllers, face and gaze as functions of time.

Generated in robot axes (tracking space: the operator stands at the origin,
head 1.6 m up, facing +x) and encoded in the headset's Unity frame for either
wire protocol, so the demo exercises the same conversions a real headset does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from kinematics.rotations import axis_angle_to_quaternion, quaternion_multiply, robot_position_to_unity, robot_quaternion_to_unity
from teleop_rt.operator.sample import BLEND_SHAPES

FloatArray = NDArray[np.float64]
IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])

# (mood, blend-shapes) the operator acts out in turn, a few seconds each.
EXPRESSIONS: tuple[tuple[str, dict[str, float]], ...] = (
    ("happy", {"DimplerL": 0.8, "DimplerR": 0.8}),
    ("angry", {"BrowLowererL": 0.9, "BrowLowererR": 0.9, "ChinRaiserB": 0.3}),
    ("sad", {"ChinRaiserB": 0.7, "EyesClosedL": 0.4, "EyesClosedR": 0.4}),
    ("curious", {"BrowLowererL": 0.0, "DimplerL": 0.2}),
    ("calm", {}),
)


@dataclass(frozen=True)
class OperatorState:
    """The operator at one instant, robot axes, tracking space."""

    head_position: FloatArray
    head_orientation: FloatArray
    left_position: FloatArray
    left_orientation: FloatArray
    right_position: FloatArray
    right_orientation: FloatArray
    face: dict[str, float]
    gaze: FloatArray
    mood: str
    grip: tuple[float, float] = (0.0, 0.0)
    trigger: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class OperatorTrace:
    """Smooth, repeatable operator motion."""

    head_yaw_amplitude: float = 0.6  # [rad] looks left and right
    head_pitch_amplitude: float = 0.15  # [rad]
    head_pitch_bias: float = 0.35  # [rad] looking down at the table (positive pitch is down)
    head_period_s: float = 7.0
    hand_radius: float = 0.10  # [m] circles drawn by the right hand
    hand_period_s: float = 4.0
    expression_s: float = 3.0  # each expression is held this long
    blink_every_s: float = 2.7

    def state_at(self, t: float) -> OperatorState:
        """The operator at ``t`` seconds into the trace."""
        w_head = 2 * math.pi / self.head_period_s
        yaw = self.head_yaw_amplitude * math.sin(w_head * t)
        pitch = self.head_pitch_bias + self.head_pitch_amplitude * math.sin(2 * w_head * t + 0.7)
        head_q = quaternion_multiply(axis_angle_to_quaternion([0, 0, 1], yaw), axis_angle_to_quaternion([0, 1, 0], pitch))
        head_p = np.array([0.02 * math.sin(0.5 * t), 0.0, 1.6])
        # Hands relative to the head, in the room's axes (they do not turn with the head).
        w_hand = 2 * math.pi / self.hand_period_s
        right = head_p + [0.32 + self.hand_radius * math.cos(w_hand * t), -0.22 + self.hand_radius * math.sin(w_hand * t), -0.33]
        left = head_p + [0.30, 0.22, -0.33 + 0.08 * math.sin(1.3 * w_hand * t)]
        right_q = axis_angle_to_quaternion([1, 0, 0], 0.3 * math.sin(w_hand * t))
        left_q = axis_angle_to_quaternion([0, 1, 0], 0.25 * math.sin(0.7 * w_hand * t))
        k = int(t // self.expression_s) % len(EXPRESSIONS)
        mood, shapes = EXPRESSIONS[k]
        face = {name: float(shapes.get(name, 0.0)) for name in BLEND_SHAPES}
        if (t % self.blink_every_s) < 0.15:
            face["EyesClosedL"] = face["EyesClosedR"] = 1.0
        gaze_yaw = 0.3 * math.sin(1.7 * t)
        gaze = quaternion_multiply(head_q, axis_angle_to_quaternion([0, 0, 1], gaze_yaw))
        return OperatorState(head_p, head_q, left, left_q, right, right_q, face, gaze, mood)


def _vec(p: FloatArray) -> dict[str, float]:
    u = robot_position_to_unity(p)
    return {"x": float(u[0]), "y": float(u[1]), "z": float(u[2])}


def _quat(q: FloatArray) -> dict[str, float]:
    u = robot_quaternion_to_unity(q)
    return {"x": float(u[0]), "y": float(u[1]), "z": float(u[2]), "w": float(u[3])}


def legacy_frame(state: OperatorState) -> dict[str, object]:
    """The authors' Unity app frame for ``state`` (Unity axes)."""
    return {
        "TargetObject": {"position": _vec(np.array([0.8, 0.0, 0.76])), "rotation": _quat(IDENTITY)},
        "LeftHand": {"position": _vec(state.left_position), "rotation": _quat(state.left_orientation)},
        "RightHand": {"position": _vec(state.right_position), "rotation": _quat(state.right_orientation)},
        "Head": {"position": _vec(state.head_position), "rotation": _quat(state.head_orientation)},
        "Eye": {"rotation": _quat(state.gaze)},
        "ActionName": state.mood,
        "FacialExpression": dict(state.face),
    }


def v1_sample(state: OperatorState, seq: int, sent_ns: int, recentre: bool = False) -> dict[str, object]:
    """A v1 ``sample`` message for ``state`` (Unity axes)."""

    def controller(p: FloatArray, q: FloatArray, i: int) -> dict[str, object]:
        return {"position": _vec(p), "orientation": _quat(q), "tracked": True, "trigger": state.trigger[i], "grip": state.grip[i]}

    return {
        "type": "sample",
        "seq": seq,
        "sent_ns": sent_ns,
        "head": {"position": _vec(state.head_position), "orientation": _quat(state.head_orientation), "tracked": True},
        "left": controller(state.left_position, state.left_orientation, 0),
        "right": controller(state.right_position, state.right_orientation, 1),
        "face": dict(state.face),
        "gaze": {"orientation": _quat(state.gaze)},
        "mood": state.mood,
        "buttons": {"recentre": recentre},
    }
