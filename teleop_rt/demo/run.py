"""``teleop-rt demo``: the stand-in driven through the real operator link by the built-in operator.

Headless. Writes into the output folder what a person wants to look at:
``demo.mp4`` (head camera beside an outside view, with the loop's mode
overlaid) and ``summary.json`` (timing and tracking), and prints a summary.
"""

from __future__ import annotations

import json
import logging
import secrets
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

import numpy as np

from kinematics.fk import ForwardKinematics
from kinematics.rotations import matrix_to_quaternion, quaternion_angle
from teleop_rt.demo.operator_client import OperatorClient, OperatorClientConfig
from teleop_rt.demo.trace import OperatorState
from teleop_rt.measure.report import Figure
from teleop_rt.runtime import Runtime, RuntimeConfig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DemoConfig:
    """What the demo runs and writes."""

    duration_s: float = 20.0
    out_dir: Path = Path("out/demo")
    protocol: Literal["v1", "legacy"] = "v1"
    operator_rate_hz: float = 60.0  # a headset's tracking rate (the authors' app: 10 Hz)
    video: bool = True
    video_fps: float = 30.0
    seed: int = 0
    autonomous: bool = False  # the policy drives (runtime.autonomous); the built-in operator is a passive legacy app
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)


@dataclass
class DemoSummary:
    """What the demo measured."""

    figures: dict[str, Figure]
    counts: dict[str, object]
    video_path: Path | None
    summary_path: Path

    def lines(self) -> list[str]:
        """Human-readable summary."""
        out = [f"{name:28} median {f.median:9.3f} {f.unit:4} p99 {f.p99:9.3f} max {f.max:9.3f} (n={f.n})" for name, f in self.figures.items()]
        out += [f"{k:28} {v}" for k, v in self.counts.items()]
        if self.video_path is not None:
            out.append(f"video: {self.video_path}")
        out.append(f"summary: {self.summary_path}")
        return out


def run_demo(config: DemoConfig) -> DemoSummary:
    """Run the demo end to end and write its outputs."""
    import cv2

    out_dir = Path(config.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    token = secrets.token_urlsafe(16)
    cameras = ("head", "overview") if config.video else ("head",)
    link = replace(config.runtime.link, port=0, token=token, allow_legacy=config.protocol == "legacy" or config.autonomous)
    runtime_cfg = replace(config.runtime, link=link, stream_cameras=cameras, sim_seed=config.seed, autonomous=config.autonomous or config.runtime.autonomous)
    video_path = out_dir / "demo.mp4" if config.video else None
    writer = None
    head_errors: list[float] = []
    frames_written = 0
    with Runtime(runtime_cfg) as runtime:
        hook = None
        if runtime_cfg.dataset is not None and config.protocol == "v1":
            # Record one episode: the operator holds the right trigger from 1 s until 1 s before the end.
            def hook(t: float, state: OperatorState) -> OperatorState:
                pressed = 1.0 <= t <= config.duration_s - 1.0
                return replace(state, trigger=(0.0, 1.0 if pressed else 0.0))

        client: OperatorClient | _PassiveApp
        if runtime.policy is not None:  # autonomous: an app that only watches the robot frames coming back
            client = _PassiveApp(f"ws://127.0.0.1:{runtime.link.port}")
        else:
            client = OperatorClient(
                OperatorClientConfig(url=f"ws://127.0.0.1:{runtime.link.port}", protocol=config.protocol, token=token, rate_hz=config.operator_rate_hz),
                hook=hook,
            )
        fk = ForwardKinematics(runtime.description)
        head_frame = runtime.description.frames.head
        client.start()
        try:
            t0 = time.monotonic()
            period = 1.0 / config.video_fps
            k = 0
            while (now := time.monotonic()) - t0 < config.duration_s:
                head_errors.extend(_head_error(runtime, fk, head_frame))
                if config.video:
                    frame = _compose(runtime, now - t0)
                    if frame is not None:
                        if writer is None:
                            h, w = frame.shape[:2]
                            writer = cv2.VideoWriter(str(video_path), cv2.VideoWriter_fourcc(*"mp4v"), config.video_fps, (w, h))
                        writer.write(frame)
                        frames_written += 1
                k += 1
                delay = t0 + k * period - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
        finally:
            client.stop()
            if writer is not None:
                writer.release()
        loop = runtime.loop
        wake = loop.timer.stats()
        link_stats = runtime.link.stats()
        figures = {
            "wake_error_us": Figure.of(wake.wake_errors_ns / 1e3, "us"),
            **{f"{stage}_us": Figure.of(loop.times.samples(stage) / 1e3, "us") for stage in ("retarget", "ik", "smoothing", "backend_io", "tick")},
        }
        if head_errors:
            figures["head_tracking_error_deg"] = Figure.of(np.degrees(head_errors), "deg")
        counts: dict[str, object] = {
            "ticks": wake.ticks,
            "achieved_rate_hz": round(wake.achieved_rate_hz, 2),
            "overruns": wake.overruns,
            "engagements": loop.counters.engagements,
            "holds": loop.supervisor.holds,
            "ik_failures": loop.counters.ik_failures,
            "samples_sent": client.sent,
            "samples_accepted": link_stats.accepted,
            "rejected": dict(link_stats.rejected),
            "statuses_received": len(client.statuses()),
            "stream_frames_received": client.received_binary,  # compensated head-camera frames on the link
            "video_frames": frames_written,
            "operator_error": client.error,
        }
        if runtime.recorder is not None:
            counts["recording"] = runtime.recorder.status()
        if runtime.policy is not None:
            p = runtime.policy
            counts.update(
                mood=p.mood, policy_steps=p.steps, policy_skipped=p.skipped, policy_error=str(p.error) if p.error else None,
                robot_frames_sent=runtime.robot_frames_sent, robot_frames_received=client.received_frames,  # type: ignore[union-attr]
            )
    summary_path = out_dir / "summary.json"
    summary_path.write_text(
        json.dumps({"figures": {k: vars(v) for k, v in figures.items()}, "counts": counts, "video": str(video_path) if video_path else None}, indent=2)
        + "\n"
    )
    return DemoSummary(figures=figures, counts=counts, video_path=video_path if frames_written else None, summary_path=summary_path)


def _head_error(runtime: Runtime, fk: ForwardKinematics, head_frame: str) -> list[float]:
    """Angle [rad] between the operator's (retargeted) head target and the robot's measured head."""
    targets = runtime.source.latest_targets
    state = runtime.backend.read_state()
    if targets is None or state is None:
        return []
    R = fk.frame_transform(state.position, head_frame)[:3, :3]
    return [quaternion_angle(matrix_to_quaternion(R), targets.head_orientation)]


def _compose(runtime: Runtime, t_s: float) -> np.ndarray | None:
    """Head camera beside the outside view, BGR, with the loop's mode written on it."""
    import cv2

    head = runtime.backend.latest_frame("head")
    outside = runtime.backend.latest_frame("overview")
    if head is None or outside is None:
        return None
    left = cv2.cvtColor(np.asarray(head.image), cv2.COLOR_RGB2BGR)
    right = cv2.cvtColor(np.asarray(outside.image), cv2.COLOR_RGB2BGR)
    if right.shape != left.shape:
        right = cv2.resize(right, (left.shape[1], left.shape[0]))
    frame = np.hstack([left, right])
    decision = runtime.loop.last_decision
    mode = decision.mode.value if decision else "starting"
    cv2.putText(frame, f"t={t_s:5.1f}s  {mode}", (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 2, cv2.LINE_AA)
    cv2.putText(frame, "head camera", (10, left.shape[0] - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    cv2.putText(frame, "outside view", (left.shape[1] + 10, left.shape[0] - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    return frame


class _PassiveApp:
    """Autonomous demo: stands in for the authors' app, which only says hello and shows the robot frames it is sent."""

    def __init__(self, url: str) -> None:
        import threading

        self.url = url
        self.sent = 0
        self.received_frames = 0
        self.received_binary = 0
        self.error: str | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="demo-passive-app", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(3.0)

    def statuses(self) -> list[dict[str, object]]:
        return []

    def _run(self) -> None:
        from websockets.sync.client import connect

        from teleop_rt.operator.legacy import HELLO_TEXT

        try:
            with connect(self.url) as ws:
                ws.send(HELLO_TEXT)
                self.sent += 1
                while not self._stop.is_set():
                    try:
                        message = ws.recv(timeout=0.2)
                    except TimeoutError:
                        continue
                    if isinstance(message, bytes):
                        self.received_binary += 1
                    elif '"Head"' in message:
                        self.received_frames += 1
        except Exception as exc:  # noqa: BLE001 - reported in the summary
            if not self._stop.is_set():
                self.error = f"{type(exc).__name__}: {exc}"
