"""The Zenoh keys between the runtime and its video process, and the one message the runtime sends it.

Both ends (:mod:`teleop_rt.video_process`, the child; :mod:`teleop_rt.video_link`,
the runtime's side) use these definitions; docs/video_stream.md ("The video
process") is the contract:

- ``<prefix>/<camera>/frame``: video process -> runtime, one encoded packet
  (docs/video_stream.md's binary frame, byte for byte) per streamed frame, with
  :class:`FrameHops` attached (where the frame's time went before the put);
- ``<prefix>/<camera>/robot_head``: video process -> runtime, one robot-head
  message (JSON, without ``type``) at the head stream's rate;
- ``<prefix>/<camera>/status``: video process -> runtime, JSON, a few per second:
  the fields the in-process video adds to the status message;
- ``<prefix>/<camera>/control``: runtime -> video process, :class:`VideoControl`
  (JSON): the operator head, the robot's BRAKED/FAULTED flags, whether a v1
  operator is connected.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.protocol import check_plain_key

DEFAULT_PREFIX = "teleop/video"
#: the liveliness name the video process declares (``<ns>/drivers/video``), required by the runtime's backend like a driver's
LIVELINESS_NAME = "video"
MAX_CONTROL_BYTES = 1024
_FLAG_MASK = 0b11  # BRAKED | FAULTED (video.packet.Flags)
_I64 = 2**63


class VideoControlError(ValueError):
    """A control message that is not one (the video process counts it and keeps the previous one)."""


@dataclass(frozen=True)
class VideoKeys:
    """The keys of one camera's video process."""

    prefix: str = DEFAULT_PREFIX
    camera: str = "head"

    def __post_init__(self) -> None:
        check_plain_key("prefix", self.prefix, "'teleop/video'")
        check_plain_key("camera", self.camera, "'teleop/video'")
        if "/" in self.camera:
            raise ValueError(f"camera must be one key chunk, got {self.camera!r}")

    def _k(self, rest: str) -> str:
        return f"{self.prefix}/{self.camera}/{rest}"

    @property
    def frame(self) -> str:
        return self._k("frame")

    @property
    def robot_head(self) -> str:
        return self._k("robot_head")

    @property
    def status(self) -> str:
        return self._k("status")

    @property
    def control(self) -> str:
        return self._k("control")


def _int_or_none(obj: dict[str, Any], name: str, lo: int, hi: int) -> int | None:
    v = obj.get(name)
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v < hi:
        raise VideoControlError(f"operator.{name} must be an integer in [{lo}, {hi}) or null, got {v!r}")
    return v


@dataclass(frozen=True)
class VideoControl:
    """What the video process needs from the runtime's link and loop.

    Attributes:
        head: the operator head mapped into the robot frame, ``(x, y, z, w)``; None: no operator head known.
        seq, sent_ns: the operator sample it came from (echoed in the frame header); None unknown.
        flags: the robot's ``BRAKED`` (1) / ``FAULTED`` (2) bits now.
        ready: a v1 operator is connected (False: the video process does not encode).
    """

    head: tuple[float, float, float, float] | None
    seq: int | None
    sent_ns: int | None
    flags: int
    ready: bool

    def encode(self) -> bytes:
        op = None if self.head is None else {"q": list(self.head), "seq": self.seq, "sent_ns": self.sent_ns}
        return json.dumps({"operator": op, "flags": int(self.flags), "ready": bool(self.ready)}, separators=(",", ":")).encode()

    @classmethod
    def of(cls, head: Any, seq: int | None, sent_ns: int | None, flags: int, ready: bool) -> VideoControl:
        """From the runtime's values (``head``: a quaternion or None)."""
        q = None
        if head is not None:
            a = np.asarray(head, dtype=np.float64).reshape(4)
            q = (float(a[0]), float(a[1]), float(a[2]), float(a[3]))
        return cls(q, seq, sent_ns, int(flags) & _FLAG_MASK, bool(ready))

    @classmethod
    def decode(cls, raw: bytes) -> VideoControl:
        """Parse and check one message.

        Raises:
            VideoControlError: oversized, not JSON, missing or unknown fields, non-finite or non-unit quaternion,
                out-of-range integers.
        """
        if len(raw) > MAX_CONTROL_BYTES:
            raise VideoControlError(f"{len(raw)} bytes is over the {MAX_CONTROL_BYTES}-byte limit")
        try:
            obj = json.loads(raw)
        except (UnicodeDecodeError, ValueError) as exc:
            raise VideoControlError(f"not JSON: {exc}") from None
        if not isinstance(obj, dict) or set(obj) != {"operator", "flags", "ready"}:
            raise VideoControlError("expected an object with exactly 'operator', 'flags' and 'ready'")
        flags, ready, op = obj["flags"], obj["ready"], obj["operator"]
        if isinstance(flags, bool) or not isinstance(flags, int) or flags & ~_FLAG_MASK:
            raise VideoControlError(f"flags must be an integer of the bits BRAKED (1) and FAULTED (2), got {flags!r}")
        if not isinstance(ready, bool):
            raise VideoControlError(f"ready must be true or false, got {ready!r}")
        if op is None:
            return cls(None, None, None, flags, ready)
        if not isinstance(op, dict) or not set(op) <= {"q", "seq", "sent_ns"} or "q" not in op:
            raise VideoControlError("operator must be null or an object with 'q' and optional 'seq', 'sent_ns'")
        q = op["q"]
        if (
            not isinstance(q, list)
            or len(q) != 4
            or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in q)
        ):
            raise VideoControlError("operator.q must be four finite numbers (x, y, z, w)")
        norm = math.sqrt(sum(float(x) ** 2 for x in q))
        if abs(norm - 1.0) > 1e-3:
            raise VideoControlError(f"operator.q must be a unit quaternion, norm {norm:.4f}")
        head = (float(q[0]), float(q[1]), float(q[2]), float(q[3]))
        return cls(head, _int_or_none(op, "seq", 0, _I64), _int_or_none(op, "sent_ns", -_I64, _I64), flags, ready)


@dataclass(frozen=True)
class FrameHops:
    """The attachment of a ``frame`` packet: when the frame passed each hop before the packet was put (docs/video_stream.md).

    40 bytes, little-endian: ``u64 frame_id`` (the packet's), then ``i64`` realtime stamps [ns], 0 where
    unknown: ``rendered_ns`` (the camera had the image: the stand-in's render returned; its image attachment's
    ready time), ``camera_sent_ns`` (the camera driver put it: its attachment's send time), ``arrival_ns``
    (the video process had the image) and ``put_ns`` (the packet was put on the frame key). The packet's own
    ``send_ns``, as the video process writes it, is when its JPEG was encoded.
    """

    frame_id: int
    rendered_ns: int
    camera_sent_ns: int
    arrival_ns: int
    put_ns: int

    def encode(self) -> bytes:
        return _FRAME_HOPS.pack(self.frame_id, self.rendered_ns, self.camera_sent_ns, self.arrival_ns, self.put_ns)

    def stamps(self) -> tuple[int, int, int, int]:
        """(rendered, camera sent, arrival, put) [realtime ns, 0 unknown]."""
        return self.rendered_ns, self.camera_sent_ns, self.arrival_ns, self.put_ns

    @classmethod
    def decode(cls, raw: bytes | None) -> FrameHops | None:
        """None for no attachment or one of another size (an older video process, a foreign publisher)."""
        if raw is None or len(raw) != _FRAME_HOPS.size:
            return None
        return cls(*_FRAME_HOPS.unpack(raw))


_FRAME_HOPS = struct.Struct("<Qqqqq")
