"""The binary video frame on the operator link: a fixed little-endian header, then the JPEG.

Layout (version 1, 136-byte header; docs/video_stream.md has the same table, a test keeps them equal):

======  ====  ==========  ====================================================================
offset  size  type        field
======  ====  ==========  ====================================================================
0       4     4s          magic ``b"TRVF"``
4       2     u16         version (1)
6       2     u16         header_size: bytes before the payload (136; a reader skips what it does not know)
8       4     u32         flags (:class:`Flags`)
12      4     u32         payload_size [bytes]
16      8     u64         frame_id (increasing per stream; gaps are frames not sent)
24      8     i64         capture_ns: capture time, realtime clock [ns since the Unix epoch]
32      8     i64         send_ns: when the packet was handed to the link, realtime clock [ns]
40      8     i64         operator_sent_ns: ``sent_ns`` of the operator sample used (the client's clock), 0 unknown
48      8     i64         operator_seq: ``seq`` of the operator sample used, -1 unknown
56      2     u16         width [px] of the payload image
58      2     u16         height [px]
60      1     u8          payload_format (1 = JPEG)
61      3     -           reserved (0)
64      16    4 x f32     fx, fy, cx, cy [px] of the payload image (optical frame: z forward, x right, y down)
80      16    4 x f32     q_robot (x, y, z, w): robot head camera at capture, in the robot base frame
96      16    4 x f32     q_operator (x, y, z, w): the operator's head mapped into the robot frame (the one used)
112     16    4 x f32     q_diff (x, y, z, w) = q_operator^-1 * q_robot, bounded and rate-limited: place the screen by this
128     4     f32         raw_angle_deg: angle between operator head and robot camera before limiting
132     4     -           reserved (0)
======  ====  ==========  ====================================================================

All quaternions are in robot axes (REP-103: x forward, y left, z up).
"""

from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinematics.robot_interface import CameraIntrinsics
from kinematics.rotations import robot_quaternion_to_unity
from video.errors import PacketError

FloatArray = NDArray[np.float64]

MAGIC = b"TRVF"
VERSION = 1
PAYLOAD_JPEG = 1

_STRUCT = struct.Struct("<4sHHIIQqqqqHHB3x4f4f4f4ff4x")
HEADER_SIZE = _STRUCT.size  # 136

#: (name, offset, size) of every header field, in order: the documented layout.
FIELDS: tuple[tuple[str, int, int], ...] = (
    ("magic", 0, 4),
    ("version", 4, 2),
    ("header_size", 6, 2),
    ("flags", 8, 4),
    ("payload_size", 12, 4),
    ("frame_id", 16, 8),
    ("capture_ns", 24, 8),
    ("send_ns", 32, 8),
    ("operator_sent_ns", 40, 8),
    ("operator_seq", 48, 8),
    ("width", 56, 2),
    ("height", 58, 2),
    ("payload_format", 60, 1),
    ("reserved", 61, 3),
    ("intrinsics", 64, 16),
    ("q_robot", 80, 16),
    ("q_operator", 96, 16),
    ("q_diff", 112, 16),
    ("raw_angle_deg", 128, 4),
    ("reserved", 132, 4),
)


class Flags(enum.IntFlag):
    """Bits of the header's ``flags`` (and of the robot-head message's ``flags``)."""

    NONE = 0
    BRAKED = 1 << 0  # the robot holds / brakes (not driven by the operator): the neck will not follow
    FAULTED = 1 << 1  # a backend component is dead; the robot is braked
    REPROJECTED = 1 << 2  # the image was warped by q_diff on the server: show it head-locked
    ORIENTATION_HELD = 1 << 3  # robot orientation at capture unknown (joint-state gap): the last screen orientation is kept
    EXTRAPOLATED = 1 << 4  # capture newer than the newest joint state: orientation extrapolated (<= 20 ms by default)
    RATE_LIMITED = 1 << 5  # the comfort rate limit moved the screen less than the measurement did
    ANGLE_LIMITED = 1 << 6  # q_diff was clamped to the comfort bound
    NO_OPERATOR = 1 << 7  # no operator head known: q_operator = q_robot, q_diff = identity


@dataclass(frozen=True)
class FrameHeader:
    """The header's fields, decoded."""

    frame_id: int
    capture_ns: int
    send_ns: int
    intrinsics: CameraIntrinsics
    q_robot: FloatArray
    q_operator: FloatArray
    q_diff: FloatArray
    flags: Flags = Flags.NONE
    raw_angle_deg: float = 0.0
    operator_sent_ns: int = 0
    operator_seq: int = -1
    payload_format: int = PAYLOAD_JPEG
    version: int = VERSION

    def q_diff_unity(self) -> FloatArray:
        """``q_diff`` in Unity's head-local axes (x right, y up, z forward): ``(y, -z, -x, w)`` of the robot-axes quaternion."""
        return robot_quaternion_to_unity(self.q_diff)


@dataclass(frozen=True)
class VideoPacket:
    """A parsed binary frame."""

    header: FrameHeader
    payload: bytes


def _quat(value: ArrayLike, name: str) -> tuple[float, float, float, float]:
    q = np.asarray(value, dtype=np.float64)
    if q.shape != (4,) or not np.all(np.isfinite(q)):
        raise PacketError(f"{name}: expected 4 finite numbers")
    return float(q[0]), float(q[1]), float(q[2]), float(q[3])


def pack_frame(header: FrameHeader, payload: bytes) -> bytes:
    """Header + payload as one binary message.

    Raises:
        PacketError: a field out of its wire range.
    """
    k = header.intrinsics
    if not (0 < k.width <= 0xFFFF and 0 < k.height <= 0xFFFF):
        raise PacketError(f"image size {k.width}x{k.height} does not fit the header")
    if len(payload) > 0xFFFFFFFF:
        raise PacketError("payload too large")
    if not all(math.isfinite(v) for v in (k.fx, k.fy, k.cx, k.cy, header.raw_angle_deg)):
        raise PacketError("non-finite intrinsics or angle")
    try:
        head = _STRUCT.pack(
            MAGIC,
            VERSION,
            HEADER_SIZE,
            int(header.flags),
            len(payload),
            int(header.frame_id),
            int(header.capture_ns),
            int(header.send_ns),
            int(header.operator_sent_ns),
            int(header.operator_seq),
            int(k.width),
            int(k.height),
            int(header.payload_format),
            float(k.fx),
            float(k.fy),
            float(k.cx),
            float(k.cy),
            *_quat(header.q_robot, "q_robot"),
            *_quat(header.q_operator, "q_operator"),
            *_quat(header.q_diff, "q_diff"),
            float(header.raw_angle_deg),
        )
    except struct.error as exc:
        raise PacketError(f"header field out of range: {exc}") from None
    return head + bytes(payload)


def parse_frame(data: bytes | bytearray | memoryview) -> VideoPacket:
    """Decode one binary message (for clients and tests).

    Raises:
        PacketError: too short, wrong magic or version, inconsistent sizes,
            non-finite numbers or quaternions far from unit norm.
    """
    raw = bytes(data)
    header, header_size, payload_size = _parse_header(raw)
    if header_size + payload_size != len(raw):
        raise PacketError(f"sizes disagree: header {header_size} + payload {payload_size} != {len(raw)} bytes received")
    return VideoPacket(header=header, payload=raw[header_size:])


def parse_header(data: bytes | bytearray | memoryview) -> FrameHeader:
    """Decode only the header of a binary message (its first :data:`HEADER_SIZE` bytes suffice; the payload is not checked).

    Raises:
        PacketError: as :func:`parse_frame`, except for the payload size.
    """
    return _parse_header(bytes(data[:HEADER_SIZE]))[0]


def _parse_header(raw: bytes) -> tuple[FrameHeader, int, int]:
    """The header, its declared header size and payload size."""
    if len(raw) < HEADER_SIZE:
        raise PacketError(f"{len(raw)} bytes is shorter than the {HEADER_SIZE}-byte header")
    (magic, version, header_size, flags, payload_size, frame_id, capture_ns, send_ns, op_sent, op_seq, width, height, fmt, *floats) = (
        _STRUCT.unpack_from(raw)
    )
    if magic != MAGIC:
        raise PacketError(f"bad magic {magic!r} (expected {MAGIC!r})")
    if version != VERSION:
        raise PacketError(f"unsupported version {version} (this reader knows {VERSION})")
    if header_size < HEADER_SIZE:
        raise PacketError(f"header_size {header_size} < {HEADER_SIZE}")
    if not all(math.isfinite(v) for v in floats):
        raise PacketError("non-finite number in the header")
    fx, fy, cx, cy = floats[0:4]
    quats = [np.array(floats[i : i + 4], dtype=np.float64) for i in (4, 8, 12)]
    for name, q in zip(("q_robot", "q_operator", "q_diff"), quats):
        if abs(float(np.linalg.norm(q)) - 1.0) > 1e-3:
            raise PacketError(f"{name} is not a unit quaternion (norm {np.linalg.norm(q):.4f})")
    if width == 0 or height == 0 or fx <= 0 or fy <= 0:
        raise PacketError(f"bad image model {width}x{height} fx={fx} fy={fy}")
    header = FrameHeader(
        frame_id=frame_id,
        capture_ns=capture_ns,
        send_ns=send_ns,
        intrinsics=CameraIntrinsics(width=width, height=height, fx=fx, fy=fy, cx=cx, cy=cy),
        q_robot=quats[0] / np.linalg.norm(quats[0]),
        q_operator=quats[1] / np.linalg.norm(quats[1]),
        q_diff=quats[2] / np.linalg.norm(quats[2]),
        flags=Flags(flags & 0xFFFFFFFF),
        raw_angle_deg=floats[16],
        operator_sent_ns=op_sent,
        operator_seq=op_seq,
        payload_format=fmt,
        version=version,
    )
    return header, header_size, payload_size


_SEND_NS = struct.Struct("<q")
_SEND_NS_OFFSET = 32  # the send_ns field (FIELDS)


def restamp_send(data: bytes | bytearray | memoryview, send_ns: int) -> tuple[FrameHeader, bytes]:
    """The same packet with ``send_ns`` replaced, and its header.

    A process that forwards packets another process encoded (the runtime's
    link forwarding the video process's frames) stamps its own hand-over,
    so ``send_ns`` keeps meaning "handed to the link". The header is checked
    as :func:`parse_header` does and the sizes must agree: a forwarder
    never passes on what a client would refuse.

    Raises:
        PacketError: as :func:`parse_frame`, or ``send_ns`` out of the i64 range.
    """
    raw = bytearray(data)
    header, header_size, payload_size = _parse_header(bytes(raw[:HEADER_SIZE]))
    if header_size + payload_size != len(raw):
        raise PacketError(f"sizes disagree: header {header_size} + payload {payload_size} != {len(raw)} bytes received")
    try:
        _SEND_NS.pack_into(raw, _SEND_NS_OFFSET, int(send_ns))
    except struct.error as exc:
        raise PacketError(f"send_ns out of range: {exc}") from None
    return replace(header, send_ns=int(send_ns)), bytes(raw)
