"""Video over Zenoh: the stand-in driver process streams its head camera; the runtime's frame path reads it.

The frames come through ZenohBackend.latest_frame (CompressedImage + CameraInfo),
so video.BackendFrameSource and the capture-time orientation lookup work
unchanged on the Zenoh backend.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np
import pytest

from drivers.backend import ZenohBackend, ZenohBackendConfig
from drivers.testing import DriverProcess, free_port
from kinematics.description import RobotDescription
from video import BackendFrameSource, JointStateHistory


@pytest.fixture()
def zenoh_backend(description: RobotDescription) -> Iterator[ZenohBackend]:
    port = free_port()
    proc = DriverProcess(["sim", "--listen", f"tcp/127.0.0.1:{port}", "--cameras", "head"])
    backend = ZenohBackend(description, ZenohBackendConfig(connect=(f"tcp/127.0.0.1:{port}",)))
    try:
        proc.start()
        backend.connect()
        yield backend
    finally:
        backend.disconnect()
        proc.kill()


def test_head_camera_frames_arrive_with_capture_times_on_the_state_clock(
    description: RobotDescription, zenoh_backend: ZenohBackend
) -> None:
    history = JointStateHistory(description)
    source = BackendFrameSource(zenoh_backend, "head")
    deadline = time.monotonic() + 20
    frames = []
    while time.monotonic() < deadline and len(frames) < 5:
        state = zenoh_backend.read_state()
        if state is not None:
            history.append(state.stamp_ns, state.position)
        frame = source.read_latest()
        if frame is not None and (not frames or frame.frame_id != frames[-1].frame_id):
            frames.append(frame)
        time.sleep(0.005)
    assert len(frames) >= 5, "no head-camera frames over Zenoh"
    assert all(b.stamp_ns > a.stamp_ns and b.frame_id > a.frame_id for a, b in zip(frames, frames[1:]))
    last = frames[-1]
    assert last.image.ndim == 3 and last.image.shape[2] == 3 and last.image.std() > 1.0  # a real picture
    assert last.intrinsics.width == last.image.shape[1] and last.intrinsics.fx > 0
    # Capture times are on the same (monotonic) clock as the joint states: the orientation lookup works.
    q = history.head_camera_orientation_at(frames[-2].stamp_ns)
    assert q.shape == (4,) and np.isclose(np.linalg.norm(q), 1.0, atol=1e-6)
