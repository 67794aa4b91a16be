"""Rotation helpers and the Unity -> robot conversion."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kinematics.errors import InvalidTargetError
from kinematics.rotations import (
    UNITY_TO_ROBOT,
    axis_angle_to_quaternion,
    matrix_to_quaternion,
    matrix_to_rotation_6d,
    normalize_quaternion,
    quaternion_angle,
    quaternion_conjugate,
    quaternion_multiply,
    quaternion_slerp,
    quaternion_to_matrix,
    quaternion_to_rotation_6d,
    rotation_6d_to_matrix,
    rotation_6d_to_quaternion,
    rpy_to_matrix,
    unity_position_to_robot,
    unity_quaternion_to_robot,
)

rng = np.random.default_rng(7)


def random_quaternions(n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1
    return q


def test_quaternion_matrix_round_trip() -> None:
    for q in random_quaternions(200):
        R = quaternion_to_matrix(q)
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        assert np.allclose(matrix_to_quaternion(R), q, atol=1e-10)


@pytest.mark.parametrize("axis", [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0]])
def test_half_turns_take_every_branch(axis: list[float]) -> None:
    q = axis_angle_to_quaternion(axis, math.pi)
    R = quaternion_to_matrix(q)
    assert quaternion_angle(matrix_to_quaternion(R), q) < 1e-9


def test_known_rotation_matrix() -> None:
    q = axis_angle_to_quaternion([0, 0, 1], math.pi / 2)
    assert np.allclose(quaternion_to_matrix(q) @ [1, 0, 0], [0, 1, 0])
    assert np.allclose(rpy_to_matrix(0, 0, math.pi / 2), quaternion_to_matrix(q))


def test_multiply_conjugate_and_angle() -> None:
    a, b = random_quaternions(2)
    ab = quaternion_multiply(a, b)
    assert np.allclose(quaternion_to_matrix(ab), quaternion_to_matrix(a) @ quaternion_to_matrix(b))
    assert quaternion_angle(quaternion_multiply(a, quaternion_conjugate(a)), [0, 0, 0, 1]) < 1e-7
    q = axis_angle_to_quaternion([0, 1, 0], 0.3)
    assert quaternion_angle(q, [0, 0, 0, 1]) == pytest.approx(0.3)
    assert quaternion_angle(q, -q) == pytest.approx(0.0, abs=1e-7)  # double cover


def test_slerp_endpoints_and_midpoint() -> None:
    a = axis_angle_to_quaternion([0, 0, 1], 0.2)
    b = axis_angle_to_quaternion([0, 0, 1], 1.0)
    assert quaternion_angle(quaternion_slerp(a, b, 0.0), a) < 1e-7
    assert quaternion_angle(quaternion_slerp(a, b, 1.0), b) < 1e-7
    assert quaternion_angle(quaternion_slerp(a, b, 0.5), axis_angle_to_quaternion([0, 0, 1], 0.6)) < 1e-7
    # Short arc even when the inputs are on opposite hemispheres.
    assert quaternion_angle(quaternion_slerp(a, -b, 0.5), axis_angle_to_quaternion([0, 0, 1], 0.6)) < 1e-7


def test_rotation_6d_round_trip_and_projection() -> None:
    for q in random_quaternions(100):
        r6 = quaternion_to_rotation_6d(q)
        assert r6.shape == (6,)
        assert quaternion_angle(rotation_6d_to_quaternion(r6), q) < 1e-7
        noisy = r6 + rng.normal(scale=0.05, size=6)
        R = rotation_6d_to_matrix(noisy)
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-12) and np.linalg.det(R) == pytest.approx(1.0)
    R = quaternion_to_matrix(random_quaternions(1)[0])
    assert np.allclose(matrix_to_rotation_6d(R), np.concatenate([R[:, 0], R[:, 1]]))


def test_unity_axes_map_to_rep103() -> None:
    assert np.allclose(unity_position_to_robot([0, 0, 1]), [1, 0, 0])  # forward
    assert np.allclose(unity_position_to_robot([1, 0, 0]), [0, -1, 0])  # right
    assert np.allclose(unity_position_to_robot([0, 1, 0]), [0, 0, 1])  # up
    assert np.linalg.det(UNITY_TO_ROBOT) == pytest.approx(-1.0)  # handedness flips


def test_unity_yaw_right_and_pitch_down() -> None:
    # Unity's Quaternion.Euler(0, 90, 0): the head turns right (forward -> +x in Unity).
    yaw_right = [0.0, math.sin(math.pi / 4), 0.0, math.cos(math.pi / 4)]
    assert np.allclose(quaternion_to_matrix(yaw_right) @ [0, 0, 1], [1, 0, 0])  # Unity's view of it
    q = unity_quaternion_to_robot(yaw_right)
    assert np.allclose(quaternion_to_matrix(q) @ [1, 0, 0], [0, -1, 0])  # robot: looks to its right
    # Unity's Quaternion.Euler(30, 0, 0): the head pitches down.
    a = math.radians(30)
    pitch_down = [math.sin(a / 2), 0.0, 0.0, math.cos(a / 2)]
    forward = quaternion_to_matrix(unity_quaternion_to_robot(pitch_down)) @ [1, 0, 0]
    assert np.allclose(forward, [math.cos(a), 0, -math.sin(a)])


def test_unity_quaternion_is_the_basis_change_of_the_matrix() -> None:
    for q in random_quaternions(100):
        expected = UNITY_TO_ROBOT @ quaternion_to_matrix(q) @ UNITY_TO_ROBOT.T
        assert np.allclose(quaternion_to_matrix(unity_quaternion_to_robot(q)), expected, atol=1e-12)


@pytest.mark.parametrize(
    "bad",
    [[float("nan"), 0, 0, 1], [0, 0, float("inf"), 1], [0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 5.0], "abcd", None],
)
def test_bad_quaternions_are_refused(bad: object) -> None:
    with pytest.raises(InvalidTargetError):
        normalize_quaternion(bad)  # type: ignore[arg-type]
    with pytest.raises(InvalidTargetError):
        unity_quaternion_to_robot(bad)  # type: ignore[arg-type]


def test_bad_matrices_and_6d_are_refused() -> None:
    with pytest.raises(InvalidTargetError):
        matrix_to_quaternion(np.diag([1.0, 1.0, -1.0]))  # a reflection
    with pytest.raises(InvalidTargetError):
        matrix_to_quaternion(np.full((3, 3), np.nan))
    with pytest.raises(InvalidTargetError):
        rotation_6d_to_matrix([1, 0, 0, 2, 0, 0])  # parallel columns
    with pytest.raises(InvalidTargetError):
        unity_position_to_robot([1, 2])


def test_robot_to_unity_inverts_unity_to_robot() -> None:
    from kinematics.rotations import robot_position_to_unity, robot_quaternion_to_unity

    def same_rotation(a: np.ndarray, b: np.ndarray) -> bool:
        # Component-wise, up to the sign of q: an angle from acos(|a . b|) cannot resolve below ~3e-8 rad in floats,
        # so `quaternion_angle(...) < 1e-9` failed for some draws (which ones depended on the tests run before).
        return min(np.linalg.norm(a - b), np.linalg.norm(a + b)) < 1e-12

    for q in random_quaternions(50):
        assert same_rotation(unity_quaternion_to_robot(robot_quaternion_to_unity(q)), q)
        assert same_rotation(robot_quaternion_to_unity(unity_quaternion_to_robot(q)), q)
    p = rng.normal(size=3)
    assert np.allclose(unity_position_to_robot(robot_position_to_unity(p)), p)
