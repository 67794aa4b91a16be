"""An OpenCV camera as a driver process (``teleop-rt driver camera``).

A :class:`CameraCapture` thread reads frames from ``cv2.VideoCapture`` (a
device index such as ``0``, a video file, or a URL such as
``rtsp://...``), stamps each with its capture time (the moment ``read``
returned, on the realtime clock of the wire), scales it to the configured
resolution, encodes it as JPEG and publishes a ``sensor_msgs/CompressedImage``
on ``<ns>/<camera>/image_raw/compressed`` (attachment: frame number, send
time), at most ``fps`` frames per second, plus a ``sensor_msgs/CameraInfo``
on ``<ns>/<camera>/camera_info`` per frame when intrinsics are configured.

Failures never stop the driver: a source that does not open, a read that
fails (a camera unplugged, a stream dropped) or frames that are empty,
zero-size or not an image are logged, counted (``open_failures``,
``read_failures``, ``corrupt_frames``) and answered by releasing the
capture and reopening it after a backoff that doubles from
``reconnect_min_s`` to ``reconnect_max_s`` (reset by the first good frame).
Until frames flow again the status reports ``device_ok: false`` with the
last error. A file source (a path that exists, or did at start) is played
paced at ``fps`` and rewound at its end (``loop``; counted as ``rewinds``).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from drivers.imaging import encode_jpeg
from drivers.node import DriverNode, NodeConfig
from drivers.protocol import Attachment, encode_camera_info, encode_compressed_image

log = logging.getLogger(__name__)

CORRUPT_FRAMES_BEFORE_RECONNECT = 5


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics [px] at the *published* resolution."""

    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def parse(cls, text: str) -> Intrinsics:
        """``"fx,fy,cx,cy"``."""
        parts = [p for p in text.split(",") if p.strip()]
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise ValueError(f"intrinsics must be 'fx,fy,cx,cy' numbers, got {text!r}") from None
        if len(values) != 4 or not all(np.isfinite(values)) or values[0] <= 0 or values[1] <= 0:
            raise ValueError(f"intrinsics must be 'fx,fy,cx,cy' with fx, fy > 0, got {text!r}")
        return cls(*values)


@dataclass(frozen=True)
class CameraConfig:
    """One camera.

    ``source``: a device index (int, or a string of digits), a file path or a URL.
    ``width``/``height``: the published resolution (None: as captured; both or neither); a device is
    also asked for it. ``intrinsics``: at the published resolution; None publishes no CameraInfo.
    """

    node: NodeConfig = field(default_factory=lambda: NodeConfig(name="camera"))
    camera: str = "head"
    source: int | str = 0
    width: int | None = None
    height: int | None = None
    fps: float = 30.0
    jpeg_quality: int = 80
    frame_id: str = ""  # default "<camera>_camera_optical"
    intrinsics: Intrinsics | None = None
    loop: bool = True  # rewind a file source at its end
    reconnect_min_s: float = 0.1
    reconnect_max_s: float = 5.0
    stale_s: float = 1.0  # no good frame for this long (while open) -> unhealthy

    @property
    def size(self) -> tuple[int, int] | None:
        """(width, height) published, None: as captured."""
        return None if self.width is None or self.height is None else (self.width, self.height)

    def __post_init__(self) -> None:
        if (self.width is None) != (self.height is None):
            raise ValueError("give both width and height, or neither")
        if self.width is not None and (self.width <= 0 or self.height is None or self.height <= 0):
            raise ValueError(f"width and height must be > 0, got {self.width}x{self.height}")
        if not self.fps > 0:
            raise ValueError(f"fps must be > 0, got {self.fps}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in [1, 100], got {self.jpeg_quality}")
        if not 0 < self.reconnect_min_s <= self.reconnect_max_s:
            raise ValueError("need 0 < reconnect_min_s <= reconnect_max_s")
        if not self.camera or any(c in self.camera for c in "/*$?#@ "):
            raise ValueError(f"camera name must be one key chunk, got {self.camera!r}")

    @property
    def device_index(self) -> int | None:
        if isinstance(self.source, int):
            return self.source
        return int(self.source) if self.source.isdigit() else None


class CameraCapture:
    """The capture thread: open, read, stamp, scale, encode, publish; reconnect on failure."""

    def __init__(self, node: DriverNode, config: CameraConfig) -> None:
        self.node = node
        self.config = config
        self.frame_id = config.frame_id or f"{config.camera}_camera_optical"
        self._image_pub = node.publisher(node.keys.image(config.camera), express=False)
        self._info_pub = node.publisher(node.keys.camera_info(config.camera), express=False) if config.intrinsics is not None else None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._open = False
        self._last_good_ns = 0
        self._error = "not started"
        self._seq = 0
        src = config.source
        self._is_file = config.device_index is None and isinstance(src, str) and "://" not in src
        for what in ("frames_captured", "frames_published", "open_failures", "read_failures", "corrupt_frames", "reconnects", "rewinds"):
            node.count(what, 0)

    # --- life cycle -------------------------------------------------------------------------

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name=f"{self.node.config.name}-capture", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)

    def health(self) -> tuple[bool, str]:
        with self._lock:
            fresh = self._open and self._last_good_ns > 0 and time.monotonic_ns() - self._last_good_ns < self.config.stale_s * 1e9
            src = f"{self.config.camera} <- {self.config.source!r}"
            return (True, f"{src}: streaming") if fresh else (False, f"{src}: {self._error}")

    def _fail(self, counter: str, message: str) -> None:
        with self._lock:
            self._error = message
        self.node.count(counter)
        log.error("camera %s (%r): %s", self.config.camera, self.config.source, message)

    # --- the thread -------------------------------------------------------------------------

    def _open_capture(self) -> Any:
        cfg = self.config
        index = cfg.device_index
        if self._is_file and not os.path.exists(str(cfg.source)):
            self._fail("open_failures", f"no such file: {cfg.source}")
            return None
        cap = cv2.VideoCapture(index if index is not None else str(cfg.source))
        if not cap.isOpened():
            cap.release()
            self._fail("open_failures", "cannot open the source (unplugged, busy, unreadable or unsupported)")
            return None
        if index is not None and cfg.size is not None:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, cfg.size[0])
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, cfg.size[1])
        if index is not None:
            cap.set(cv2.CAP_PROP_FPS, cfg.fps)
        return cap

    def _run(self) -> None:
        cfg = self.config
        backoff = cfg.reconnect_min_s
        first = True
        while not self._stop.is_set():
            cap = self._open_capture()
            if cap is not None:
                if not first:
                    self.node.count("reconnects")  # opened again after a failure
                with self._lock:
                    self._open, self._error = True, "opened, no frame yet"
                try:
                    if self._serve(cap):
                        backoff = cfg.reconnect_min_s  # frames flowed: start the backoff over
                finally:
                    cap.release()
                    with self._lock:
                        self._open = False
            first = False
            if self._stop.wait(backoff):
                break
            backoff = min(2.0 * backoff, cfg.reconnect_max_s)

    def _serve(self, cap: Any) -> bool:
        """Read and publish until a failure (returns whether any good frame came) or stop."""
        cfg = self.config
        period_ns = int(1e9 / cfg.fps)
        next_pub_ns = 0
        good = False
        corrupt_run = 0
        rewound = False
        while not self._stop.is_set():
            if self._is_file:  # pace a file at fps (a device paces itself)
                wait = (next_pub_ns - time.monotonic_ns()) * 1e-9
                if wait > 0 and self._stop.wait(wait):
                    return good
            try:
                ok, frame = cap.read()
            except cv2.error as exc:
                ok, frame = False, None
                log.debug("read raised %s", exc)
            t_ns = time.monotonic_ns()
            if not ok:
                if self._is_file and cfg.loop and good and not rewound:
                    rewound = True
                    self.node.count("rewinds")
                    cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                    continue
                self._fail("read_failures", "read failed (camera gone, stream ended or file unreadable): reconnecting")
                return good
            if frame is None or not isinstance(frame, np.ndarray) or frame.size == 0 or frame.ndim not in (2, 3) or frame.dtype != np.uint8:
                corrupt_run += 1
                self._fail("corrupt_frames", f"corrupt frame ({None if frame is None else getattr(frame, 'shape', type(frame))})")
                if corrupt_run >= CORRUPT_FRAMES_BEFORE_RECONNECT:
                    self._fail("read_failures", f"{corrupt_run} corrupt frames in a row: reconnecting")
                    return good
                continue
            corrupt_run, rewound, good = 0, False, True
            self.node.count("frames_captured")
            with self._lock:
                self._last_good_ns = t_ns
                self._error = ""
            if not self._is_file and t_ns < next_pub_ns - period_ns // 4:
                continue  # the device is faster than fps: drop (a quarter period of slack for jitter)
            late = next_pub_ns == 0 or next_pub_ns + period_ns <= t_ns
            next_pub_ns = t_ns + period_ns if late else next_pub_ns + period_ns
            self._publish(frame, t_ns)
        return good

    def _publish(self, frame: np.ndarray, t_ns: int) -> None:
        cfg = self.config
        if frame.ndim == 2:
            frame = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
        elif frame.shape[2] == 4:
            frame = cv2.cvtColor(frame, cv2.COLOR_BGRA2BGR)
        if cfg.size is not None and (frame.shape[1], frame.shape[0]) != cfg.size:
            frame = cv2.resize(frame, cfg.size, interpolation=cv2.INTER_AREA)
        stamp = self.node.clock.to_wire(t_ns)
        jpeg = encode_jpeg(frame, cfg.jpeg_quality, rgb=False)
        self._seq += 1
        self._image_pub.put(encode_compressed_image(stamp, self.frame_id, jpeg), attachment=Attachment(self._seq, time.time_ns()).encode())
        if self._info_pub is not None and cfg.intrinsics is not None:
            k = cfg.intrinsics
            self._info_pub.put(encode_camera_info(stamp, self.frame_id, frame.shape[1], frame.shape[0], k.fx, k.fy, k.cx, k.cy))
        self.node.count("frames_published")


def build_camera_driver(session: Any, config: CameraConfig = CameraConfig()) -> DriverNode:
    """The camera as a :class:`DriverNode` (not started; the capture thread starts and stops with it)."""
    node = DriverNode(session, config.node)
    capture = CameraCapture(node, config)
    node.set_health(capture.health)
    node.on_start(capture.start)
    node.on_stop(capture.stop)
    return node
