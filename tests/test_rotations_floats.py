"""The float helpers of kinematics.rotations (the tick's rotations) against their numpy forms."""

from __future__ import annotations

import numpy as np
import pytest

from kinematics.errors import InvalidTargetError
from kinematics.rotations import (
    as_floats,
    as_rows,
    as_vector,
    axis_angle_to_quaternion,
    matrix_to_quaternion,
    quaternion_to_matrix,
    quaternion_to_rows,
    rows_apply,
    rows_multiply,
    rows_to_quaternion,
    rows_transposed,
)
from kinematics.targets import BodyTargets, Pose


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    return quaternion_to_matrix(axis_angle_to_quaternion(rng.standard_normal(3), rng.uniform(-np.pi, np.pi)))


def test_rows_compose_as_numpy_matrices_do() -> None:
    rng = np.random.default_rng(0)
    for _ in range(200):
        a, b, v = random_rotation(rng), random_rotation(rng), rng.standard_normal(3)
        ra, rb = as_rows(a), as_rows(b)
        np.testing.assert_allclose(np.reshape(rows_multiply(ra, rb), (3, 3)), a @ b, rtol=0, atol=1e-15)
        np.testing.assert_array_equal(np.reshape(rows_transposed(ra), (3, 3)), a.T)
        np.testing.assert_allclose(rows_apply(ra, v.tolist()), a @ v, rtol=0, atol=1e-15)
        np.testing.assert_array_equal(rows_to_quaternion(ra), matrix_to_quaternion(a))
        q = axis_angle_to_quaternion(rng.standard_normal(3), rng.uniform(-np.pi, np.pi))
        np.testing.assert_array_equal(np.reshape(quaternion_to_rows(q), (3, 3)), quaternion_to_matrix(q))


def test_a_matrix_that_is_no_rotation_is_refused_as_before() -> None:
    for bad in (np.diag([1.0, 1.0, -1.0]), 2 * np.eye(3), np.full((3, 3), np.nan)):
        with pytest.raises(InvalidTargetError) as new:
            rows_to_quaternion(as_rows(bad))
        with pytest.raises(InvalidTargetError) as old:
            matrix_to_quaternion(bad)
        assert str(new.value) == str(old.value)


@pytest.mark.parametrize(
    "value",
    [
        np.array([1.0, 2.0, 3.0]),
        (1.0, 2.0, 3.0),
        [1.0, -0.0, 3e300],
        [1, 2, 3],
        (1.0, 2, 3.0),
        np.array([1, 2, 3]),
        np.array([1.0, 2.0, 3.0], dtype=np.float32),
        np.array([1.0, 2.0, 3.0]).astype(">f8"),
        np.array([[1.0, 2.0, 3.0]]),
        [1.0, 2.0],
        (1.0, 2.0, 3.0, 4.0),
        [np.nan, 1.0, 2.0],
        (np.inf, 1.0, 2.0),
        [1e308, 1e308, 1.0],
        np.array([1.0, np.nan, 2.0]),
        "abc",
        None,
        [[1.0], [2.0], [3.0]],
    ],
)
def test_as_floats_is_as_vector_in_floats(value: object) -> None:
    try:
        expected: object = as_vector(value, 3, "v").tolist()  # type: ignore[arg-type]
    except InvalidTargetError as exc:
        expected = ("error", str(exc))
    try:
        got: object = as_floats(value, 3, "v")  # type: ignore[arg-type]
        assert all(type(x) is float for x in got)  # type: ignore[attr-defined]
    except InvalidTargetError as exc:
        got = ("error", str(exc))
    assert got == expected


def test_poses_and_targets_hold_what_they_held() -> None:
    rng = np.random.default_rng(1)
    for _ in range(100):
        p = rng.standard_normal(3)
        q = axis_angle_to_quaternion(rng.standard_normal(3), rng.uniform(-3, 3)) * rng.uniform(0.95, 1.05)
        pose = Pose.make(p, q)
        np.testing.assert_array_equal(pose.position, p)
        unit = q / np.linalg.norm(q)
        np.testing.assert_allclose(pose.orientation, unit if unit[3] >= 0 else -unit, rtol=0, atol=1e-12)
        assert not pose.position.flags.writeable and not pose.orientation.flags.writeable
        np.testing.assert_allclose(pose.as_matrix()[:3, :3], quaternion_to_matrix(q), rtol=0, atol=1e-12)
        assert not pose.as_matrix().flags.writeable
        targets = BodyTargets(head_orientation=q, left_hand=pose, ears=(0.1, -0.2))
        np.testing.assert_array_equal(targets.head_orientation, pose.orientation)
        np.testing.assert_allclose(targets.head_matrix, quaternion_to_matrix(q), rtol=0, atol=1e-12)
        assert targets.ears == (0.1, -0.2)
