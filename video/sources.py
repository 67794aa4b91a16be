"""Frame sources: where camera frames come from, behind one small interface.

A :class:`FrameSource` hands over its newest frame (latest wins: a source
never queues) as a :class:`~kinematics.robot_interface.CameraFrame` (RGB,
``stamp_ns`` = capture time on the process's monotonic clock, intrinsics of
the image, increasing ``frame_id``). Sources never raise for what a camera
does: a camera that cannot be opened, disappears or delivers garbage is
reported by :meth:`FrameSource.stats` (``last_error``, counters, ``alive``)
and the source keeps trying.

Implemented:

* :class:`BackendFrameSource`: a robot backend's camera (the MuJoCo
  stand-in's head camera, or any :class:`~kinematics.robot_interface.RobotBackend`).
* :class:`OpenCVFrameSource`: ``cv2.VideoCapture`` on a device index, a
  file or a URL, read in its own thread, reconnecting when it disappears.
* :class:`CompressedFrameSource`: pushed compressed (JPEG) images, decoded
  in the consumer's thread. The Zenoh ``sensor_msgs/CompressedImage``
  source uses it: the video process's subscriber callback
  (``teleop_rt.video_process.WireInputs``) calls
  :meth:`CompressedFrameSource.push` with the JPEG bytes, the capture time
  (``header.stamp`` converted to monotonic) and the camera's intrinsics.
* :class:`PushFrameSource`: frames pushed by the owner (tests, benchmarks,
  custom cameras).
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import cv2
import numpy as np

from kinematics.robot_interface import CameraFrame, CameraIntrinsics, RobotBackend
from video.encoder import decode_jpeg, scale_intrinsics
from video.errors import DecodeError, VideoConfigError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SourceStats:
    """A snapshot of a source's health.

    Attributes:
        name: the source's name.
        alive: delivering (or able to deliver) frames now.
        frames: frames published.
        superseded: frames replaced by a newer one before anyone read them.
        errors: failures (open, read, decode, empty frames).
        reconnects: times the camera was (re)opened after a failure.
        last_error: the newest failure, for humans; None when there was none.
    """

    name: str
    alive: bool
    frames: int
    superseded: int
    errors: int
    reconnects: int
    last_error: str | None


@runtime_checkable
class FrameSource(Protocol):
    """What the streamer reads frames from."""

    name: str

    def start(self) -> None:
        """Start the source's thread, if it has one; idempotent."""

    def stop(self) -> None:
        """Stop it (bounded); idempotent."""

    def read_latest(self) -> CameraFrame | None:
        """The newest frame, or None if there is none; never blocks."""

    def wait_newer(self, after_stamp_ns: int | None, timeout_s: float) -> CameraFrame | None:
        """The newest frame with ``stamp_ns > after_stamp_ns``, waiting up to ``timeout_s`` for one; None on timeout."""

    def stats(self) -> SourceStats:
        """Health and counters."""


class PushFrameSource:
    """A one-slot, latest-wins mailbox of frames with a condition to wait on."""

    def __init__(self, name: str = "push") -> None:
        self.name = name
        self._cond = threading.Condition()
        self._frame: CameraFrame | None = None
        self._unread = False
        self._frames = 0
        self._superseded = 0
        self._errors = 0
        self._reconnects = 0
        self._last_error: str | None = None
        self._alive = True

    def start(self) -> None:
        """Nothing to start."""

    def stop(self) -> None:
        """Nothing to stop."""

    def publish(self, frame: CameraFrame) -> None:
        """Make ``frame`` the newest (an unread older one is dropped and counted)."""
        with self._cond:
            if self._unread:
                self._superseded += 1
            self._frame = frame
            self._unread = True
            self._frames += 1
            self._cond.notify_all()

    def record_error(self, message: str, alive: bool | None = None) -> None:
        """Note a failure (shown by :meth:`stats`)."""
        with self._cond:
            self._errors += 1
            self._last_error = message
            if alive is not None:
                self._alive = alive

    def _set_alive(self, alive: bool) -> None:
        with self._cond:
            self._alive = alive

    def read_latest(self) -> CameraFrame | None:
        """The newest frame (None before the first)."""
        with self._cond:
            self._unread = False
            return self._frame

    def wait_newer(self, after_stamp_ns: int | None, timeout_s: float) -> CameraFrame | None:
        """Block until a frame newer than ``after_stamp_ns`` is there (or ``timeout_s`` passes)."""
        deadline = time.monotonic() + max(0.0, timeout_s)
        with self._cond:
            while True:
                f = self._frame
                if f is not None and (after_stamp_ns is None or f.stamp_ns > after_stamp_ns):
                    self._unread = False
                    return f
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._cond.wait(remaining)

    def stats(self) -> SourceStats:
        """Counters and health."""
        with self._cond:
            return SourceStats(self.name, self._alive, self._frames, self._superseded, self._errors, self._reconnects, self._last_error)


class BackendFrameSource:
    """A robot backend's camera (``backend.latest_frame(camera)``), e.g. the stand-in's head camera.

    The backend keeps its own latest-wins slot; this source polls it, near
    the expected arrival of the next frame (learnt from the arrival
    intervals), at ``poll_s``: a frame waits at most ``poll_s`` for the
    streamer. A camera whose frames stop for ``stale_after_s`` is reported
    not alive (and alive again with the next frame).
    """

    def __init__(self, backend: RobotBackend, camera: str = "head", poll_s: float = 0.001, stale_after_s: float = 1.0) -> None:
        if not (isinstance(poll_s, (int, float)) and 0 < poll_s <= 0.1):
            raise VideoConfigError("poll_s", f"must be in (0, 0.1], got {poll_s!r}")
        self.name = f"backend:{camera}"
        self.backend = backend
        self.camera = camera
        self.poll_s = float(poll_s)
        self.stale_after_ns = int(stale_after_s * 1e9)
        self._last_stamp: int | None = None
        self._last_arrival_ns: int | None = None
        self._period_ns: float | None = None
        self._frames = 0
        self._errors = 0
        self._last_error: str | None = None
        self._skipped = 0

    def start(self) -> None:
        """The backend runs its camera."""

    def stop(self) -> None:
        """The backend runs its camera."""

    def _read(self) -> CameraFrame | None:
        try:
            frame = self.backend.latest_frame(self.camera)
        except Exception as exc:  # a backend's camera failing is a source error, not a crash
            self._errors += 1
            self._last_error = f"latest_frame({self.camera!r}) failed: {type(exc).__name__}: {exc}"
            return None
        if frame is not None and frame.stamp_ns != self._last_stamp:
            now = time.monotonic_ns()
            if self._last_stamp is not None and self._last_arrival_ns is not None:
                interval = now - self._last_arrival_ns
                self._period_ns = interval if self._period_ns is None else 0.8 * self._period_ns + 0.2 * interval
            self._last_stamp = frame.stamp_ns
            self._last_arrival_ns = now
            self._frames += 1
        return frame

    def read_latest(self) -> CameraFrame | None:
        """The backend's newest frame of this camera."""
        return self._read()

    def wait_newer(self, after_stamp_ns: int | None, timeout_s: float) -> CameraFrame | None:
        """Poll until a newer frame is there; sleeps through most of the expected frame interval."""
        deadline = time.monotonic_ns() + int(max(0.0, timeout_s) * 1e9)
        while True:
            frame = self._read()
            if frame is not None and (after_stamp_ns is None or frame.stamp_ns > after_stamp_ns):
                return frame
            now = time.monotonic_ns()
            if now >= deadline:
                return None
            sleep_ns = int(self.poll_s * 1e9)
            if self._period_ns is not None and self._last_arrival_ns is not None:
                expected = self._last_arrival_ns + int(self._period_ns)
                if now < expected - 2_000_000:
                    sleep_ns = max(sleep_ns, expected - 2_000_000 - now)  # sleep through the interval, wake 2 ms early
                elif now > expected + self._period_ns:
                    sleep_ns = max(sleep_ns, min(10_000_000, int(self._period_ns) // 4))  # the camera is late: poll gently
            time.sleep(min(sleep_ns, deadline - now) * 1e-9)

    def stats(self) -> SourceStats:
        """Alive while frames keep coming (within ``stale_after_s``)."""
        arrival = self._last_arrival_ns
        alive = arrival is not None and time.monotonic_ns() - arrival < self.stale_after_ns
        error = self._last_error
        if arrival is not None and not alive:
            error = f"no new frame from {self.camera!r} for {(time.monotonic_ns() - arrival) / 1e9:.1f} s"
        dropped = getattr(self.backend, "dropped_frames", None)
        superseded = int(dropped(self.camera)) if callable(dropped) else 0
        return SourceStats(self.name, alive, self._frames, superseded, self._errors, 0, error)


#: The stand-in's head camera is a backend camera like any other.
SimFrameSource = BackendFrameSource


@dataclass(frozen=True)
class OpenCVSourceConfig:
    """An OpenCV camera.

    Attributes:
        uri: device index (``0``), file path or URL (``rtsp://...``, ``http://...mjpg``).
        camera: the frames' camera name.
        width, height, fps: asked of the device (``CAP_PROP_*``); None: its default. A device may give
            another size: the intrinsics are then scaled to what it gives.
        intrinsics: the calibrated pinhole model (at ``intrinsics.width`` x ``height``); None: a guess from ``hfov_deg``.
        hfov_deg: horizontal field of view used when no intrinsics are given (uncalibrated: compensation
            and reprojection are then only as good as this guess).
        reconnect_s: wait between attempts to (re)open a camera that failed.
        loop_file: a file restarts at its end instead of counting as a disappeared camera.
        pace_file: a file plays at its frame rate (``fps`` or its own), not as fast as it decodes.
        capture_latency_s: subtracted from the grab time to estimate the capture instant (exposure to
            ``grab()`` returning; measure it for your camera, 0 if unknown).
        max_bad_frames: consecutive empty/unreadable frames after which the camera is reopened.
        api_preference: OpenCV backend (``cv2.CAP_ANY``, ``cv2.CAP_V4L2``, ``cv2.CAP_FFMPEG``, ...).
    """

    uri: int | str = 0
    camera: str = "head"
    width: int | None = None
    height: int | None = None
    fps: float | None = None
    intrinsics: CameraIntrinsics | None = None
    hfov_deg: float = 70.0
    reconnect_s: float = 1.0
    loop_file: bool = True
    pace_file: bool = True
    capture_latency_s: float = 0.0
    max_bad_frames: int = 10
    api_preference: int = cv2.CAP_ANY

    def __post_init__(self) -> None:
        if not (isinstance(self.hfov_deg, (int, float)) and 1.0 <= self.hfov_deg <= 179.0):
            raise VideoConfigError("hfov_deg", f"must be in [1, 179], got {self.hfov_deg!r}")
        if not (isinstance(self.reconnect_s, (int, float)) and 0 < self.reconnect_s <= 60):
            raise VideoConfigError("reconnect_s", f"must be in (0, 60], got {self.reconnect_s!r}")
        if self.fps is not None and not (isinstance(self.fps, (int, float)) and 0 < self.fps <= 1000):
            raise VideoConfigError("fps", f"must be in (0, 1000] or None, got {self.fps!r}")
        if not (isinstance(self.capture_latency_s, (int, float)) and 0 <= self.capture_latency_s < 1):
            raise VideoConfigError("capture_latency_s", f"must be in [0, 1), got {self.capture_latency_s!r}")


def guess_intrinsics(width: int, height: int, hfov_deg: float) -> CameraIntrinsics:
    """Square pixels, centred principal point, ``fx = (width / 2) / tan(hfov / 2)``."""
    f = 0.5 * width / math.tan(0.5 * math.radians(hfov_deg))
    return CameraIntrinsics(width=width, height=height, fx=f, fy=f, cx=0.5 * (width - 1), cy=0.5 * (height - 1))


class OpenCVFrameSource(PushFrameSource):
    """``cv2.VideoCapture`` read in its own thread into a latest-wins slot, reopened when it fails.

    The capture time is the monotonic time ``grab()`` returned, minus
    ``capture_latency_s``. Frames are converted BGR -> RGB.
    """

    def __init__(
        self, config: OpenCVSourceConfig | None = None, capture_factory: Callable[..., Any] | None = None, join_timeout_s: float = 2.0
    ) -> None:
        """Args:
        config: the camera.
        capture_factory: ``(uri, api_preference) -> VideoCapture-like`` (tests pass a fake); default ``cv2.VideoCapture``.
        join_timeout_s: how long :meth:`stop` waits for the thread (an open of a dead URL can block longer: the
            thread is a daemon and ends when the open returns).
        """
        self.config = config or OpenCVSourceConfig()
        super().__init__(name=f"opencv:{self.config.uri}")
        self._factory = capture_factory or (lambda uri, api: cv2.VideoCapture(uri, api))
        self._join_timeout_s = join_timeout_s
        self._stop_event = threading.Event()
        self._thread: threading.Thread | None = None
        self._id = 0
        self._is_file = isinstance(self.config.uri, str) and os.path.isfile(self.config.uri)
        self._set_alive(False)

    def start(self) -> None:
        """Start the capture thread; idempotent."""
        if self._thread is not None and self._thread.is_alive():
            return
        self._stop_event.clear()
        self._thread = threading.Thread(target=self._run, name=f"video-capture-{self.config.camera}", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the capture thread (bounded by ``join_timeout_s``); idempotent."""
        self._stop_event.set()
        if self._thread is not None:
            self._thread.join(self._join_timeout_s)
            if self._thread.is_alive():
                log.warning("%s: capture thread still blocked after %.1f s (left as a daemon)", self.name, self._join_timeout_s)
            self._thread = None

    def __enter__(self) -> OpenCVFrameSource:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --- the capture thread ----------------------------------------------------------------------

    def _open(self) -> Any | None:
        c = self.config
        try:
            cap = self._factory(c.uri, c.api_preference)
        except Exception as exc:
            self.record_error(f"cannot open camera {c.uri!r}: {type(exc).__name__}: {exc}", alive=False)
            return None
        if cap is None or not cap.isOpened():
            self.record_error(f"cannot open camera {c.uri!r} (VideoCapture.isOpened() is False)", alive=False)
            if cap is not None:
                cap.release()
            return None
        for prop, value in ((cv2.CAP_PROP_FRAME_WIDTH, c.width), (cv2.CAP_PROP_FRAME_HEIGHT, c.height), (cv2.CAP_PROP_FPS, c.fps)):
            if value is not None and not self._is_file:
                cap.set(prop, float(value))
        return cap

    def _intrinsics(self, width: int, height: int) -> CameraIntrinsics:
        k = self.config.intrinsics
        if k is None:
            return guess_intrinsics(width, height, self.config.hfov_deg)
        if (k.width, k.height) == (width, height):
            return k
        return scale_intrinsics(k, width, height)

    def _run(self) -> None:
        c = self.config
        cap = None
        opened_once = False
        rewind = False
        bad = 0
        period_s = None
        next_s = time.monotonic()
        try:
            while not self._stop_event.is_set():
                if cap is None:
                    cap = self._open()
                    if cap is None:
                        self._stop_event.wait(c.reconnect_s)
                        continue
                    if opened_once and not rewind:
                        with self._cond:
                            self._reconnects += 1
                    opened_once, rewind = True, False
                    bad = 0
                    if self._is_file and c.pace_file:
                        fps = c.fps or float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
                        period_s = 1.0 / fps if 0 < fps <= 1000 else 1.0 / 30.0
                        next_s = time.monotonic()
                if not cap.grab():
                    if self._is_file and c.loop_file and self._frames > 0:
                        cap.release()
                        cap, rewind = None, True  # a file's rewind is not a reconnect
                        continue
                    self.record_error(f"camera {c.uri!r} disappeared (grab() failed); reconnecting every {c.reconnect_s:g} s", alive=False)
                    cap.release()
                    cap = None
                    self._stop_event.wait(c.reconnect_s)
                    continue
                stamp = time.monotonic_ns() - int(c.capture_latency_s * 1e9)
                ok, image = cap.retrieve()
                if not ok or image is None or getattr(image, "size", 0) == 0:
                    bad += 1
                    self.record_error(f"camera {c.uri!r} gave an empty frame ({bad} in a row)")
                    if bad >= c.max_bad_frames:
                        self.record_error(f"camera {c.uri!r}: {bad} empty frames in a row; reopening", alive=False)
                        cap.release()
                        cap = None
                    continue
                rgb = self._to_rgb(image)
                if rgb is None:
                    bad += 1
                    continue
                bad = 0
                self._id += 1
                h, w = rgb.shape[:2]
                rgb.setflags(write=False)
                self._set_alive(True)
                self.publish(CameraFrame(stamp_ns=stamp, image=rgb, camera=c.camera, intrinsics=self._intrinsics(w, h), frame_id=self._id))
                if period_s is not None:
                    next_s += period_s
                    delay = next_s - time.monotonic()
                    if delay < -period_s:
                        next_s = time.monotonic()
                    elif delay > 0:
                        self._stop_event.wait(delay)
        except Exception as exc:  # never die silently: report and end (stats shows it)
            self.record_error(f"capture thread failed: {type(exc).__name__}: {exc}", alive=False)
            log.exception("%s: capture thread failed", self.name)
        finally:
            if cap is not None:
                cap.release()
            self._set_alive(False)

    def _to_rgb(self, image: Any) -> np.ndarray | None:
        arr = np.asarray(image)
        try:
            if arr.ndim == 2:
                return cv2.cvtColor(arr, cv2.COLOR_GRAY2RGB)
            if arr.ndim == 3 and arr.shape[2] == 3:
                return cv2.cvtColor(arr, cv2.COLOR_BGR2RGB)
            if arr.ndim == 3 and arr.shape[2] == 4:
                return cv2.cvtColor(arr, cv2.COLOR_BGRA2RGB)
        except cv2.error as exc:
            self.record_error(f"camera {self.config.uri!r}: unusable frame: {exc}")
            return None
        self.record_error(f"camera {self.config.uri!r}: unusable frame of shape {arr.shape} {arr.dtype}")
        return None


class CompressedFrameSource:
    """JPEG images pushed by a subscriber, decoded lazily (in the consumer's thread, latest wins).

    The Zenoh ``sensor_msgs/CompressedImage`` source will be a subscriber
    calling :meth:`push`; a corrupt image is reported (``stats().last_error``,
    counted) and skipped, and the next good one streams again.
    """

    def __init__(self, name: str = "compressed", camera: str = "head") -> None:
        self.name = name
        self.camera = camera
        self._cond = threading.Condition()
        self._pending: tuple[bytes, int, CameraIntrinsics, int] | None = None
        self._frame: CameraFrame | None = None
        self._id = 0
        self._pushed = 0
        self._superseded = 0
        self._errors = 0
        self._last_error: str | None = None
        self._last_ok = True

    def start(self) -> None:
        """Nothing to start (the subscriber pushes)."""

    def stop(self) -> None:
        """Nothing to stop."""

    def push(self, data: bytes, stamp_ns: int, intrinsics: CameraIntrinsics, frame_id: int | None = None) -> None:
        """Hand over one compressed image (capture time on the monotonic clock); never blocks, never decodes."""
        with self._cond:
            if self._pending is not None:
                self._superseded += 1
            if frame_id is None:
                self._id += 1
                frame_id = self._id
            self._pending = (bytes(data), int(stamp_ns), intrinsics, int(frame_id))
            self._pushed += 1
            self._cond.notify_all()

    def _decode_pending(self) -> None:
        """Decode the pending image, if any (the caller holds no lock)."""
        with self._cond:
            pending, self._pending = self._pending, None
        if pending is None:
            return
        data, stamp, intrinsics, frame_id = pending
        try:
            image = decode_jpeg(data)
        except DecodeError as exc:
            with self._cond:
                self._errors += 1
                self._last_error = f"frame {frame_id}: {exc}"
                self._last_ok = False
            return
        h, w = image.shape[:2]
        if (intrinsics.width, intrinsics.height) != (w, h):
            intrinsics = scale_intrinsics(intrinsics, w, h)
        image.setflags(write=False)
        with self._cond:
            self._frame = CameraFrame(stamp_ns=stamp, image=image, camera=self.camera, intrinsics=intrinsics, frame_id=frame_id)
            self._last_ok = True

    def read_latest(self) -> CameraFrame | None:
        """The newest decodable frame."""
        self._decode_pending()
        with self._cond:
            return self._frame

    def wait_newer(self, after_stamp_ns: int | None, timeout_s: float) -> CameraFrame | None:
        """Wait for a push, decode it; None on timeout or when the newest push was corrupt."""
        deadline = time.monotonic() + max(0.0, timeout_s)
        while True:
            with self._cond:
                f = self._frame
                if f is not None and (after_stamp_ns is None or f.stamp_ns > after_stamp_ns):
                    return f
                while self._pending is None:
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        return None
                    self._cond.wait(remaining)
            self._decode_pending()

    def stats(self) -> SourceStats:
        """Counters and health (not alive while the newest image was corrupt)."""
        with self._cond:
            return SourceStats(self.name, self._last_ok, self._pushed, self._superseded, self._errors, 0, self._last_error)
