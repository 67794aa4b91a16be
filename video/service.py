"""Everything the runtime needs for video, in one object it can own: history, state poller, head stream, frame stream.

``teleop_rt`` (the composition root) builds one :class:`VideoService`,
starts it after the backend and the operator link, and stops it before
them. It passes callables, so this package never imports ``teleop_rt``:

* ``read_state``: ``backend.read_state`` (polled by :class:`StatePoller` into
  the history at ``state_poll_hz``), or ``state_poll_hz=0`` and the loop
  calls :meth:`VideoService.on_state` with every state it reads;
* ``send_binary``: ``OperatorLinkServer.send_binary``;
* ``send_head``: where robot-head messages go (a dedicated newest-wins
  message kind of the link; None: only :meth:`VideoService.status_fields`);
* ``operator_head``: the operator head mapped into the robot frame
  (:class:`~video.streamer.OperatorHead` or a quaternion, or None);
* ``robot_flags``: BRAKED / FAULTED (:func:`~video.streamer.robot_flags_from_mode`);
* ``consumer_ready``: whether a v1 operator is connected (skip encoding otherwise).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from kinematics.description import RobotDescription
from kinematics.robot_interface import JointState
from kinematics.support.clock import WireClock
from kinematics.support.samples import summarise
from video.errors import VideoConfigError
from video.head import RobotHeadPublisher
from video.history import JointStateHistory
from video.sources import FrameSource
from video.streamer import OperatorHeadFn, RobotFlagsFn, VideoStats, VideoStreamConfig, VideoStreamer

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class VideoConfig:
    """The runtime's video settings.

    Attributes:
        enabled: stream at all.
        camera: the backend camera streamed (the head camera).
        stream: rate, JPEG quality and resolution, reprojection, comfort bounds.
        head_rate_hz: robot-head messages per second (from the poller thread); 0: none.
        head_decimation: when the loop drives the head stream (:meth:`VideoService.on_state` with ``tick=True``),
            one message every this many ticks.
        state_poll_hz: how often the poller reads the backend's joint state into the history; 0: no poller
            (the loop feeds :meth:`VideoService.on_state`). 250 Hz matches the stand-in's state rate.
        history_capacity: joint states kept (1024: 4 s at 250 Hz).
        join_timeout_s: bound on each thread join at stop.
    """

    enabled: bool = True
    camera: str = "head"
    stream: VideoStreamConfig = field(default_factory=VideoStreamConfig)
    head_rate_hz: float = 60.0
    head_decimation: int = 2
    state_poll_hz: float = 250.0
    history_capacity: int = 1024
    join_timeout_s: float = 2.0

    def __post_init__(self) -> None:
        for name in ("head_rate_hz", "state_poll_hz"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0 <= v <= 2000):
                raise VideoConfigError(name, f"must be in [0, 2000], got {v!r}")


class StatePoller:
    """A small thread: newest joint state -> history (new stamps only), and the head stream when due."""

    def __init__(
        self,
        read_state: Callable[[], JointState | None],
        history: JointStateHistory,
        rate_hz: float,
        head: RobotHeadPublisher | None = None,
        join_timeout_s: float = 2.0,
    ) -> None:
        if not (isinstance(rate_hz, (int, float)) and 0 < rate_hz <= 2000):
            raise VideoConfigError("rate_hz", f"must be in (0, 2000], got {rate_hz!r}")
        self.read_state = read_state
        self.history = history
        self.period_ns = int(1e9 / rate_hz)
        self.head = head
        self.join_timeout_s = join_timeout_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_stamp: int | None = None
        self.polls = 0
        self.appended = 0
        self.errors = 0
        self.last_error: str | None = None

    def refresh(self) -> None:
        """Read the newest joint state into the history now (any thread; never raises)."""
        try:
            state = self.read_state()
            stamp = None if state is None else state.stamp_ns
            if state is not None and stamp != self._last_stamp:
                self._last_stamp = stamp
                if self.history.append_state(state):
                    self.appended += 1
        except Exception as exc:
            self.errors += 1
            self.last_error = f"{type(exc).__name__}: {exc}"

    def poll_once(self) -> None:
        """One read, and a robot-head message when due (never raises)."""
        self.polls += 1
        self.refresh()
        if self.head is not None:
            try:
                self.head.maybe_publish()
            except Exception as exc:
                self.errors += 1
                self.last_error = f"{type(exc).__name__}: {exc}"

    def start(self) -> None:
        """Start the thread; idempotent."""
        if self._thread is not None and self._thread.is_alive():
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="video-state", daemon=True)
        self._thread.start()

    def stop(self) -> bool:
        """Stop the thread (bounded); True if it ended."""
        self._stop.set()
        if self._thread is None:
            return True
        self._thread.join(self.join_timeout_s)
        ended = not self._thread.is_alive()
        self._thread = None
        return ended

    def _run(self) -> None:
        next_ns = time.monotonic_ns()
        while not self._stop.is_set():
            self.poll_once()
            next_ns += self.period_ns
            now = time.monotonic_ns()
            if next_ns < now:
                next_ns = now + self.period_ns  # late: no catch-up burst
            self._stop.wait((next_ns - now) * 1e-9)


class VideoService:
    """History + state poller + robot-head stream + frame stream, started and stopped together."""

    def __init__(
        self,
        description: RobotDescription,
        source: FrameSource,
        send_binary: Callable[[bytes], bool],
        read_state: Callable[[], JointState | None] | None = None,
        send_head: Callable[[Mapping[str, Any]], bool] | None = None,
        operator_head: OperatorHeadFn | None = None,
        robot_flags: RobotFlagsFn | None = None,
        consumer_ready: Callable[[], bool] | None = None,
        config: VideoConfig | None = None,
        wire_clock: WireClock | None = None,
    ) -> None:
        """``wire_clock``: monotonic <-> realtime (default: sampled now); a process that converts the capture stamps
        it receives from the wire passes its own, so each header's ``capture_ns`` is the camera's stamp exactly."""
        self.config = config or VideoConfig()
        self.wire_clock = wire_clock or WireClock()
        self.history = JointStateHistory(description, capacity=self.config.history_capacity)
        self._head_sink = send_head
        self.head = RobotHeadPublisher(
            self.history,
            self._send_head,
            rate_hz=self.config.head_rate_hz or 1.0,
            decimation=self.config.head_decimation,
            robot_flags=robot_flags,
            wire_clock=self.wire_clock,
        )
        self.poller = (
            StatePoller(
                read_state,
                self.history,
                self.config.state_poll_hz,
                self.head if self.config.head_rate_hz > 0 else None,
                self.config.join_timeout_s,
            )
            if read_state is not None and self.config.state_poll_hz > 0
            else None
        )
        self.streamer = VideoStreamer(
            source,
            self.history,
            send_binary,
            operator_head=operator_head,
            robot_flags=robot_flags,
            consumer_ready=consumer_ready,
            config=self.config.stream,
            wire_clock=self.wire_clock,
            before_lookup=None if self.poller is None else self.poller.refresh,  # a frame never waits for the next poll
        )
        self._started = False

    def _send_head(self, message: Mapping[str, Any]) -> bool:
        sink = self._head_sink
        return False if sink is None else bool(sink(message))

    def on_state(self, state: JointState | None, tick: bool = False) -> None:
        """Feed one joint state from the loop (cheap: a lock and a row copy; FK only on a head message).

        With ``tick=True`` the head stream publishes every ``head_decimation``-th call.
        """
        self.history.append_state(state)
        if tick:
            self.head.tick()

    def start(self) -> VideoService:
        """Start the poller and the stream (if enabled); idempotent."""
        if self._started:
            return self
        if self.poller is not None:
            self.poller.start()
        if self.config.enabled:
            self.streamer.start()
        self._started = True
        return self

    def stop(self) -> bool:
        """Stop the stream, then the poller; bounded; True if every thread ended."""
        ok = self.streamer.stop()
        if self.poller is not None:
            ok = self.poller.stop() and ok
        self._started = False
        return ok

    def status_fields(self) -> dict[str, Any]:
        """Robot head and video counters to merge into the loop's status message."""
        s = self.streamer.stats()
        video: dict[str, Any] = {"sent": s.sent, "dropped": s.dropped, "errors": sum(s.errors.values()), "source_alive": s.source.alive}
        latencies_ms = self.streamer.latencies_ns() / 1e6  # the streamer's window of sent frames
        if latencies_ms.size:
            lat = summarise(latencies_ms)
            video["capture_to_send_ms"] = {"median_ms": round(lat.median, 3), "p99_ms": round(lat.p99, 3), "n": lat.n}
        return {**self.head.status_fields(), "video": video}

    def stats(self) -> VideoStats:
        """The stream's counters."""
        return self.streamer.stats()

    def __enter__(self) -> VideoService:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
