"""The robot head orientation stream to the headset (between frames, at the loop's rate or a decimation of it).

One JSON message per publication (v1 server -> client), robot axes
(REP-103), realtime-clock stamp::

    {"type": "robot_head", "stamp_ns": 1718031234567890123, "frame": "head_camera_link",
     "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
     "flags": 0, "braked": false, "faulted": false}

``orientation`` is the head camera in the robot base frame at ``stamp_ns``
(the newest joint state), ``flags`` the bits of :class:`~video.packet.Flags`
that describe the robot (BRAKED, FAULTED). :meth:`RobotHeadPublisher.status_fields`
gives the same as fields to merge into the loop's status message
(``robot_head``, ``robot_head_stamp_ns``, ``video_flags``) where no
dedicated message kind exists.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from kinematics.support.clock import WireClock
from video.errors import VideoConfigError
from video.history import JointStateHistory
from video.packet import Flags

log = logging.getLogger(__name__)


def _quat_dict(q: ArrayLike) -> dict[str, float]:
    x, y, z, w = (float(v) for v in np.asarray(q, dtype=np.float64))
    return {"x": x, "y": y, "z": z, "w": w}


def robot_head_message(
    stamp_ns: int, orientation: ArrayLike, flags: int | Flags = Flags.NONE, frame: str = "head_camera_link"
) -> dict[str, Any]:
    """The robot-head message (see the module doc): ``stamp_ns`` realtime-clock, ``orientation`` robot axes."""
    f = Flags(int(flags))
    return {
        "type": "robot_head",
        "stamp_ns": int(stamp_ns),
        "frame": frame,
        "orientation": _quat_dict(orientation),
        "flags": int(f),
        "braked": bool(f & Flags.BRAKED),
        "faulted": bool(f & Flags.FAULTED),
    }


class RobotHeadPublisher:
    """Publishes the newest robot head-camera orientation at most ``rate_hz`` (or every ``decimation``-th :meth:`tick`)."""

    def __init__(
        self,
        history: JointStateHistory,
        send: Callable[[Mapping[str, Any]], bool],
        rate_hz: float = 60.0,
        decimation: int = 2,
        robot_flags: Callable[[], int | Flags | None] | None = None,
        wire_clock: WireClock | None = None,
        clock: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        """Args:
        history: where the newest joint state is.
        send: hands one message dict to the link (must not block; returns False if not sent).
        rate_hz: most messages per second from :meth:`maybe_publish`.
        decimation: :meth:`tick` publishes on every ``decimation``-th call (called once per loop tick: 120 Hz / 2 = 60 Hz).
        robot_flags: BRAKED / FAULTED now.
        wire_clock: monotonic -> realtime.
        clock: monotonic ns.
        """
        if not (isinstance(rate_hz, (int, float)) and 0 < rate_hz <= 1000):
            raise VideoConfigError("rate_hz", f"must be in (0, 1000], got {rate_hz!r}")
        if isinstance(decimation, bool) or not isinstance(decimation, int) or decimation < 1:
            raise VideoConfigError("decimation", f"must be an int >= 1, got {decimation!r}")
        self.history = history
        self.send = send
        self.period_ns = int(1e9 / rate_hz)
        self.decimation = decimation
        self.robot_flags = robot_flags
        self.wire_clock = wire_clock or WireClock()
        self.clock = clock
        self._next_ns: int | None = None
        self._ticks = 0
        self._lock = threading.Lock()
        self._last: dict[str, Any] | None = None
        self.published = 0
        self.refused = 0
        self.errors = 0
        self.last_error: str | None = None

    def build(self) -> dict[str, Any] | None:
        """The message for the newest joint state, or None when there is none yet."""
        latest = self.history.latest_orientation()
        if latest is None:
            return None
        stamp, q = latest
        flags = Flags.NONE
        if self.robot_flags is not None:
            try:
                flags = Flags(int(self.robot_flags() or 0)) & (Flags.BRAKED | Flags.FAULTED)
            except Exception as exc:
                self.last_error = f"robot_flags: {type(exc).__name__}: {exc}"
                flags = Flags.BRAKED | Flags.FAULTED
        return robot_head_message(self.wire_clock.to_wire(stamp), q, flags, self.history.frame)

    def publish(self) -> bool:
        """Build and send one message now; never raises (errors are counted)."""
        try:
            message = self.build()
            if message is None:
                return False
            self._last = message
            ok = bool(self.send(message))
        except Exception as exc:
            self.errors += 1
            self.last_error = f"{type(exc).__name__}: {exc}"
            return False
        if ok:
            self.published += 1
        else:
            self.refused += 1
        return ok

    def maybe_publish(self, now_ns: int | None = None) -> bool:
        """Publish if ``1 / rate_hz`` has passed since the last time (a thread calls this at its own pace)."""
        now = self.clock() if now_ns is None else int(now_ns)
        with self._lock:
            if self._next_ns is not None and now < self._next_ns:
                return False
            self._next_ns = (
                now + self.period_ns if self._next_ns is None or now - self._next_ns > self.period_ns else self._next_ns + self.period_ns
            )
        return self.publish()

    def tick(self) -> bool:
        """Call once per control-loop tick: publishes on every ``decimation``-th call."""
        self._ticks += 1
        if self._ticks % self.decimation:
            return False
        return self.publish()

    def status_fields(self) -> dict[str, Any]:
        """The newest message as fields for the loop's status (empty before the first)."""
        m = self._last
        if m is None:
            return {}
        return {"robot_head": m["orientation"], "robot_head_stamp_ns": m["stamp_ns"], "video_flags": m["flags"]}
