"""JPEG encoding (OpenCV) with configurable quality and output resolution; decoding with clear errors.

Runs in the streamer's thread, never the control loop's. OpenCV releases
the GIL inside ``resize``, ``cvtColor`` and ``imencode``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import cast

import cv2
import numpy as np
from numpy.typing import NDArray

from kinematics.robot_interface import CameraFrame, CameraIntrinsics
from video.errors import DecodeError, EncodeError, InvalidFrameError, VideoConfigError

_SOI = b"\xff\xd8"
_EOI = b"\xff\xd9"


@dataclass(frozen=True)
class EncoderConfig:
    """How frames are encoded.

    Attributes:
        quality: JPEG quality, 1-100 (OpenCV's IMWRITE_JPEG_QUALITY).
        width, height: output size [px]; None: as captured. Both or neither. The intrinsics are scaled with the image.
    """

    quality: int = 80
    width: int | None = None
    height: int | None = None

    def __post_init__(self) -> None:
        if isinstance(self.quality, bool) or not isinstance(self.quality, int) or not 1 <= self.quality <= 100:
            raise VideoConfigError("quality", f"must be an int in [1, 100], got {self.quality!r}")
        if (self.width is None) != (self.height is None):
            raise VideoConfigError("width/height", "give both or neither")
        for name in ("width", "height"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or not 8 <= v <= 8192):
                raise VideoConfigError(name, f"must be an int in [8, 8192] or None, got {v!r}")


def validate_frame(frame: CameraFrame) -> None:
    """Check a frame can be streamed.

    Raises:
        InvalidFrameError: not a CameraFrame, a zero-size or malformed image, or intrinsics for another size.
    """
    if not isinstance(frame, CameraFrame):
        raise InvalidFrameError(f"expected a CameraFrame, got {type(frame).__name__}")
    image = frame.image
    if not isinstance(image, np.ndarray):
        raise InvalidFrameError(f"frame {frame.frame_id}: image is a {type(image).__name__}, not an array")
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise InvalidFrameError(f"frame {frame.frame_id}: image must be (h, w, 3) uint8 RGB, got {image.shape} {image.dtype}")
    h, w = image.shape[:2]
    if h == 0 or w == 0:
        raise InvalidFrameError(f"frame {frame.frame_id}: zero-size image ({w}x{h})")
    k = frame.intrinsics
    if (k.width, k.height) != (w, h):
        raise InvalidFrameError(f"frame {frame.frame_id}: image is {w}x{h} but its intrinsics are for {k.width}x{k.height}")
    if not all(np.isfinite(v) for v in (k.fx, k.fy, k.cx, k.cy)) or k.fx <= 0 or k.fy <= 0:
        raise InvalidFrameError(f"frame {frame.frame_id}: bad intrinsics {k}")


def scale_intrinsics(intrinsics: CameraIntrinsics, width: int, height: int) -> CameraIntrinsics:
    """The intrinsics of the same camera's image resized to ``width`` x ``height`` (pixel centres at integers)."""
    sx, sy = width / intrinsics.width, height / intrinsics.height
    return CameraIntrinsics(
        width=width,
        height=height,
        fx=intrinsics.fx * sx,
        fy=intrinsics.fy * sy,
        cx=(intrinsics.cx + 0.5) * sx - 0.5,
        cy=(intrinsics.cy + 0.5) * sy - 0.5,
    )


class JpegEncoder:
    """Resizes (optionally) and JPEG-encodes RGB images."""

    def __init__(self, config: EncoderConfig | None = None) -> None:
        self.config = config or EncoderConfig()
        self._params = [cv2.IMWRITE_JPEG_QUALITY, self.config.quality]

    def resize(self, image: NDArray[np.uint8], intrinsics: CameraIntrinsics) -> tuple[NDArray[np.uint8], CameraIntrinsics]:
        """The image at the configured output size, with its intrinsics (unchanged when no size is set)."""
        w, h = self.config.width, self.config.height
        if w is None or h is None or (w, h) == (image.shape[1], image.shape[0]):
            return image, intrinsics
        shrink = w < image.shape[1] and h < image.shape[0]
        resized = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
        return cast(NDArray[np.uint8], resized), scale_intrinsics(intrinsics, w, h)  # OpenCV keeps the dtype; its stubs do not say so

    def encode(self, image: NDArray[np.uint8]) -> bytes:
        """JPEG bytes of an RGB image.

        Raises:
            InvalidFrameError: empty or not (h, w, 3) uint8.
            EncodeError: OpenCV refused it.
        """
        if not isinstance(image, np.ndarray) or image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise InvalidFrameError(f"expected an (h, w, 3) uint8 RGB image, got {getattr(image, 'shape', type(image))}")
        if image.shape[0] == 0 or image.shape[1] == 0:
            raise InvalidFrameError("cannot encode a zero-size image")
        try:
            bgr = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
            ok, buf = cv2.imencode(".jpg", bgr, self._params)
        except cv2.error as exc:
            raise EncodeError(f"JPEG encoding failed: {exc}") from None
        if not ok:
            raise EncodeError("JPEG encoding failed (cv2.imencode returned False)")
        return buf.tobytes()


def decode_jpeg(data: bytes | bytearray | memoryview) -> NDArray[np.uint8]:
    """RGB image of JPEG bytes.

    Raises:
        DecodeError: empty, not a JPEG, truncated (no end-of-image marker) or undecodable.
    """
    raw = bytes(data)
    if not raw:
        raise DecodeError("empty JPEG (0 bytes)")
    if not raw.startswith(_SOI):
        raise DecodeError(f"not a JPEG: starts with {raw[:4].hex()} instead of ffd8")
    if not raw.rstrip(b"\x00").endswith(_EOI):
        raise DecodeError(f"truncated JPEG: {len(raw)} bytes without the ffd9 end-of-image marker")
    try:
        bgr = cv2.imdecode(np.frombuffer(raw, dtype=np.uint8), cv2.IMREAD_COLOR)
    except cv2.error as exc:
        raise DecodeError(f"corrupt JPEG ({len(raw)} bytes): {exc}") from None
    if bgr is None or bgr.size == 0:
        raise DecodeError(f"corrupt JPEG ({len(raw)} bytes): OpenCV cannot decode it")
    return cast(NDArray[np.uint8], cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))  # imdecode gives uint8; OpenCV's stubs do not say so
