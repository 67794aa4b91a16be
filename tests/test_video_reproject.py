"""Reprojection: a frame warped by a known rotation matches the frame rendered at the rotated pose.

The scene is a smooth texture on the sphere at infinity seen by an exact
pinhole camera, so a rotation about the camera centre is exactly the
homography K R K^-1; the error left is bilinear resampling.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from kinematics.rotations import axis_angle_to_quaternion, quaternion_multiply
from video.compensation import rotation_difference
from video.encoder import decode_jpeg
from video.errors import InvalidFrameError
from video.packet import Flags, parse_frame
from video.reproject import reproject, reprojection_homography
from video.sources import guess_intrinsics
from video.streamer import VideoStreamConfig
from video.trace import NeckTrace, NeckTraceConfig, ReplayConfig, SkyScene, replay_lockstep


def _valid_mask(intrinsics, q_diff) -> np.ndarray:
    ones = np.full((intrinsics.height, intrinsics.width), 255, np.uint8)
    warped = reproject(np.dstack([ones] * 3), intrinsics, q_diff)[..., 0]
    return cv2.erode((warped == 255).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0


@pytest.mark.parametrize(
    "axis, angle_deg",
    [([0, 0, 1], 12.0), ([0, 1, 0], -8.0), ([1, 0, 0], 10.0), ([0.3, -0.5, 0.8], 15.0)],
)
def test_warp_by_a_known_rotation_matches_the_render_at_the_rotated_pose(axis, angle_deg) -> None:
    scene = SkyScene(seed=3)
    k = guess_intrinsics(240, 180, 70.0)
    q_cam = axis_angle_to_quaternion([0.2, 0.1, 1.0], 0.3)  # where the camera looked at capture
    q_head = quaternion_multiply(q_cam, axis_angle_to_quaternion(axis, math.radians(angle_deg)))  # where the operator looks
    captured = scene.render(q_cam, k)
    truth = scene.render(q_head, k)  # what a head-locked screen must show
    q_diff = rotation_difference(q_head, q_cam)
    warped = reproject(captured, k, q_diff)
    mask = _valid_mask(k, q_diff)
    assert mask.mean() > 0.5
    err = np.abs(warped.astype(np.int16) - truth.astype(np.int16))[mask]
    assert err.mean() < 1.5  # grey levels
    assert np.percentile(err, 99.9) < 10
    # Without the warp the head-locked picture is far off (the test can tell).
    raw = np.abs(captured.astype(np.int16) - truth.astype(np.int16))[mask]
    assert raw.mean() > 10 * err.mean()


def test_identity_and_bad_input() -> None:
    k = guess_intrinsics(64, 48, 60.0)
    assert np.allclose(reprojection_homography(k, [0, 0, 0, 1.0]), np.eye(3))
    img = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    assert np.array_equal(reproject(img, k, [0, 0, 0, 1.0]), img)
    with pytest.raises(InvalidFrameError, match="intrinsics"):
        reproject(img[:40], k, [0, 0, 0, 1.0])
    with pytest.raises(InvalidFrameError, match="empty"):
        reproject(np.zeros((0, 0, 3), np.uint8), k, [0, 0, 0, 1.0])


def test_a_yaw_lag_shifts_the_picture_the_right_way() -> None:
    # The operator looks 10 deg further left than the camera did: on a head-locked screen the
    # captured picture must move right (what the camera saw is to the operator's right).
    k = guess_intrinsics(200, 100, 60.0)
    img = np.zeros((100, 200, 3), np.uint8)
    img[:, 95:105] = 255  # a bright column at the centre
    q_diff = rotation_difference(axis_angle_to_quaternion([0, 0, 1], math.radians(10)), [0, 0, 0, 1.0])
    col = reproject(img, k, q_diff)[50, :, 0].astype(float)
    centre = float((col * np.arange(200)).sum() / col.sum())
    assert centre == pytest.approx(99.5 + k.fx * math.tan(math.radians(10)), abs=1.0)


def test_streamed_reprojected_frames_show_what_the_operator_head_would_see(description) -> None:
    trace = NeckTrace(description, NeckTraceConfig(duration_s=3.0, seed=1))
    scene = SkyScene(seed=2)
    r = replay_lockstep(
        trace,
        ReplayConfig(image_width=160, image_height=120, stream=VideoStreamConfig(reproject=True), start_s=1.0),
        scene=scene,
    )
    assert r.packets
    checked = 0
    for data in r.packets[::6]:
        p = parse_frame(data)
        assert p.header.flags & Flags.REPROJECTED
        image = decode_jpeg(p.payload)
        # A head-locked screen shows this image at the operator head orientation the server used.
        truth = scene.render(p.header.q_operator, p.header.intrinsics)
        mask = _valid_mask(p.header.intrinsics, p.header.q_diff)
        err = np.abs(image.astype(np.int16) - truth.astype(np.int16))[mask]
        assert err.mean() < 4.0  # JPEG (quality 80) + resampling
        checked += 1
    assert checked >= 5
