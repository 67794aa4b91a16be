"""The camera messages' payloads: JPEG encoding/decoding (OpenCV) and the uncompressed Image from a template."""

from __future__ import annotations

import struct
from typing import Any, cast

import cv2
import numpy as np
from numpy.typing import NDArray


def encode_jpeg(image: NDArray[np.uint8], quality: int = 80, rgb: bool = True) -> bytes:
    """JPEG bytes of an (h, w, 3) uint8 image (RGB when ``rgb``, else BGR as OpenCV captures).

    Raises:
        ValueError: OpenCV cannot encode it.
    """
    bgr = cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if rgb else image
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()


def decode_jpeg(data: bytes) -> NDArray[np.uint8]:
    """(h, w, 3) uint8 RGB image of JPEG (or PNG) bytes.

    Raises:
        ValueError: not a decodable image.
    """
    bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError("cannot decode the compressed image")
    return cast(NDArray[np.uint8], cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))  # imdecode gives uint8; OpenCV's stubs do not say so


class RawImageTemplate:
    """``sensor_msgs/Image`` (``rgb8``, packed rows) CDR of one camera's frames, written from a template.

    The bytes are those of :func:`drivers.protocol.encode_image` (the template is serialised by it once per
    frame id and size; only the stamp changes): rosbags' general serialiser took 2.3 ms median (6.6 ms p99)
    a 640x480 frame on this machine, on the camera's path between the render and the put; this writes the
    stamp and the pixels, ~0.1 ms. :meth:`write_into` fills a buffer Zenoh owns (its shared memory), so the
    frame is copied once on its way out.
    """

    def __init__(self, frame_id: str, width: int, height: int) -> None:
        from drivers.protocol import encode_image

        self.frame_id, self.width, self.height = frame_id, int(width), int(height)
        self.pixels = self.width * self.height * 3
        template = encode_image(0, frame_id, np.zeros((self.height, self.width, 3), dtype=np.uint8))
        self.size = len(template)
        self._prefix = bytearray(template[: self.size - self.pixels])
        if self._prefix[4:12] != bytes(8):  # builtin_interfaces/Time right after the encapsulation header
            raise ValueError("unexpected CDR layout of sensor_msgs/Image: the stamp is not at bytes 4..12")

    def matches(self, image: NDArray[np.uint8]) -> bool:
        """Whether ``image`` is an (height, width, 3) uint8 frame of this template."""
        return image.dtype == np.uint8 and image.shape == (self.height, self.width, 3)

    def prefix(self, stamp_ns: int) -> bytes:
        """The message's bytes before the pixels, stamped ``stamp_ns`` (realtime ns, as on the wire)."""
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        self._prefix[4:12] = _STAMP.pack(sec, nsec)
        return bytes(self._prefix)

    def encode(self, stamp_ns: int, image: NDArray[np.uint8]) -> bytearray:
        """The whole message, in a new buffer (filled in place: joining bytes of this size cost 1.5 ms here).

        Raises:
            ValueError: ``image`` is not a frame of this template.
        """
        self._check(image)
        out = bytearray(self.size)
        prefix = self.prefix(stamp_ns)
        out[: len(prefix)] = prefix
        np.frombuffer(out, dtype=np.uint8, offset=len(prefix)).reshape(image.shape)[...] = image
        return out

    def write_into(self, out: Any, stamp_ns: int, image: NDArray[np.uint8]) -> None:
        """Write the message into ``out`` (:attr:`size` bytes, supporting slice assignment of bytes: a ``ZShmMut``).

        Raises:
            ValueError: ``image`` is not a frame of this template.
        """
        self._check(image)
        prefix = self.prefix(stamp_ns)
        out[0 : len(prefix)] = prefix
        out[len(prefix) : self.size] = np.ascontiguousarray(image).tobytes()

    def _check(self, image: NDArray[np.uint8]) -> None:
        if not self.matches(image):
            raise ValueError(f"expected a ({self.height}, {self.width}, 3) uint8 image, got {image.shape} {image.dtype}")


_STAMP = struct.Struct("<iI")
