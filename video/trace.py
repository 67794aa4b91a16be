"""Synthetic material for the compensation tests and the benchmark: a lagging neck, a scene at infinity, a lock-step replay.

* :class:`NeckTrace`: an operator head-motion trace (slow sways plus fast
  turns) and a robot neck following it through a pure delay, a first-order
  servo and the description's neck velocity limits: it lags the head by
  ``delay + tau`` (0.3 s by default) on slow motion and falls further
  behind, saturated, on fast turns.
* :class:`SkyScene`: a smooth texture on the sphere at infinity, rendered
  by an exact pinhole camera; rotating the camera about its centre is then
  exactly a homography, so reprojection can be checked pixel by pixel.
* :func:`replay_lockstep`: the real :class:`~video.streamer.VideoStreamer`
  driven on a synthetic clock with joint states, camera frames and operator
  samples from a trace; every packet is parsed and the screen a client
  places from it is compared with the true camera direction at capture.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinematics.description import RobotDescription
from kinematics.robot_interface import CameraFrame, CameraIntrinsics
from kinematics.rotations import quaternion_to_matrix
from kinematics.support.clock import WireClock
from video.compensation import angle_deg, rms, screen_orientation
from video.history import JointStateHistory
from video.packet import parse_frame
from video.reproject import OPTICAL_IN_CAMERA
from video.sources import PushFrameSource, guess_intrinsics
from video.streamer import OperatorHead, VideoStreamConfig, VideoStreamer

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class NeckTraceConfig:
    """The synthetic operator and neck.

    Attributes:
        duration_s: trace length.
        dt_s: integration step of the neck model.
        delay_s: pure delay between the operator's head and the neck's target (link, loop, smoothing).
        servo_tau_s: first-order time constant of the neck servo.
        turn_every_s: mean interval between fast head turns.
        turn_amplitude_rad: size of a fast turn (yaw), done in ``turn_time_s`` (min-jerk): peak speed
            1.875 * amplitude / time, well above the neck's limit.
        seed: the turns' timing and direction.
    """

    duration_s: float = 12.0
    dt_s: float = 0.001
    delay_s: float = 0.1
    servo_tau_s: float = 0.2
    turn_every_s: float = 1.6
    turn_amplitude_rad: float = 0.35
    turn_time_s: float = 0.25
    seed: int = 0


def _min_jerk(s: ArrayLike) -> NDArray[np.float64]:
    u = np.clip(np.asarray(s, dtype=np.float64), 0.0, 1.0)
    return u**3 * (10 - 15 * u + 6 * u * u)


class NeckTrace:
    """Operator head angles and the lagging neck's angles (yaw, pitch, roll) on a fine time grid."""

    def __init__(self, description: RobotDescription, config: NeckTraceConfig | None = None) -> None:
        self.description = description
        self.config = c = config or NeckTraceConfig()
        self.neck_index = np.array(description.group_indices("neck"), dtype=np.intp)
        n = int(round(c.duration_s / c.dt_s)) + 1
        t = np.arange(n) * c.dt_s
        rng = np.random.default_rng(c.seed)
        yaw = 0.35 * np.sin(2 * np.pi * 0.3 * t) + 0.1 * np.sin(2 * np.pi * 0.71 * t + 0.4)
        pitch = 0.18 * np.sin(2 * np.pi * 0.23 * t + 1.0) + 0.05 * np.sin(2 * np.pi * 0.9 * t)
        roll = 0.06 * np.sin(2 * np.pi * 0.17 * t + 2.0)
        level = 0.0
        t_turn = 0.5 + rng.uniform(0, 0.5)
        while t_turn < c.duration_s - c.turn_time_s:
            target = -level if level != 0.0 else c.turn_amplitude_rad * (1 if rng.random() < 0.5 else -1)
            target = float(np.clip(target, -c.turn_amplitude_rad, c.turn_amplitude_rad))
            step = target - level
            yaw += step * _min_jerk((t - t_turn) / c.turn_time_s)
            pitch += (
                0.25
                * abs(step)
                * np.sign(rng.standard_normal())
                * (_min_jerk((t - t_turn) / c.turn_time_s) - _min_jerk((t - t_turn - 0.6) / c.turn_time_s))
            )  # a nod with the turn, back after 0.6 s
            level = target
            t_turn += c.turn_every_s * rng.uniform(0.7, 1.3)
        ops = np.stack([yaw, pitch, roll], axis=1)
        lo, hi = description.lower[self.neck_index] + 0.05, description.upper[self.neck_index] - 0.05
        ops = np.clip(ops, lo, hi)
        vmax = description.velocity[self.neck_index]
        neck = np.zeros_like(ops)
        q = ops[0].copy()
        d = int(round(c.delay_s / c.dt_s))
        for i in range(n):
            neck[i] = q
            target = ops[max(0, i - d)]
            v = np.clip((target - q) / c.servo_tau_s, -vmax, vmax)
            q = q + v * c.dt_s
        self.t_s = t
        self.operator = ops
        self.neck = neck
        self.velocity_limit = vmax

    @property
    def duration_s(self) -> float:
        """Length [s]."""
        return float(self.t_s[-1])

    def _at(self, table: FloatArray, t_s: float) -> FloatArray:
        return np.array([np.interp(t_s, self.t_s, table[:, j]) for j in range(table.shape[1])])

    def operator_angles(self, t_s: float) -> FloatArray:
        """Operator head (yaw, pitch, roll) [rad] at ``t_s``."""
        return self._at(self.operator, t_s)

    def neck_angles(self, t_s: float) -> FloatArray:
        """Neck joints (yaw, pitch, roll) [rad] at ``t_s``."""
        return self._at(self.neck, t_s)

    def joints(self, neck_angles: ArrayLike) -> FloatArray:
        """The full joint vector: rest pose with these neck angles."""
        q = np.array(self.description.rest, dtype=np.float64)
        q[self.neck_index] = np.asarray(neck_angles, dtype=np.float64)
        return q

    def neck_speed(self) -> FloatArray:
        """|dq/dt| of each neck joint over the trace [rad/s]."""
        return np.abs(np.diff(self.neck, axis=0)) / self.config.dt_s

    def lag_s(self, joint: int = 0, max_lag_s: float = 0.6) -> float:
        """The delay that best aligns the neck with the operator (cross-correlation of one joint)."""
        dt = self.config.dt_s
        a, b = self.operator[:, joint], self.neck[:, joint]
        best, best_lag = -math.inf, 0.0
        for k in range(0, int(max_lag_s / dt), 5):
            x, y = a[: a.size - k], b[k:]
            c = float(np.dot(x - x.mean(), y - y.mean()))
            if c > best:
                best, best_lag = c, k * dt
        return best_lag


class SkyScene:
    """A smooth RGB texture on the sphere at infinity (every direction has a colour), seen by a pinhole camera."""

    def __init__(self, seed: int = 0, waves: int = 10, k_min: float = 4.0, k_max: float = 20.0, detail: float = 0.0) -> None:
        """Args:
        seed: the texture.
        waves: sinusoids per channel.
        k_min, k_max: their spatial frequency [rad^-1] on the sphere (k_max 20: a 0.3 rad period).
        detail: amplitude of extra fine waves (k up to 150) that make JPEG work like on a real scene.
        """
        rng = np.random.default_rng(seed)
        self._k: list[FloatArray] = []
        self._phase: list[FloatArray] = []
        self._amp: list[FloatArray] = []
        for _ in range(3):
            dirs = rng.standard_normal((waves, 3))
            dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
            mags = rng.uniform(k_min, k_max, waves)
            ks, amps = dirs * mags[:, None], rng.uniform(0.5, 1.0, waves) * (100.0 / waves)
            if detail > 0:
                fine = rng.standard_normal((waves, 3))
                fine /= np.linalg.norm(fine, axis=1, keepdims=True)
                ks = np.concatenate([ks, fine * rng.uniform(60, 150, waves)[:, None]])
                amps = np.concatenate([amps, np.full(waves, detail / waves)])
            self._k.append(ks)
            self._phase.append(rng.uniform(0, 2 * np.pi, int(ks.shape[0])))
            self._amp.append(amps)

    def render(
        self, q_camera: ArrayLike, intrinsics: CameraIntrinsics, optical_in_camera: ArrayLike = OPTICAL_IN_CAMERA
    ) -> NDArray[np.uint8]:
        """The image of a camera with orientation ``q_camera`` (head-camera frame in the base frame)."""
        k = intrinsics
        R = quaternion_to_matrix(q_camera) @ np.asarray(optical_in_camera, dtype=np.float64)
        u, v = np.meshgrid(np.arange(k.width, dtype=np.float64), np.arange(k.height, dtype=np.float64))
        rays = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u)], axis=-1)
        d = rays @ R.T
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        out = np.empty((k.height, k.width, 3), dtype=np.uint8)
        for c in range(3):
            val = 128.0 + np.sin(d @ self._k[c].T + self._phase[c]) @ self._amp[c]
            out[..., c] = np.clip(val, 0, 255).astype(np.uint8)
        return out


@dataclass(frozen=True)
class ReplayConfig:
    """Timing of the lock-step replay.

    Attributes:
        state_hz: joint-state rate into the history (the stand-in: 250 Hz; the loop: 120 Hz).
        camera_fps: frame rate; ``camera_phase_s`` offsets capture instants from the state grid.
        processing_s: capture -> the streamer takes the frame (render/readout in a real camera).
        link_delay_s: one-way operator link delay (both directions).
        headset_hz: operator sample rate.
        image_width, image_height, hfov_deg: the synthetic camera.
        stream: the streamer's settings.
        start_s: skip the trace's first seconds (the neck settles).
    """

    state_hz: float = 250.0
    camera_fps: float = 30.0
    camera_phase_s: float = 0.0013
    processing_s: float = 0.006
    link_delay_s: float = 0.015
    headset_hz: float = 72.0
    image_width: int = 64
    image_height: int = 48
    hfov_deg: float = 70.0
    stream: VideoStreamConfig = field(default_factory=VideoStreamConfig)
    start_s: float = 0.5


@dataclass
class ReplayResult:
    """Per-frame errors [deg] of the screens a client would place, against the true camera at capture."""

    compensated_deg: FloatArray  # q_head(seq) * q_diff: the documented placement
    current_head_deg: FloatArray  # q_head(display time) * q_diff: a client that keeps no head history
    head_locked_deg: FloatArray  # q_head(display time): what other open systems show
    lag_deg: FloatArray  # operator head vs camera at the capture instant: the neck's lag as an angle
    packets: list[bytes]
    truth: list[FloatArray]  # true camera quaternion at each packet's capture
    operator_at_seq: list[FloatArray]

    @property
    def compensated_rms_deg(self) -> float:
        """RMS of :attr:`compensated_deg`."""
        return rms(self.compensated_deg)

    @property
    def head_locked_rms_deg(self) -> float:
        """RMS of :attr:`head_locked_deg`."""
        return rms(self.head_locked_deg)


class TraceOrientations:
    """FK of a trace: operator head (target of the head frame) and true head camera, by time."""

    def __init__(self, trace: NeckTrace, history: JointStateHistory) -> None:
        self.trace = trace
        self.history = history
        self.head_frame = trace.description.frames.head
        self.camera_frame = trace.description.frames.head_camera

    def operator(self, t_s: float) -> FloatArray:
        """The operator's head mapped into the robot frame: the head frame at the operator's angles."""
        return self.history.frame_quaternion(self.trace.joints(self.trace.operator_angles(t_s)), self.head_frame)

    def camera(self, t_s: float) -> FloatArray:
        """The true head camera orientation at ``t_s``."""
        return self.history.frame_quaternion(self.trace.joints(self.trace.neck_angles(t_s)), self.camera_frame)


def replay_lockstep(trace: NeckTrace, config: ReplayConfig | None = None, scene: SkyScene | None = None) -> ReplayResult:
    """Drive the real streamer on a synthetic clock through ``trace`` and score every packet (see the module doc)."""
    c = config or ReplayConfig()
    description = trace.description
    history = JointStateHistory(description, capacity=2048)
    orient = TraceOrientations(trace, history)
    scene = scene or SkyScene()
    intrinsics = guess_intrinsics(c.image_width, c.image_height, c.hfov_deg)
    t0_ns = 1_000_000_000
    now = [t0_ns]
    source = PushFrameSource("replay")
    packets: list[tuple[int, bytes]] = []

    def send(data: bytes) -> bool:
        packets.append((now[0], data))
        return True

    head_period = 1.0 / c.headset_hz

    def operator_head() -> OperatorHead:
        t = (now[0] - t0_ns) * 1e-9
        k = max(0, int(math.floor((t - c.link_delay_s) / head_period)))
        return OperatorHead(orient.operator(k * head_period), seq=k, sent_ns=t0_ns + int(k * head_period * 1e9))

    streamer = VideoStreamer(
        source, history, send, operator_head=operator_head, config=c.stream, clock=lambda: now[0], wire_clock=WireClock(0)
    )
    events: list[tuple[int, int, int]] = []  # (time ns, order, index): states before captures before processing at equal times
    n_states = int(trace.duration_s * c.state_hz)
    for i in range(n_states):
        events.append((t0_ns + int(round(i * 1e9 / c.state_hz)), 0, i))
    n_frames = int((trace.duration_s - c.processing_s - 0.05) * c.camera_fps)
    for j in range(n_frames):
        cap_ns = int(round((j / c.camera_fps + c.camera_phase_s) * 1e9))
        events.append((t0_ns + cap_ns, 1, j))
        events.append((t0_ns + cap_ns + int(c.processing_s * 1e9), 2, j))
    events.sort()
    frames: dict[int, CameraFrame] = {}
    for t_ns, kind, idx in events:
        now[0] = t_ns
        t_s = (t_ns - t0_ns) * 1e-9
        if kind == 0:
            history.append(t_ns, trace.joints(trace.neck_angles(t_s)))
        elif kind == 1:
            image = scene.render(orient.camera(t_s), intrinsics)
            image.setflags(write=False)
            frames[idx] = CameraFrame(stamp_ns=t_ns, image=image, camera="head", intrinsics=intrinsics, frame_id=idx + 1)
        else:
            frame = frames.pop(idx)
            if (frame.stamp_ns - t0_ns) * 1e-9 < c.start_s:
                continue
            source.publish(frame)
            streamer.step()
    comp: list[float] = []
    cur: list[float] = []
    locked: list[float] = []
    lag: list[float] = []
    truths: list[FloatArray] = []
    ops: list[FloatArray] = []
    for sent_at, data in packets:
        h = parse_frame(data).header
        t_cap = (h.capture_ns - t0_ns) * 1e-9
        t_display = (sent_at - t0_ns) * 1e-9 + c.link_delay_s
        truth = orient.camera(t_cap)
        q_head_seq = orient.operator(h.operator_seq * head_period)
        q_head_now = orient.operator(t_display)
        comp.append(angle_deg(screen_orientation(q_head_seq, h.q_diff), truth))
        cur.append(angle_deg(screen_orientation(q_head_now, h.q_diff), truth))
        locked.append(angle_deg(q_head_now, truth))
        lag.append(angle_deg(orient.operator(t_cap), truth))
        truths.append(truth)
        ops.append(q_head_seq)
    return ReplayResult(
        compensated_deg=np.array(comp),
        current_head_deg=np.array(cur),
        head_locked_deg=np.array(locked),
        lag_deg=np.array(lag),
        packets=[p for _, p in packets],
        truth=truths,
        operator_at_seq=ops,
    )
