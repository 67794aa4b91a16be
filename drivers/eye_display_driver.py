"""The robot's face display as a driver process (``teleop-rt driver eyes``), drawn with OpenCV.

Subscribes ``<ns>/eye_display/commands`` (12 values: the left eye's six
:class:`~kinematics.targets.EyeParams` in ``EyeParams.RANGES`` order, then
the right eye's). A command that does not decode, has another size or a
non-finite value is rejected as malformed; one with a value outside
``EyeParams.RANGES`` as out of limits. Rejected commands are counted and
never drawn.

Drawing (:func:`render_eyes`), as a viewer in front of the robot sees the
display, the same conventions as the MuJoCo stand-in's eyes
(``sim_backend/eyes.py``): the robot's left eye on the viewer's right; each
eye an ellipse ``half_width`` wide and ``half_height * scale`` high, rotated
by ``rotation`` (counter-clockwise as seen), moved by ``gaze_x`` (towards
the robot's left = the viewer's right) and ``gaze_y`` (up) over
``gaze_travel`` of its half of the screen; the lids are filled polygons in
the background colour, rotated with the eye, hiding what lies above the
upper edge (``upper_lid = -1`` brings it down to the centre) and below the
lower edge (``lower_lid = 1`` brings it up to the centre): both is a
closed eye.

Output (any combination): a JPEG ``CompressedImage`` on
``<ns>/eye_display/image_raw/compressed`` (``publish``), a PNG snapshot
``<snapshot_dir>/eye_display.png`` replaced atomically (``snapshot_dir``),
an OpenCV window (``window``; needs a GUI build of OpenCV and a display:
the headless build here refuses with a clear error at start). The image is
redrawn when the eyes change and re-sent at least every ``keepalive_s``.

Watchdog: no valid command for ``watchdog_s`` (the node's) -> ``on_timeout``:
``"hold"`` (the default: keep the last valid expression) or ``"neutral"``
(``EyeParams()`` for both eyes: open and centred); counted as
``watchdog_trips`` either way. The default is ``hold`` because the
runtime's loop publishes an expression only when it changes
(``teleop_rt/loop.py``), so silence is normal; ``neutral`` fits a sender
that repeats its commands faster than the timeout.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from drivers.imaging import encode_jpeg
from drivers.node import CommandRejected, DriverNode, NodeConfig
from drivers.protocol import Attachment, ProtocolError, decode_eye_params, encode_compressed_image
from kinematics.errors import InvalidTargetError
from kinematics.targets import EyeParams

log = logging.getLogger(__name__)

IMAGE_CAMERA = "eye_display"  # images on <ns>/eye_display/image_raw/compressed


@dataclass(frozen=True)
class EyeLook:
    """Geometry and colours of the drawing, as fractions of the display (BGR colours)."""

    half_width: float = 0.30  # of one eye's half of the screen (width)
    half_height: float = 0.35  # of the screen height
    gaze_travel_x: float = 0.15  # of one half's width per unit gaze_x
    gaze_travel_y: float = 0.20  # of the height per unit gaze_y
    eye_bgr: tuple[int, int, int] = (255, 230, 160)
    background_bgr: tuple[int, int, int] = (0, 0, 0)


def _eye_polygons(
    p: EyeParams, cx: float, cy: float, w: float, h0: float
) -> tuple[NDArray[np.int32], NDArray[np.int32], NDArray[np.int32]]:
    """(ellipse, upper lid, lower lid) polygons in image pixels (y down) of one eye."""
    h = h0 * p.scale
    c, s = math.cos(p.rotation), math.sin(p.rotation)

    def to_img(pts: NDArray[np.float64]) -> NDArray[np.int32]:
        # local (x right, y up) rotated counter-clockwise as seen -> image (y down)
        x, y = pts[:, 0], pts[:, 1]
        xi = cx + c * x - s * y
        yi = cy - (s * x + c * y)
        return np.round(np.stack([xi, yi], axis=1) * 16).astype(np.int32)  # 4 fractional bits

    t = np.linspace(0.0, 2 * math.pi, 72, endpoint=False)
    ellipse = to_img(np.stack([w * np.cos(t), h * np.sin(t)], axis=1))
    m = 2.0 * (w + h0)  # lids reach well beyond the eye
    upper_edge = h * (1.0 + p.upper_lid)  # h (open) .. 0 (centre)
    lower_edge = -h * (1.0 - p.lower_lid)  # -h (open) .. 0 (centre)
    upper = to_img(np.array([[-m, upper_edge], [m, upper_edge], [m, h + m], [-m, h + m]]))
    lower = to_img(np.array([[-m, lower_edge], [m, lower_edge], [m, -h - m], [-m, -h - m]]))
    return ellipse, upper, lower


def eye_region(side: str, width: int, height: int) -> tuple[slice, slice]:
    """(rows, cols) of the half of the display that ``side``'s eye is drawn in (the robot's left = the viewer's right)."""
    half = width // 2
    cols = slice(half, width) if side == "left" else slice(0, half)
    return slice(0, height), cols


def render_eyes(left: EyeParams, right: EyeParams, width: int = 640, height: int = 240, look: EyeLook = EyeLook()) -> NDArray[np.uint8]:
    """The display as an (height, width, 3) BGR image."""
    img = np.empty((height, width, 3), np.uint8)
    img[:] = look.background_bgr
    half = width / 2.0
    for side, p in (("left", left), ("right", right)):
        x0 = half if side == "left" else 0.0
        cx = x0 + half / 2 + p.gaze_x * look.gaze_travel_x * half
        cy = height / 2 - p.gaze_y * look.gaze_travel_y * height
        ellipse, upper, lower = _eye_polygons(p, cx, cy, look.half_width * half, look.half_height * height)
        # Each eye is drawn into its own half only (lids never cover the other eye).
        layer = np.empty_like(img)
        layer[:] = look.background_bgr
        cv2.fillPoly(layer, [ellipse], look.eye_bgr, lineType=cv2.LINE_AA, shift=4)
        cv2.fillPoly(layer, [upper, lower], look.background_bgr, lineType=cv2.LINE_AA, shift=4)
        rows, cols = eye_region(side, width, height)
        img[rows, cols] = layer[rows, cols]
    return img


def lit_fraction(image: NDArray[np.uint8], side: str, threshold: int = 60) -> float:
    """Share of ``side``'s half whose brightest channel exceeds ``threshold`` (RGB or BGR alike)."""
    rows, cols = eye_region(side, image.shape[1], image.shape[0])
    return float(np.mean(image[rows, cols].max(axis=2) > threshold))


@dataclass(frozen=True)
class EyeDisplayConfig:
    node: NodeConfig = field(default_factory=lambda: NodeConfig(name="eyes"))
    width: int = 640
    height: int = 240
    fps: float = 30.0  # redraw/publish check rate
    publish: bool = True  # CompressedImage on <ns>/eye_display/image_raw/compressed
    jpeg_quality: int = 90
    snapshot_dir: Path | None = None  # PNG eye_display.png here, replaced atomically
    snapshot_every_s: float = 1.0
    window: bool = False  # cv2.imshow (needs a GUI OpenCV and a display)
    on_timeout: str = "hold"  # or "neutral" (see the module docstring)
    keepalive_s: float = 1.0  # re-send an unchanged image this often
    look: EyeLook = EyeLook()

    def __post_init__(self) -> None:
        if self.on_timeout not in ("neutral", "hold"):
            raise ValueError(f"on_timeout must be 'neutral' or 'hold', got {self.on_timeout!r}")
        if self.width < 16 or self.height < 16:
            raise ValueError(f"display must be at least 16x16, got {self.width}x{self.height}")
        if not (self.fps > 0 and self.snapshot_every_s > 0 and self.keepalive_s > 0):
            raise ValueError("fps, snapshot_every_s and keepalive_s must be > 0")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in [1, 100], got {self.jpeg_quality}")
        if not (self.publish or self.snapshot_dir is not None or self.window):
            raise ValueError("the eye display needs an output: publish, snapshot_dir or window")


class EyeDisplay:
    """Validated commands in, the drawn display out (see the module docstring)."""

    def __init__(self, node: DriverNode, config: EyeDisplayConfig) -> None:
        self.node = node
        self.config = config
        self._lock = threading.Lock()
        self._params = (EyeParams(), EyeParams())
        self._version = 1  # bumped by every accepted command / watchdog reset
        self._drawn_version = 0
        self._last_cmd_ns = 0
        self._timed_out = True  # nothing commanded yet: neutral
        self._last_sent_ns = 0
        self._last_snapshot_ns = 0
        self._snapshot_version = 0
        self._seq = 0
        self._image: NDArray[np.uint8] | None = None
        self._error = ""
        self._pub = node.publisher(node.keys.image(IMAGE_CAMERA), express=False) if config.publish else None
        for what in ("expressions", "renders", "images_published", "snapshots", "output_errors"):
            node.count(what, 0)
        node.subscribe(node.keys.eye_display, self._on_command)
        node.every(1.0 / config.fps, self._tick, "render")
        node.set_health(self.health)
        node.on_start(self._check_outputs)
        node.on_stop(self._close)

    @property
    def params(self) -> tuple[EyeParams, EyeParams]:
        with self._lock:
            return self._params

    def _on_command(self, payload: bytes, attachment: Attachment | None) -> None:
        with self.node._lock:
            self.node.counters.received += 1
        try:
            left, right = decode_eye_params(payload)
        except ProtocolError as exc:
            raise CommandRejected("malformed", str(exc)) from None
        try:
            params = (EyeParams(*map(float, left)), EyeParams(*map(float, right)))
        except InvalidTargetError as exc:
            raise CommandRejected("limits", str(exc)) from None
        with self._lock:
            if params != self._params:
                self._version += 1
            self._params = params
            self._last_cmd_ns = time.monotonic_ns()
            self._timed_out = False
        with self.node._lock:
            self.node.counters.applied += 1
        self.node.count("expressions")

    def _tick(self) -> None:
        cfg = self.config
        now = time.monotonic_ns()
        with self._lock:
            if not self._timed_out and now - self._last_cmd_ns > self.node.config.watchdog_s * 1e9:
                self._timed_out = True
                tripped = True
                if cfg.on_timeout == "neutral" and self._params != (EyeParams(), EyeParams()):
                    self._params = (EyeParams(), EyeParams())
                    self._version += 1
            else:
                tripped = False
            params, version = self._params, self._version
        if tripped:
            with self.node._lock:
                self.node.counters.watchdog_trips += 1
            log.warning("eye display: no command for %.0f ms: %s", self.node.config.watchdog_s * 1e3, cfg.on_timeout)
        changed = version != self._drawn_version
        if changed:
            self._image = render_eyes(params[0], params[1], cfg.width, cfg.height, cfg.look)
            self._drawn_version = version
            self.node.count("renders")
        image = self._image
        if image is None:
            return
        try:
            if self._pub is not None and (changed or now - self._last_sent_ns >= cfg.keepalive_s * 1e9):
                self._seq += 1
                stamp = self.node.clock.to_wire(now)
                jpeg = encode_jpeg(image, cfg.jpeg_quality, rgb=False)
                self._pub.put(encode_compressed_image(stamp, IMAGE_CAMERA, jpeg), attachment=Attachment(self._seq, time.time_ns()).encode())
                self._last_sent_ns = now
                self.node.count("images_published")
            # A snapshot of every new drawing, at most one per snapshot_every_s (the latest one wins).
            if cfg.snapshot_dir is not None and self._snapshot_version != self._drawn_version:
                if self._last_snapshot_ns == 0 or now - self._last_snapshot_ns >= cfg.snapshot_every_s * 1e9:
                    self._write_snapshot(cfg.snapshot_dir, image)
                    self._last_snapshot_ns, self._snapshot_version = now, self._drawn_version
            if cfg.window:
                cv2.imshow(f"{self.node.config.name}", image)
                cv2.waitKey(1)
            self._error = ""
        except Exception as exc:  # a full disk or a lost display: logged, counted, keep going
            self._error = f"{type(exc).__name__}: {exc}"
            self.node.count("output_errors")
            log.error("eye display output failed: %s", self._error)

    def _write_snapshot(self, directory: Path, image: NDArray[np.uint8]) -> None:
        final = directory / "eye_display.png"
        tmp = final.with_suffix(".tmp.png")
        if not cv2.imwrite(str(tmp), image):
            raise OSError(f"cannot write {tmp}")
        os.replace(tmp, final)
        self.node.count("snapshots")

    def _check_outputs(self) -> None:
        cfg = self.config
        if cfg.snapshot_dir is not None:
            cfg.snapshot_dir.mkdir(parents=True, exist_ok=True)
        if cfg.window:
            try:
                cv2.namedWindow(self.node.config.name)
            except cv2.error as exc:
                raise RuntimeError(
                    "eye display: window=True needs OpenCV with GUI support and a display "
                    f"(this is probably opencv-python-headless): {exc}; use publish or snapshot_dir"
                ) from None

    def _close(self) -> None:
        if self.config.window:
            try:
                cv2.destroyAllWindows()
            except cv2.error:
                pass

    def health(self) -> tuple[bool, str]:
        with self._lock:
            state = "no command: " + self.config.on_timeout if self._timed_out else "commanded"
        return (not self._error), (self._error or state)


def build_eye_display_driver(session: Any, config: EyeDisplayConfig = EyeDisplayConfig()) -> DriverNode:
    """The eye display as a :class:`DriverNode` (not started)."""
    node = DriverNode(session, config.node)
    EyeDisplay(node, config)
    return node
