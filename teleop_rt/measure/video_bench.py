"""The video benchmark's engine (``teleop-rt measure video``; :mod:`teleop_rt.measure.video_stage` is its report and CLI).

One run, in real time, over a real operator link (the caller passes its
``send_binary`` and a URL + token a v1 client can connect to):

* a synthetic camera thread publishes frames of a detailed texture at
  ``camera_fps`` (stamped the moment each image is ready, as ``grab()``
  returning would), at 640x480 then 1280x720;
* a state thread feeds the history with a lagging neck's joint states
  (:class:`~video.trace.NeckTrace`, 300 ms lag, saturating at the neck's
  velocity limit) at ``state_hz``; the operator head comes from the same
  trace as a 72 Hz headset would send it;
* the project's :class:`~video.streamer.VideoStreamer` streams; a v1
  WebSocket client in the same process receives every packet, so
  "capture -> received" (monotonic clock, one machine) is an upper bound of
  capture -> bytes on the socket;
* the naive baseline at 640x480: a timer loop at ``rate_hz`` that takes the
  newest frame, stamps it with the *newest* joint state (no history) and
  sends it (what a first implementation does);
* every received packet is scored: the screen a client places from it
  (``q_head(seq) * q_diff``) against the true camera direction at capture,
  beside a head-locked screen (``q_head`` at reception).
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from kinematics.description import RobotDescription
from kinematics.robot_interface import CameraFrame
from kinematics.support.clock import WireClock
from video.compensation import ComfortConfig, angle_deg, rms, rotation_difference, screen_orientation
from video.encoder import EncoderConfig, JpegEncoder
from video.history import JointStateHistory
from video.packet import Flags, FrameHeader, pack_frame, parse_frame
from video.reproject import reproject
from video.sources import PushFrameSource, guess_intrinsics
from video.streamer import OperatorHead, VideoStreamConfig, VideoStreamer
from video.trace import NeckTrace, NeckTraceConfig, SkyScene, TraceOrientations

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
RESOLUTIONS = ((640, 480), (1280, 720))


@dataclass(frozen=True)
class VideoBenchConfig:
    """What the benchmark runs.

    Attributes:
        duration_s: seconds per phase (ours at each resolution, then the naive baseline at the first).
        resolutions: (width, height) of the camera, in order.
        camera_fps: the synthetic camera's rate.
        rate_hz: the stream's rate.
        quality: JPEG quality.
        reproject: stream reprojected frames (the head-locked client's path).
        state_hz: joint-state rate into the history.
        headset_hz: operator head sample rate.
        link_delay_s: assumed one-way link delay for the operator's samples (the socket here is loopback).
        baseline: also run the naive streamer.
        seed: the neck trace and the texture.
    """

    duration_s: float = 8.0
    resolutions: tuple[tuple[int, int], ...] = RESOLUTIONS
    camera_fps: float = 30.0
    rate_hz: float = 30.0
    quality: int = 80
    reproject: bool = False
    state_hz: float = 250.0
    headset_hz: float = 72.0
    link_delay_s: float = 0.015
    baseline: bool = True
    seed: int = 0


@dataclass
class PhaseResult:
    """One phase's per-frame samples."""

    name: str
    width: int
    height: int
    duration_s: float
    latency_ms: FloatArray  # capture -> received by the client
    handoff_ms: FloatArray  # capture -> send_binary returned (streamer side)
    cpu_ms: FloatArray  # streamer thread CPU per frame
    encode_ms: FloatArray
    reproject_ms: FloatArray
    fps_windows: FloatArray  # received frames per 1 s window
    residual_deg: FloatArray  # client screen from the packet vs the true camera at capture
    head_locked_deg: FloatArray  # head-locked screen vs the same truth
    current_head_deg: FloatArray  # q_head(display) * q_diff: a client without a head-pose history
    received: int
    sent: int
    dropped: int
    errors: dict[str, int]
    out_of_order: int  # received packets older than one received before (must be 0)

    @property
    def achieved_fps(self) -> float:
        """Received frames per second over the phase."""
        return self.received / self.duration_s if self.duration_s > 0 else 0.0


@dataclass
class VideoBenchResult:
    """Everything one run measured."""

    config: VideoBenchConfig
    phases: list[PhaseResult]
    reproject_cost_ms: dict[str, FloatArray]  # warp per frame, offline, per resolution
    trace_lag_s: float
    trace_max_neck_speed: float
    neck_velocity_limit: float
    notes: list[str] = field(default_factory=list)


class _Client:
    """A v1 WebSocket client in a thread: hello, then every binary message with its arrival time."""

    def __init__(self, url: str, token: str) -> None:
        self.url, self.token = url, token
        self.received: list[tuple[int, bytes]] = []
        self.error: str | None = None
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bench-video-client", daemon=True)
        self._lock = threading.Lock()

    def start(self, timeout_s: float = 5.0) -> None:
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise RuntimeError(f"benchmark client could not connect to {self.url}: {self.error}")

    def take(self) -> list[tuple[int, bytes]]:
        with self._lock:
            out, self.received = self.received, []
        return out

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(3.0)

    def _run(self) -> None:
        from websockets.sync.client import connect

        try:
            with connect(self.url, open_timeout=5, close_timeout=1, max_size=2**25) as ws:
                ws.send(json.dumps({"type": "hello", "version": 1, "token": self.token, "client": "teleop-rt measure video"}))
                welcome = json.loads(ws.recv(timeout=5))
                if welcome.get("type") != "welcome":
                    self.error = f"not welcomed: {welcome}"
                    return
                self._ready.set()
                while not self._stop.is_set():
                    try:
                        message = ws.recv(timeout=0.2)
                    except TimeoutError:
                        continue
                    t = time.monotonic_ns()
                    if isinstance(message, bytes):
                        with self._lock:
                            self.received.append((t, message))
        except Exception as exc:
            self.error = f"{type(exc).__name__}: {exc}"
            self._ready.set()


class _Rig:
    """Camera thread + state thread on one trace, on the real monotonic clock."""

    def __init__(
        self, trace: NeckTrace, orient: TraceOrientations, history: JointStateHistory, image: NDArray[np.uint8], config: VideoBenchConfig
    ) -> None:
        self.trace, self.orient, self.history, self.config = trace, orient, history, config
        h, w = image.shape[:2]
        self.intrinsics = guess_intrinsics(w, h, 70.0)
        self.image = image
        self.source = PushFrameSource("bench-camera")
        self._stop = threading.Event()
        self.t0_ns = time.monotonic_ns()
        self._threads = [
            threading.Thread(target=self._states, name="bench-states", daemon=True),
            threading.Thread(target=self._camera, name="bench-camera", daemon=True),
        ]

    def trace_time(self, mono_ns: int) -> float:
        return (mono_ns - self.t0_ns) * 1e-9 + 0.5  # the trace is longer than a phase: no wrap-around

    def operator_head(self) -> OperatorHead:
        period = 1.0 / self.config.headset_hz
        k = int(math.floor(((time.monotonic_ns() - self.t0_ns) * 1e-9 - self.config.link_delay_s) / period))
        t = self.t0_ns + int(k * period * 1e9)
        return OperatorHead(self.orient.operator(self.trace_time(t)), seq=k)

    def operator_at_seq(self, seq: int) -> FloatArray:
        return self.orient.operator(self.trace_time(self.t0_ns + int(seq / self.config.headset_hz * 1e9)))

    def start(self) -> None:
        self.history.append(self.t0_ns - 1, self.trace.joints(self.trace.neck_angles(self.trace_time(self.t0_ns))))
        for t in self._threads:
            t.start()

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(2.0)

    def _states(self) -> None:
        period = int(1e9 / self.config.state_hz)
        k = 0
        while not self._stop.is_set():
            k += 1
            due = self.t0_ns + k * period
            delay = due - time.monotonic_ns()
            if delay > 0:
                self._stop.wait(delay * 1e-9)
            self.history.append(due, self.trace.joints(self.trace.neck_angles(self.trace_time(due))))

    def _camera(self) -> None:
        period = 1.0 / self.config.camera_fps
        k = 0
        next_s = time.monotonic()
        while not self._stop.is_set():
            k += 1
            image = np.roll(self.image, (k * 3) % 64, axis=1)  # a new picture each frame, same content statistics
            image.setflags(write=False)
            stamp = time.monotonic_ns()  # the image is ready now: grab() would return now
            self.source.publish(CameraFrame(stamp_ns=stamp, image=image, camera="head", intrinsics=self.intrinsics, frame_id=k))
            next_s += period
            delay = next_s - time.monotonic()
            if delay < -period:
                next_s = time.monotonic()
            elif delay > 0:
                self._stop.wait(delay)


class _NaiveStreamer:
    """The baseline: every 1/rate a timer wakes, takes the newest frame and the *newest* joint state, encodes, sends."""

    def __init__(self, rig: _Rig, send_binary: Callable[[bytes], bool], config: VideoBenchConfig, wire: WireClock) -> None:
        self.rig, self.send_binary, self.config, self.wire = rig, send_binary, config, wire
        self.encoder = JpegEncoder(EncoderConfig(quality=config.quality))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bench-naive", daemon=True)
        self.sent = 0
        self.handoff_ns: list[int] = []
        self.cpu_ns: list[int] = []

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)

    def _run(self) -> None:
        last = None
        while not self._stop.is_set():
            time.sleep(1.0 / self.config.rate_hz)
            frame = self.rig.source.read_latest()
            if frame is None or frame is last:
                continue
            last = frame
            c0 = time.thread_time_ns()
            latest = self.rig.history.latest_orientation()
            q = latest[1] if latest is not None else np.array([0.0, 0.0, 0.0, 1.0])
            op = self.rig.operator_head()
            diff = rotation_difference(op.orientation, q)
            jpeg = self.encoder.encode(frame.image)
            header = FrameHeader(
                frame_id=frame.frame_id,
                capture_ns=self.wire.to_wire(frame.stamp_ns),
                send_ns=self.wire.to_wire(time.monotonic_ns()),
                intrinsics=frame.intrinsics,
                q_robot=q,
                q_operator=op.orientation,
                q_diff=diff,
                flags=Flags.NONE,
                raw_angle_deg=0.0,
                operator_seq=int(op.seq or 0),
            )
            self.send_binary(pack_frame(header, jpeg))
            self.handoff_ns.append(time.monotonic_ns() - frame.stamp_ns)
            self.cpu_ns.append(time.thread_time_ns() - c0)
            self.sent += 1


def _ms(ns: object) -> FloatArray:
    """Nanoseconds -> milliseconds, as float64."""
    return np.asarray(ns, dtype=np.float64) * 1e-6


def _score(
    rig: _Rig, received: list[tuple[int, bytes]], wire: WireClock
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, int]:
    latency: list[float] = []
    residual: list[float] = []
    locked: list[float] = []
    current: list[float] = []
    arrivals: list[int] = []
    out_of_order = 0
    newest = -1
    for t_recv, data in received:
        h = parse_frame(data).header
        capture_mono = wire.from_wire(h.capture_ns)
        if h.capture_ns < newest:
            out_of_order += 1
        newest = max(newest, h.capture_ns)
        latency.append((t_recv - capture_mono) * 1e-6)
        arrivals.append(t_recv)
        truth = rig.orient.camera(rig.trace_time(capture_mono))
        residual.append(angle_deg(screen_orientation(rig.operator_at_seq(h.operator_seq), h.q_diff), truth))
        t_display = t_recv + int(rig.config.link_delay_s * 1e9)  # the downlink's delay, as the uplink's
        head_now = rig.orient.operator(rig.trace_time(t_display))
        locked.append(angle_deg(head_now, truth))
        current.append(angle_deg(screen_orientation(head_now, h.q_diff), truth))
    arr = np.array(arrivals, dtype=np.int64)
    fps = np.array([])
    if arr.size > 1:
        edges = np.arange(arr[0], arr[-1], 1_000_000_000)
        fps = np.array(
            [np.count_nonzero((arr >= e) & (arr < e + 1_000_000_000)) for e in edges[:-1]]
            or [arr.size / max(1e-9, (arr[-1] - arr[0]) * 1e-9)],
            dtype=np.float64,
        )
    return np.array(latency), np.array(residual), np.array(locked), np.array(current), fps, out_of_order


def run_video_bench(
    description: RobotDescription,
    config: VideoBenchConfig,
    send_binary: Callable[[bytes], bool],
    url: str,
    token: str,
    progress: Callable[[str], None] | None = None,
) -> VideoBenchResult:
    """Run every phase (see the module doc) and return the samples."""
    say = progress or (lambda s: None)
    n_phases = len(config.resolutions) + (1 if config.baseline else 0)
    trace = NeckTrace(description, NeckTraceConfig(duration_s=config.duration_s + 3.0, seed=config.seed))
    probe = JointStateHistory(description)
    orient = TraceOrientations(trace, probe)
    scene = SkyScene(seed=config.seed, waves=12, detail=40.0)
    say("rendering the synthetic camera's images")
    images = {}
    for w, h in config.resolutions:
        k = guess_intrinsics(w, h, 70.0)
        base = scene.render(orient.camera(1.0), k).astype(np.int16)
        noise = np.random.default_rng(config.seed).normal(0, 3, base.shape)
        images[(w, h)] = np.clip(base + noise, 0, 255).astype(np.uint8)
    reproject_cost: dict[str, FloatArray] = {}
    q_off = np.array([0.0, 0.05, 0.08, 1.0]) / np.linalg.norm([0.0, 0.05, 0.08, 1.0])
    for (w, h), img in images.items():
        k = guess_intrinsics(w, h, 70.0)
        samples = []
        for _ in range(30):
            t0 = time.perf_counter_ns()
            reproject(img, k, q_off)
            samples.append((time.perf_counter_ns() - t0) * 1e-6)
        reproject_cost[f"{w}x{h}"] = np.array(samples)

    client = _Client(url, token)
    client.start()
    phases: list[PhaseResult] = []
    try:
        plan = [("ours", r) for r in config.resolutions] + ([("naive", config.resolutions[0])] if config.baseline else [])
        for i, (kind, (w, h)) in enumerate(plan, 1):
            say(f"phase {i}/{n_phases}: {kind} streamer at {w}x{h}, {config.duration_s:g} s")
            history = JointStateHistory(description, capacity=2048)
            rig = _Rig(trace, TraceOrientations(trace, history), history, images[(w, h)], config)
            wire = WireClock()
            client.take()
            rig.start()
            time.sleep(0.2)  # the history fills
            if kind == "ours":
                streamer = VideoStreamer(
                    rig.source,
                    history,
                    send_binary,
                    operator_head=rig.operator_head,
                    config=VideoStreamConfig(
                        rate_hz=config.rate_hz,
                        encoder=EncoderConfig(quality=config.quality),
                        reproject=config.reproject,
                        comfort=ComfortConfig(),
                    ),
                    wire_clock=wire,
                )
                streamer.start()
                time.sleep(config.duration_s)
                streamer.stop()
                handoff = _ms(streamer.latencies_ns())
                cpu = _ms(streamer.cpu_ns())
                enc = _ms(streamer.stage_ns("encode"))
                rep = _ms(streamer.stage_ns("reproject"))
                st = streamer.stats()
                sent, dropped, errors = st.sent, st.dropped, st.errors
            else:
                naive = _NaiveStreamer(rig, send_binary, config, wire)
                naive.start()
                time.sleep(config.duration_s)
                naive.stop()
                handoff = _ms(naive.handoff_ns)
                cpu = _ms(naive.cpu_ns)
                enc, rep = _ms([]), _ms([])
                sent, dropped, errors = naive.sent, 0, {}
            time.sleep(0.2)  # the last packets arrive
            rig.stop()
            received = client.take()
            latency, residual, locked, current, fps, ooo = _score(rig, received, wire)
            phases.append(
                PhaseResult(
                    name=kind,
                    width=w,
                    height=h,
                    duration_s=config.duration_s,
                    latency_ms=latency,
                    handoff_ms=handoff,
                    cpu_ms=cpu,
                    encode_ms=enc,
                    reproject_ms=rep,
                    fps_windows=fps,
                    residual_deg=residual,
                    head_locked_deg=locked,
                    current_head_deg=current,
                    received=len(received),
                    sent=sent,
                    dropped=dropped,
                    errors=errors,
                    out_of_order=ooo,
                )
            )
    finally:
        client.stop()
    if client.error:
        log.warning("benchmark client: %s", client.error)
    vlim = float(trace.velocity_limit[0])
    return VideoBenchResult(
        config=config,
        phases=phases,
        reproject_cost_ms=reproject_cost,
        trace_lag_s=trace.lag_s(0),
        trace_max_neck_speed=float(trace.neck_speed().max()),
        neck_velocity_limit=vlim,
    )


def summary_lines(result: VideoBenchResult) -> list[str]:
    """Human-readable per-phase lines (the report's notes)."""
    out = [
        f"trace: neck lags the operator by {result.trace_lag_s * 1e3:.0f} ms (yaw cross-correlation), "
        f"top neck speed {result.trace_max_neck_speed:.2f} rad/s (limit {result.neck_velocity_limit:.2f})"
    ]
    for p in result.phases:
        out.append(
            f"{p.name} {p.width}x{p.height}: received {p.received} ({p.achieved_fps:.1f} fps), sent {p.sent}, dropped {p.dropped}, "
            f"out of order {p.out_of_order}, errors {sum(p.errors.values())}; residual rms {rms(p.residual_deg):.3f} deg vs head-locked {rms(p.head_locked_deg):.2f} deg"
        )
    return out
