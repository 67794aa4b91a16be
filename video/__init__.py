"""Frame sources, stamping, encoding, the operator stream and head-rotation compensation (issue #5).

Public API (docs/video_stream.md has the wire format and how a client places its screen):

* :class:`JointStateHistory` (:mod:`video.history`): robot head-camera orientation at a frame's capture time.
* :mod:`video.compensation`: the rotation difference, screen placement, comfort bounds, residual metrics.
* :func:`reproject` (:mod:`video.reproject`): the ``K R K^-1`` warp for head-locked clients.
* Frame sources (:mod:`video.sources`): :class:`BackendFrameSource` (the stand-in's head camera),
  :class:`OpenCVFrameSource`, :class:`CompressedFrameSource` (the future Zenoh CompressedImage source's shape),
  :class:`PushFrameSource`.
* :class:`JpegEncoder`, :mod:`video.packet` (:func:`pack_frame`, :func:`parse_frame`, :class:`Flags`).
* :class:`VideoStreamer` (its own thread, newest frame wins) and :class:`VideoService` (what the runtime owns).
* :class:`RobotHeadPublisher` (:mod:`video.head`): the robot head orientation stream.

This package imports ``kinematics`` (and numpy, OpenCV) only; its benchmark, ``teleop-rt measure video``,
is teleop_rt's (:mod:`teleop_rt.measure.video_stage`).
"""

import importlib
from typing import Any

# Names resolve lazily (PEP 562): ``import video`` for a CLI parser does not pay for OpenCV,
# Pinocchio and numpy until a command runs.
_EXPORTS = {
    "angle_deg": "video.compensation",
    "BackendFrameSource": "video.sources",
    "ComfortConfig": "video.compensation",
    "CompressedFrameSource": "video.sources",
    "Correction": "video.compensation",
    "decode_jpeg": "video.encoder",
    "DecodeError": "video.errors",
    "EncodeError": "video.errors",
    "EncoderConfig": "video.encoder",
    "Flags": "video.packet",
    "FrameHeader": "video.packet",
    "FrameSource": "video.sources",
    "FrameSourceError": "video.errors",
    "HEADER_SIZE": "video.packet",
    "HistoryError": "video.errors",
    "InvalidFrameError": "video.errors",
    "JointStateHistory": "video.history",
    "JpegEncoder": "video.encoder",
    "OpenCVFrameSource": "video.sources",
    "OpenCVSourceConfig": "video.sources",
    "OperatorHead": "video.streamer",
    "pack_frame": "video.packet",
    "PacketError": "video.errors",
    "parse_frame": "video.packet",
    "PushFrameSource": "video.sources",
    "reproject": "video.reproject",
    "reprojection_homography": "video.reproject",
    "robot_flags_from_mode": "video.streamer",
    "robot_head_message": "video.head",
    "RobotHeadPublisher": "video.head",
    "rotation_difference": "video.compensation",
    "screen_orientation": "video.compensation",
    "screen_quad": "video.compensation",
    "ScreenCompensator": "video.compensation",
    "SimFrameSource": "video.sources",
    "SourceStats": "video.sources",
    "StatePoller": "video.service",
    "VideoConfig": "video.service",
    "VideoConfigError": "video.errors",
    "VideoError": "video.errors",
    "VideoPacket": "video.packet",
    "VideoService": "video.service",
    "VideoStats": "video.streamer",
    "VideoStreamConfig": "video.streamer",
    "VideoStreamer": "video.streamer",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'video' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
