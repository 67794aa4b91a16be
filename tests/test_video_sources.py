"""Frame sources: a camera that disappears and comes back, a real video file, corrupt JPEGs, a backend camera."""

from __future__ import annotations

import threading
import time

import cv2
import numpy as np
import pytest

from drivers.testing import wait_for
from kinematics.robot_interface import CameraFrame
from video.encoder import EncoderConfig, JpegEncoder, decode_jpeg
from video.errors import DecodeError
from video.sources import (
    BackendFrameSource,
    CompressedFrameSource,
    FrameSource,
    OpenCVFrameSource,
    OpenCVSourceConfig,
    PushFrameSource,
    guess_intrinsics,
)


class FakeCamera:
    """A VideoCapture stand-in: ``plugged`` decides whether it opens and whether grab() works."""

    def __init__(self, world: dict) -> None:
        self.world = world
        self.opened = world["plugged"]
        self.n = 0

    def isOpened(self) -> bool:
        return self.opened

    def set(self, prop, value) -> bool:
        return True

    def get(self, prop) -> float:
        return 0.0

    def grab(self) -> bool:
        time.sleep(0.002)
        if not self.world["plugged"]:
            self.opened = False
            return False
        return True

    def retrieve(self):
        self.n += 1
        if self.world.get("empty"):
            return True, np.zeros((0, 0, 3), np.uint8)
        return True, np.full((24, 32, 3), self.n % 256, np.uint8)

    def release(self) -> None:
        self.opened = False


def test_protocol_is_implemented_by_every_source() -> None:
    for src in (PushFrameSource(), CompressedFrameSource(), OpenCVFrameSource(OpenCVSourceConfig(uri=0), capture_factory=lambda *a: None)):
        assert isinstance(src, FrameSource)


def test_a_camera_that_disappears_gives_a_clear_error_and_the_source_recovers() -> None:
    world = {"plugged": True}
    opens = []

    def factory(uri, api):
        cam = FakeCamera(world)
        opens.append(cam)
        return cam

    src = OpenCVFrameSource(OpenCVSourceConfig(uri="/dev/video7", reconnect_s=0.02), capture_factory=factory)
    with src:
        first = src.wait_newer(None, 5.0)
        assert first is not None and first.image.shape == (24, 32, 3) and first.intrinsics.width == 32
        world["plugged"] = False
        assert wait_for(lambda: not src.stats().alive)
        stats = src.stats()
        assert "disappeared" in (stats.last_error or "")
        outage_frames = stats.frames
        world["plugged"] = True
        assert wait_for(lambda: src.stats().frames > outage_frames + 3)
        again = src.read_latest()
        assert again is not None and again.stamp_ns > first.stamp_ns and again.frame_id > first.frame_id
        s = src.stats()
        assert s.alive and s.reconnects >= 1 and s.errors >= 1
    assert len(opens) >= 2


def test_a_camera_that_never_opens_is_reported_not_raised() -> None:
    src = OpenCVFrameSource(OpenCVSourceConfig(uri="/nonexistent/camera.mp4", reconnect_s=0.02))
    with src:
        assert wait_for(lambda: src.stats().errors >= 2)
        assert src.read_latest() is None
        assert "cannot open" in (src.stats().last_error or "")
        assert not src.stats().alive


def test_empty_frames_are_counted_and_the_camera_reopened() -> None:
    world = {"plugged": True, "empty": True}
    opens = []
    src = OpenCVFrameSource(
        OpenCVSourceConfig(uri=5, reconnect_s=0.02, max_bad_frames=3), capture_factory=lambda u, a: opens.append(1) or FakeCamera(world)
    )
    with src:
        assert wait_for(lambda: len(opens) >= 2)
        assert "empty frame" in (src.stats().last_error or "") or "reopening" in (src.stats().last_error or "")
        world["empty"] = False
        assert src.wait_newer(None, 5.0) is not None


def test_a_real_video_file_plays_and_loops(tmp_path) -> None:
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 200, (64, 48))
    assert writer.isOpened()
    for i in range(6):
        writer.write(np.full((48, 64, 3), (i * 40, 0, 255 - i * 40), np.uint8))  # BGR
    writer.release()
    src = OpenCVFrameSource(OpenCVSourceConfig(uri=str(path), hfov_deg=60.0))
    with src:
        assert wait_for(lambda: src.stats().frames >= 14)  # more than the file has: it looped
        frame = src.read_latest()
        assert frame is not None and frame.image.shape == (48, 64, 3) and frame.image.dtype == np.uint8
        i = (frame.frame_id - 1) % 6  # which picture of the file this is
        r, g, b = (float(frame.image[..., c].mean()) for c in range(3))
        assert r == pytest.approx(255 - i * 40, abs=12) and b == pytest.approx(i * 40, abs=12) and g < 12  # RGB, not the file's BGR
        assert frame.intrinsics.fx == pytest.approx(guess_intrinsics(64, 48, 60.0).fx)
        assert src.stats().reconnects == 0  # a rewind is not a reconnect
    assert not src.stats().alive


def test_corrupt_jpeg_gives_a_clear_error_and_the_next_good_one_streams() -> None:
    k = guess_intrinsics(32, 24, 60.0)
    good = JpegEncoder(EncoderConfig(quality=90)).encode(np.full((24, 32, 3), 100, np.uint8))
    src = CompressedFrameSource()
    src.push(good, 1_000, k)
    f1 = src.wait_newer(None, 1.0)
    assert f1 is not None and f1.image.shape == (24, 32, 3)
    for bad, reason in (
        (good[: len(good) // 2], "truncated"),
        (b"not a jpeg at all", "not a JPEG"),
        (b"", "empty"),
        (good[:2] + b"\x00" * 50 + good[-2:], "corrupt"),
    ):
        src.push(bad, 2_000, k)
        assert src.wait_newer(f1.stamp_ns, 0.05) is None
        stats = src.stats()
        assert reason in (stats.last_error or ""), stats.last_error
        assert not stats.alive
        assert src.read_latest() is f1  # the last good frame, never a broken one
    src.push(good, 3_000, k)
    f2 = src.wait_newer(f1.stamp_ns, 1.0)
    assert f2 is not None and f2.stamp_ns == 3_000 and src.stats().alive
    with pytest.raises(DecodeError):
        decode_jpeg(good[:-10])


def test_push_source_is_latest_wins_and_wakes_a_waiter() -> None:
    src = PushFrameSource()
    k = guess_intrinsics(8, 8, 60.0)
    img = np.zeros((8, 8, 3), np.uint8)
    got = []
    t = threading.Thread(target=lambda: got.append(src.wait_newer(None, 5.0)))
    t.start()
    src.publish(CameraFrame(stamp_ns=1, image=img, camera="head", intrinsics=k, frame_id=1))
    t.join()
    assert got[0] is not None and got[0].frame_id == 1
    src.publish(CameraFrame(stamp_ns=2, image=img, camera="head", intrinsics=k, frame_id=2))
    src.publish(CameraFrame(stamp_ns=3, image=img, camera="head", intrinsics=k, frame_id=3))
    assert src.read_latest().frame_id == 3
    assert src.stats().superseded == 1


class FlakyBackend:
    """A backend whose camera raises for a while (a camera driver that died and restarts)."""

    def __init__(self) -> None:
        self.k = guess_intrinsics(16, 12, 60.0)
        self.n = 0
        self.broken = False

    def latest_frame(self, camera: str = "head"):
        if self.broken:
            raise RuntimeError("camera driver gone")
        self.n += 1
        return CameraFrame(stamp_ns=self.n * 1000, image=np.zeros((12, 16, 3), np.uint8), camera=camera, intrinsics=self.k, frame_id=self.n)


def test_backend_source_reports_a_failing_camera_and_recovers() -> None:
    backend = FlakyBackend()
    src = BackendFrameSource(backend, "head")  # type: ignore[arg-type]
    assert src.wait_newer(None, 1.0).frame_id == 1
    backend.broken = True
    assert src.wait_newer(1000, 0.02) is None
    assert "camera driver gone" in (src.stats().last_error or "")
    backend.broken = False
    assert src.wait_newer(1000, 1.0).frame_id == 2
