"""JPEG encoding/decoding for the camera messages (OpenCV)."""

from __future__ import annotations

from typing import cast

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
