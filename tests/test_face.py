"""The paper's face mapping, value by value."""

from __future__ import annotations

import math

import pytest

from kinematics.rotations import axis_angle_to_quaternion
from teleop_rt.face import FaceMappingConfig, gaze_angles, map_face


def test_formulas() -> None:
    face = {
        "EyesClosedL": 0.5,
        "EyesClosedR": 0.0,
        "DimplerL": 0.3,
        "DimplerR": 0.9,
        "ChinRaiserB": 0.2,
        "BrowLowererL": 0.4,
        "BrowLowererR": 0.0,
    }
    out = map_face(face, None)
    L, R = out.left_eye, out.right_eye
    assert L.lower_lid == pytest.approx(0.3)  # min(D, 0.6)
    assert R.lower_lid == pytest.approx(0.6)  # clipped at the bound
    assert L.upper_lid == pytest.approx(-(0.2 + 0.4) / 2)
    assert R.upper_lid == pytest.approx(-(0.2 + 0.0) / 2)
    assert L.rotation == pytest.approx((0.2 + 0.4) * math.pi / 6)
    assert R.rotation == pytest.approx(-(0.2 + 0.0) * math.pi / 6)  # mirrored
    assert L.scale == pytest.approx(1 - 0.9 * 0.5) and R.scale == pytest.approx(1.0)
    assert out.ears[0] == pytest.approx(math.pi / 2 * (-0.2 + 0.4))
    assert out.ears[1] == pytest.approx(-math.pi / 2 * (-0.2 + 0.0))
    assert out.clamped == 0
    assert (L.gaze_x, L.gaze_y) == (0.0, 0.0)


def test_out_of_range_blend_shapes_are_clamped_and_counted() -> None:
    out = map_face({"EyesClosedL": 1.7, "DimplerR": -0.2, "BrowLowererL": float("nan")}, None)
    assert out.clamped == 3
    assert out.left_eye.scale == pytest.approx(0.1)
    assert out.right_eye.lower_lid == 0.0


def test_gaze_moves_the_eyes_toward_where_the_operator_looks() -> None:
    head = axis_angle_to_quaternion([0, 0, 1], 0.4)  # the operator's head is turned
    look_left = axis_angle_to_quaternion([0, 0, 1], 0.4 + math.radians(15))  # eyes 15 deg further left
    theta = gaze_angles(look_left, head)
    assert theta[0] == pytest.approx(-math.radians(15)) and theta[1] == pytest.approx(0.0, abs=1e-9)
    out = map_face({}, theta, FaceMappingConfig(gaze_max=math.radians(30)))
    assert out.left_eye.gaze_x == pytest.approx(0.5) and out.right_eye.gaze_x == pytest.approx(0.5)
    look_down = axis_angle_to_quaternion([0, 1, 0], math.radians(60))  # pitch down past theta_max
    theta = gaze_angles(look_down, [0, 0, 0, 1])
    assert theta[1] == pytest.approx(math.radians(60))
    assert map_face({}, theta).left_eye.gaze_y == -1.0  # clamped
