"""Errors of the video path. Every one is caught by the streamer, counted and logged; none stops the stream."""

from __future__ import annotations


class VideoError(Exception):
    """Root of the video package's errors."""


class FrameSourceError(VideoError):
    """A frame source cannot deliver: the camera cannot be opened or disappeared (the source keeps reconnecting)."""


class InvalidFrameError(VideoError):
    """A frame that cannot be streamed: zero-size, wrong shape or dtype, intrinsics that do not match the image."""


class DecodeError(VideoError):
    """Compressed image bytes that are not a complete JPEG (corrupt, truncated, empty)."""


class EncodeError(VideoError):
    """OpenCV failed to encode a frame."""


class HistoryError(VideoError):
    """The joint-state history cannot answer: empty, time outside its window, or a gap too long to interpolate over."""


class PacketError(VideoError):
    """A binary video packet that does not parse (wrong magic, version, sizes, non-finite numbers)."""


class VideoConfigError(VideoError, ValueError):
    """A configuration value out of range."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
