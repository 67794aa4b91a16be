"""JointStateHistory: orientation at a past instant by FK + slerp, bounded ring, clear errors outside the window."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from kinematics.fk import ForwardKinematics
from kinematics.rotations import matrix_to_quaternion, quaternion_angle
from video.errors import HistoryError
from video.history import JointStateHistory


def neck_q(description, yaw: float, pitch: float = 0.0) -> np.ndarray:
    q = np.array(description.rest, dtype=np.float64)
    i = description.group_indices("neck")
    q[i[0]], q[i[1]] = yaw, pitch
    return q


def camera_quat(description, q) -> np.ndarray:
    fk = ForwardKinematics(description)
    return matrix_to_quaternion(fk.frame_transform(q, description.frames.head_camera)[:3, :3])


def test_orientation_is_fk_at_samples_and_slerp_between(description) -> None:
    h = JointStateHistory(description)
    h.append(1_000, neck_q(description, 0.0))
    h.append(2_000, neck_q(description, 0.4))
    assert quaternion_angle(h.head_camera_orientation_at(1_000), camera_quat(description, neck_q(description, 0.0))) < 1e-9
    assert quaternion_angle(h.head_camera_orientation_at(2_000), camera_quat(description, neck_q(description, 0.4))) < 1e-9
    # A pure yaw: the slerp at 1/4 is the yaw at 0.1 exactly.
    mid = h.orientation_at(1_250)
    assert mid.extrapolated_ns == 0
    assert quaternion_angle(mid.quaternion, camera_quat(description, neck_q(description, 0.1))) < 1e-9


def test_interpolates_at_the_capture_time_not_the_latest_state(description) -> None:
    h = JointStateHistory(description)
    for k in range(10):
        h.append(k * 4_000_000, neck_q(description, 0.006 * k))  # 1.5 rad/s
    q = h.head_camera_orientation_at(13_000_000)  # between samples 3 and 4
    assert quaternion_angle(q, camera_quat(description, neck_q(description, 0.006 * 3.25))) < 1e-9
    latest = h.latest_orientation()
    assert latest is not None and latest[0] == 36_000_000


def test_clear_errors_outside_the_window(description) -> None:
    h = JointStateHistory(description, max_gap_s=0.1, max_extrapolation_s=0.02)
    with pytest.raises(HistoryError, match="no joint state"):
        h.orientation_at(0)
    h.append(1_000_000_000, neck_q(description, 0.0))
    with pytest.raises(HistoryError, match="one joint state"):
        h.orientation_at(1_010_000_000)
    h.append(1_004_000_000, neck_q(description, 0.006))
    with pytest.raises(HistoryError, match="older than the history"):
        h.orientation_at(999_000_000)
    with pytest.raises(HistoryError, match="newer than the newest"):
        h.orientation_at(1_030_000_000)
    # Within the extrapolation bound: the same geodesic continued, and flagged.
    ext = h.orientation_at(1_008_000_000)
    assert ext.extrapolated_ns == 4_000_000
    assert quaternion_angle(ext.quaternion, camera_quat(description, neck_q(description, 0.012))) < 1e-6
    h.append(1_304_000_000, neck_q(description, 0.3))  # a 300 ms dropout
    with pytest.raises(HistoryError, match="gap"):
        h.orientation_at(1_100_000_000)


def test_ring_is_bounded_and_refuses_bad_samples(description) -> None:
    h = JointStateHistory(description, capacity=8)
    for k in range(20):
        assert h.append(k, neck_q(description, 0.01 * k))
    assert len(h) == 8
    assert h.window() == (12, 19)
    assert not h.append(19, neck_q(description, 0.0))  # a repeat
    assert not h.append(5, neck_q(description, 0.0))  # older
    assert h.out_of_order == 2
    bad = neck_q(description, 0.0)
    bad[0] = np.nan
    assert not h.append(30, bad)
    assert not h.append(31, np.zeros(3))
    assert h.invalid == 2
    # The wrapped ring still interpolates correctly.
    assert quaternion_angle(h.head_camera_orientation_at(15), camera_quat(description, neck_q(description, 0.15))) < 1e-9


def test_append_from_another_thread_while_querying(description) -> None:
    h = JointStateHistory(description, capacity=64)
    h.append(0, neck_q(description, 0.0))
    stop = threading.Event()

    def writer() -> None:
        k = 1
        while not stop.is_set() and k < 20_000:
            h.append(k * 1000, neck_q(description, 1e-5 * k))
            k += 1

    t = threading.Thread(target=writer)
    t.start()
    errors = 0
    try:
        for _ in range(300):
            w = h.window()
            assert w is not None
            try:
                q = h.head_camera_orientation_at((w[0] + w[1]) // 2)
                assert abs(np.linalg.norm(q) - 1) < 1e-9
            except HistoryError:
                errors += 1  # the window moved on between window() and the query: a clear error, never garbage
    finally:
        stop.set()
        t.join()
    assert errors < 300


def test_optical_mount_and_joints_that_turn_the_camera(description) -> None:
    h = JointStateHistory(description)
    C = h.optical_in_frame()
    assert np.allclose(C @ np.array([0, 0, 1.0]), [1, 0, 0])  # optical z = camera x (forward)
    assert np.allclose(C @ np.array([1.0, 0, 0]), [0, -1, 0])  # optical x = right = -y
    names = [description.joint_names[i] for i in h.joints_moving_frame()]
    assert set(names) == {"torso_yaw", "neck_yaw", "neck_pitch", "neck_roll"}
