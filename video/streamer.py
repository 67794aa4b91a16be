"""The video stream to the operator: newest frame -> stamp -> compensate -> (reproject) -> JPEG -> operator link.

:class:`VideoStreamer` runs in its own thread and never blocks the control
loop: it takes frames from a :class:`~video.sources.FrameSource` (latest
wins), looks up the robot head-camera orientation at each frame's capture
time in a :class:`~video.history.JointStateHistory`, computes the screen
correction against the operator's newest head orientation
(:class:`~video.compensation.ScreenCompensator`), optionally reprojects,
encodes and hands the packet (:mod:`video.packet`) to ``send_binary`` (the
operator link's newest-wins binary slot).

Nothing queues: a frame that is not the newest when the streamer gets to it
is never sent; frames the streamer never took (the camera was faster than
the stream, or the rate limit skipped them) are counted as drops; a frame
older than one already sent is refused (``stale_rejected``). A bad frame,
a JPEG error, a history gap or a failing callable is counted, logged (rate
limited) and the stream goes on with the next frame.

Rate: a token bucket of ``rate_hz`` (capacity 2): the long-run rate is
``rate_hz`` whatever the camera's, and a frame is sent the moment it
arrives when a token is there (no waiting for a send slot, which would add
up to a frame interval of latency).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinematics.robot_interface import CameraFrame
from kinematics.rotations import normalize_quaternion
from kinematics.support.clock import WireClock
from kinematics.support.samples import SampleRing
from kinematics.support.throttle import LogThrottle
from video.compensation import ComfortConfig, Correction, ScreenCompensator
from video.encoder import EncoderConfig, JpegEncoder, validate_frame
from video.errors import HistoryError, VideoConfigError, VideoError
from video.history import JointStateHistory
from video.packet import PAYLOAD_JPEG, Flags, FrameHeader, pack_frame
from video.reproject import reproject
from video.sources import FrameSource, SourceStats, guess_intrinsics

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class OperatorHead:
    """The operator's head orientation mapped into the robot frame, and which sample it came from.

    Attributes:
        orientation: (4,) ``(x, y, z, w)``: the orientation the operator commands for the robot's head
            frame (``BodyTargets.head_orientation``), in the robot base frame.
        seq: the operator sample's ``seq`` (lets the client find its own head pose of that sample).
        sent_ns: the sample's ``sent_ns`` (the client's realtime clock).
    """

    orientation: FloatArray
    seq: int | None = None
    sent_ns: int | None = None


OperatorHeadFn = Callable[[], "OperatorHead | ArrayLike | None"]
RobotFlagsFn = Callable[[], "int | Flags | None"]


def robot_flags_from_mode(mode: str | None, faulted: bool = False) -> Flags:
    """Header flags of the loop's supervisor mode (``Decision.mode.value``): ``active`` -> none, ``fault`` -> FAULTED|BRAKED, else BRAKED."""
    if faulted or mode == "fault":
        return Flags.FAULTED | Flags.BRAKED
    if mode == "active":
        return Flags.NONE
    return Flags.BRAKED  # waiting, hold, starting: the loop brakes the robot


@dataclass(frozen=True)
class VideoStreamConfig:
    """How frames are streamed.

    Attributes:
        rate_hz: most frames per second sent (default 30); None: every new frame.
        encoder: JPEG quality and output resolution.
        reproject: warp each frame by its correction for head-locked clients (flag REPROJECTED).
        comfort: bounds of the correction.
        wait_timeout_s: longest one wait for a frame (how quickly :meth:`VideoStreamer.stop` is noticed).
        join_timeout_s: bound on the thread join in :meth:`VideoStreamer.stop`.
        samples: per-frame latency and CPU samples kept (a ring; memory is bounded).
        log_interval_s: at most one log line per error kind per interval.
    """

    rate_hz: float | None = 30.0
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    reproject: bool = False
    comfort: ComfortConfig = field(default_factory=ComfortConfig)
    wait_timeout_s: float = 0.1
    join_timeout_s: float = 2.0
    samples: int = 4096
    log_interval_s: float = 5.0

    def __post_init__(self) -> None:
        if self.rate_hz is not None and not (
            isinstance(self.rate_hz, (int, float)) and math.isfinite(self.rate_hz) and 0 < self.rate_hz <= 1000
        ):
            raise VideoConfigError("rate_hz", f"must be in (0, 1000] or None, got {self.rate_hz!r}")
        for name in ("wait_timeout_s", "join_timeout_s", "log_interval_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v > 0):
                raise VideoConfigError(name, f"must be > 0, got {v!r}")
        if isinstance(self.samples, bool) or not isinstance(self.samples, int) or self.samples < 1:
            raise VideoConfigError("samples", f"must be an int >= 1, got {self.samples!r}")


@dataclass(frozen=True)
class VideoStats:
    """Counters of the stream since it was built.

    Attributes:
        sent: packets the link accepted.
        undeliverable: packets the link refused (no v1 operator connected).
        no_consumer: frames not encoded because ``consumer_ready`` said nobody listens.
        dropped: frames the source produced that were never sent (gaps in frame ids and rate-limit skips).
        rate_skipped: frames taken but skipped by the rate limit (part of ``dropped``).
        stale_rejected: frames refused because a newer one had been sent (never happens with a sane source).
        errors: failures by kind (``InvalidFrameError``, ``HistoryError``, ``EncodeError``, ...).
        extrapolated, orientation_held, rate_limited, angle_limited, reprojected: frames with that flag.
        last_error: the newest failure, for humans.
        source: the source's own stats.
    """

    sent: int
    undeliverable: int
    no_consumer: int
    dropped: int
    rate_skipped: int
    stale_rejected: int
    errors: dict[str, int]
    extrapolated: int
    orientation_held: int
    rate_limited: int
    angle_limited: int
    reprojected: int
    last_error: str | None
    source: SourceStats


@dataclass(frozen=True)
class StepResult:
    """What one :meth:`VideoStreamer.step` / :meth:`~VideoStreamer.offer` did.

    ``outcome``: ``sent``, ``undeliverable``, ``no_frame``, ``stale``, ``rate_skipped``, ``no_consumer`` or ``error``.
    """

    outcome: str
    frame_id: int | None = None
    correction: Correction | None = None
    packet_size: int = 0
    error: str | None = None


def max_camera_rate(history: JointStateHistory) -> float:
    """Fastest [rad/s] the head camera can turn: the norm of the velocity limits of the joints that turn it."""
    joints = history.joints_moving_frame()
    v = history.description.velocity[joints] if joints else np.array([math.radians(150.0)])
    return float(np.linalg.norm(v))


class VideoStreamer:
    """One camera's stream to the operator, in its own thread (or stepped by the caller)."""

    def __init__(
        self,
        source: FrameSource,
        history: JointStateHistory,
        send_binary: Callable[[bytes], bool],
        operator_head: OperatorHeadFn | None = None,
        robot_flags: RobotFlagsFn | None = None,
        consumer_ready: Callable[[], bool] | None = None,
        config: VideoStreamConfig | None = None,
        clock: Callable[[], int] = time.monotonic_ns,
        wire_clock: WireClock | None = None,
        before_lookup: Callable[[], None] | None = None,
    ) -> None:
        """Args:
        source: where frames come from (started and stopped with the streamer).
        history: joint states (fed by someone else: the loop, or :class:`~video.service.StatePoller`).
        send_binary: hands one packet to the operator link; returns False when nobody can receive it.
            Must not block (``OperatorLinkServer.send_binary`` is newest-wins).
        operator_head: the operator's newest head orientation mapped into the robot frame
            (an :class:`OperatorHead`, a bare quaternion, or None when none is known).
        robot_flags: BRAKED / FAULTED of the robot now (see :func:`robot_flags_from_mode`).
        consumer_ready: False while nobody listens: frames are then not encoded (saves the CPU).
        config: rate, encoding, reprojection, comfort.
        clock: monotonic ns (tests pass a synthetic one).
        wire_clock: monotonic -> realtime conversion (one offset; default: sampled now).
        before_lookup: called just before each orientation look-up (e.g. pull the backend's newest joint
            state into the history, so a frame is not newer than the newest state the history has).
        """
        self.source = source
        self.history = history
        self.send_binary = send_binary
        self.operator_head = operator_head
        self.robot_flags = robot_flags
        self.consumer_ready = consumer_ready
        self.before_lookup = before_lookup
        self.config = config or VideoStreamConfig()
        self.clock = clock
        self.wire_clock = wire_clock or WireClock()
        self.encoder = JpegEncoder(self.config.encoder)
        self.compensator = ScreenCompensator(self.config.comfort, max_camera_rate(history))
        self._optical = history.optical_in_frame()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()  # one step at a time (thread or caller)
        self._last_stamp: int | None = None  # newest frame taken (sent or skipped)
        self._last_sent_stamp: int | None = None
        self._last_id: int | None = None
        self._tokens = 1.0
        self._token_ns: int | None = None
        self._counts: Counter[str] = Counter()
        self._errors: Counter[str] = Counter()
        self._last_error: str | None = None
        self._log_throttle = LogThrottle(self.config.log_interval_s)  # one line per error kind per interval
        self._latency = SampleRing(self.config.samples)  # capture -> send_binary returned [ns]
        self._cpu = SampleRing(self.config.samples)  # thread CPU per sent frame [ns]
        self._stages = {k: SampleRing(self.config.samples) for k in ("lookup", "reproject", "encode", "send")}
        self.last_correction: Correction | None = None
        self._operator_meta: OperatorHead | None = None
        self._beat_ns: int | None = None  # the stream thread's last turn (time.monotonic_ns), None before it turns

    # --- lifecycle ---------------------------------------------------------------------------

    def warm_up(self) -> None:
        """Run every stage once on a dummy image (first calls into libjpeg, OpenCV and Pinocchio cost milliseconds)."""
        w, h = self.config.encoder.width or 640, self.config.encoder.height or 480
        dummy = np.zeros((h, w, 3), np.uint8)
        self.encoder.encode(dummy)
        self.encoder.resize(dummy, guess_intrinsics(w, h, 70.0))
        if self.config.reproject:
            reproject(dummy, guess_intrinsics(w, h, 70.0), [0.0, 0.0, 0.0, 1.0], self._optical)
        self.history.frame_quaternion(self.history.description.rest)
        pack_frame(
            FrameHeader(
                0, 0, 0, guess_intrinsics(w, h, 70.0), np.array([0, 0, 0, 1.0]), np.array([0, 0, 0, 1.0]), np.array([0, 0, 0, 1.0])
            ),
            b"",
        )

    def start(self) -> VideoStreamer:
        """Warm up, start the source and the stream thread; idempotent."""
        if self._thread is not None and self._thread.is_alive():
            return self
        self.warm_up()
        self.source.start()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="video-stream", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> bool:
        """Stop the thread (bounded by ``join_timeout_s``) and the source; True if the thread ended."""
        self._stop.set()
        stopped = True
        if self._thread is not None:
            self._thread.join(self.config.join_timeout_s)
            stopped = not self._thread.is_alive()
            if not stopped:
                log.error("video-stream did not stop within %.1f s", self.config.join_timeout_s)
            self._thread = None
        self.source.stop()
        return stopped

    @property
    def running(self) -> bool:
        """True while the thread runs."""
        return self._thread is not None and self._thread.is_alive()

    @property
    def beat_ns(self) -> int | None:
        """When the stream thread last turned (``time.monotonic_ns``): at least every ``wait_timeout_s`` while it
        waits for frames, after each frame while it works; None before it started. A wedged thread stops it."""
        return self._beat_ns

    def __enter__(self) -> VideoStreamer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run(self) -> None:
        while not self._stop.is_set():
            self._beat_ns = time.monotonic_ns()
            try:
                self.step(self.config.wait_timeout_s)
            except Exception as exc:  # step() handles VideoErrors; anything else is a bug: count it, keep streaming
                self._error("internal", f"{type(exc).__name__}: {exc}", exc_info=True)
                self._stop.wait(0.01)

    # --- one iteration -----------------------------------------------------------------------

    def step(self, timeout_s: float = 0.0) -> StepResult:
        """Wait up to ``timeout_s`` for a frame newer than the last one taken, then :meth:`offer` it."""
        try:
            frame = self.source.wait_newer(self._last_stamp, timeout_s) if timeout_s > 0 else self.source.read_latest()
        except Exception as exc:
            self._error("source", f"{type(exc).__name__}: {exc}")
            return StepResult("error", error=str(exc))
        if frame is None or (self._last_stamp is not None and getattr(frame, "stamp_ns", None) == self._last_stamp):
            return StepResult("no_frame")
        return self.offer(frame)

    def offer(self, frame: CameraFrame, now_ns: int | None = None) -> StepResult:
        """Consider one frame: refuse it if stale, skip it on the rate limit, else stream it. Never raises for a bad frame."""
        with self._lock:
            return self._offer(frame, now_ns)

    def _offer(self, frame: CameraFrame, now_ns: int | None) -> StepResult:
        stamp = getattr(frame, "stamp_ns", None)
        if not isinstance(stamp, (int, np.integer)) or isinstance(stamp, bool):
            self._error("InvalidFrameError", f"frame without an integer stamp_ns: {type(frame).__name__}")
            return StepResult("error", error="no stamp")
        fid = getattr(frame, "frame_id", None)
        if self._last_stamp is not None and stamp <= self._last_stamp:
            if stamp < self._last_stamp:
                self._counts["stale_rejected"] += 1
            return StepResult("stale", frame_id=fid)
        self._last_stamp = int(stamp)
        if isinstance(fid, (int, np.integer)):
            if self._last_id is not None and fid > self._last_id + 1:
                self._counts["dropped"] += int(fid - self._last_id - 1)
            self._last_id = int(fid)
        now = self.clock() if now_ns is None else int(now_ns)
        if not self._take_token(now):
            self._counts["rate_skipped"] += 1
            self._counts["dropped"] += 1
            return StepResult("rate_skipped", frame_id=fid)
        cpu0 = time.thread_time_ns()
        try:
            ready = True if self.consumer_ready is None else bool(self.consumer_ready())
        except Exception as exc:
            self._error("consumer_ready", f"{type(exc).__name__}: {exc}")
            ready = True
        try:
            validate_frame(frame)
            correction, flags = self._correct(frame)
            if not ready:
                self._counts["no_consumer"] += 1
                return StepResult("no_consumer", frame_id=fid, correction=correction)
            encoded = self._encode(frame, correction, flags)
            t_send = self.clock()
            data = self._stamp_send(encoded, t_send)
            ok = bool(self.send_binary(data))
            t_done = self.clock()
        except VideoError as exc:
            self._error(type(exc).__name__, str(exc))
            return StepResult("error", frame_id=fid, error=str(exc))
        except Exception as exc:  # send_binary or a callable failing: the stream goes on
            self._error("internal", f"{type(exc).__name__}: {exc}", exc_info=True)
            return StepResult("error", frame_id=fid, error=str(exc))
        self._stages["send"].add(t_done - t_send)
        self._cpu.add(time.thread_time_ns() - cpu0)
        if not ok:
            self._counts["undeliverable"] += 1
            return StepResult("undeliverable", frame_id=fid, correction=correction, packet_size=len(data))
        if self._last_sent_stamp is not None and stamp <= self._last_sent_stamp:  # cannot happen: guarded above
            self._counts["stale_rejected"] += 1
        self._last_sent_stamp = int(stamp)
        self._counts["sent"] += 1
        self._latency.add(t_done - int(stamp))
        return StepResult("sent", frame_id=fid, correction=correction, packet_size=len(data))

    def _take_token(self, now_ns: int) -> bool:
        rate = self.config.rate_hz
        if rate is None:
            return True
        if self._token_ns is not None:
            self._tokens = min(2.0, self._tokens + max(0, now_ns - self._token_ns) * 1e-9 * rate)
        self._token_ns = now_ns
        if self._tokens >= 1.0 - 1e-9:
            self._tokens -= 1.0
            return True
        return False

    def _operator(self) -> OperatorHead | None:
        if self.operator_head is None:
            return None
        try:
            value = self.operator_head()
        except Exception as exc:
            self._error("operator_head", f"{type(exc).__name__}: {exc}")
            return None
        if value is None:
            return None
        try:
            if isinstance(value, OperatorHead):
                return OperatorHead(normalize_quaternion(value.orientation, "operator_head"), value.seq, value.sent_ns)
            return OperatorHead(normalize_quaternion(value, "operator_head"))
        except Exception as exc:
            self._error("operator_head", f"unusable operator head orientation: {exc}")
            return None

    def _robot_flags(self) -> Flags:
        if self.robot_flags is None:
            return Flags.NONE
        try:
            value = self.robot_flags()
        except Exception as exc:
            self._error("robot_flags", f"{type(exc).__name__}: {exc}")
            return Flags.FAULTED | Flags.BRAKED  # cannot tell: say the worst
        return Flags(int(value or 0)) & (Flags.BRAKED | Flags.FAULTED)

    def _correct(self, frame: CameraFrame) -> tuple[Correction, Flags]:
        t0 = self.clock()
        flags = self._robot_flags()
        q_robot = None
        if self.before_lookup is not None:
            try:
                self.before_lookup()
            except Exception as exc:
                self._error("before_lookup", f"{type(exc).__name__}: {exc}")
        try:
            at = self.history.orientation_at(frame.stamp_ns)
            q_robot = at.quaternion
            if at.extrapolated_ns:
                flags |= Flags.EXTRAPOLATED
                self._counts["extrapolated"] += 1
        except HistoryError as exc:
            self._error("HistoryError", f"frame {frame.frame_id}: {exc}")
        operator = self._operator()
        correction = self.compensator.update(frame.stamp_ns, q_robot, None if operator is None else operator.orientation)
        self._operator_meta = operator
        for flag, name, on in (
            (Flags.ORIENTATION_HELD, "orientation_held", correction.orientation_held),
            (Flags.RATE_LIMITED, "rate_limited", correction.rate_limited),
            (Flags.ANGLE_LIMITED, "angle_limited", correction.angle_limited),
            (Flags.NO_OPERATOR, "no_operator", correction.no_operator),
        ):
            if on:
                flags |= flag
                self._counts[name] += 1
        self.last_correction = correction
        self._stages["lookup"].add(self.clock() - t0)
        return correction, flags

    def _encode(self, frame: CameraFrame, correction: Correction, flags: Flags) -> tuple[FrameHeader, bytes]:
        image, intrinsics = self.encoder.resize(frame.image, frame.intrinsics)
        if self.config.reproject:
            t0 = self.clock()
            image = reproject(image, intrinsics, correction.q_diff, self._optical)
            self._stages["reproject"].add(self.clock() - t0)
            flags |= Flags.REPROJECTED
            self._counts["reprojected"] += 1
        t0 = self.clock()
        jpeg = self.encoder.encode(image)
        self._stages["encode"].add(self.clock() - t0)
        op = self._operator_meta
        header = FrameHeader(
            frame_id=int(frame.frame_id),
            capture_ns=self.wire_clock.to_wire(frame.stamp_ns),
            send_ns=0,
            intrinsics=intrinsics,
            q_robot=correction.q_robot,
            q_operator=correction.q_operator,
            q_diff=correction.q_diff,
            flags=flags,
            raw_angle_deg=correction.raw_angle_deg,
            operator_sent_ns=int(op.sent_ns) if op is not None and op.sent_ns is not None else 0,
            operator_seq=int(op.seq) if op is not None and op.seq is not None else -1,
            payload_format=PAYLOAD_JPEG,
        )
        return header, jpeg

    def _stamp_send(self, encoded: tuple[FrameHeader, bytes], t_send_ns: int) -> bytes:
        header, jpeg = encoded
        return pack_frame(replace(header, send_ns=self.wire_clock.to_wire(t_send_ns)), jpeg)

    # --- diagnostics -------------------------------------------------------------------------

    def _error(self, kind: str, message: str, exc_info: bool = False) -> None:
        self._errors[kind] += 1
        self._last_error = f"{kind}: {message}"
        if self._log_throttle.admit(kind).log:  # the count says how many there were; no suppressed note needed
            log.warning("video stream: %s: %s (%d so far)", kind, message, self._errors[kind], exc_info=exc_info)

    def stats(self) -> VideoStats:
        """A snapshot of the counters."""
        c = self._counts
        return VideoStats(
            sent=c["sent"],
            undeliverable=c["undeliverable"],
            no_consumer=c["no_consumer"],
            dropped=c["dropped"],
            rate_skipped=c["rate_skipped"],
            stale_rejected=c["stale_rejected"],
            errors=dict(self._errors),
            extrapolated=c["extrapolated"],
            orientation_held=c["orientation_held"],
            rate_limited=c["rate_limited"],
            angle_limited=c["angle_limited"],
            reprojected=c["reprojected"],
            last_error=self._last_error,
            source=self.source.stats(),
        )

    def latencies_ns(self) -> NDArray[np.int64]:
        """Capture -> packet handed to the link [ns], per sent frame (the newest ``samples``)."""
        return self._latency.values()

    def cpu_ns(self) -> NDArray[np.int64]:
        """Thread CPU time per streamed frame [ns] (look-up, compensation, reprojection, encoding, packing)."""
        return self._cpu.values()

    def stage_ns(self, stage: str) -> NDArray[np.int64]:
        """Durations of one stage [ns]: ``lookup``, ``reproject``, ``encode``, ``send``."""
        return self._stages[stage].values()
