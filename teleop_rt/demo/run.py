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
from typing import TYPE_CHECKING, Any, Literal, Protocol

import numpy as np

from kinematics.description import load_description
from kinematics.fk import ForwardKinematics
from kinematics.rotations import matrix_to_quaternion, quaternion_angle
from teleop_rt.demo import OPERATOR_RATE_HZ
from teleop_rt.demo.layout import COMPOSER_MODULE, OPERATOR_MODULE
from teleop_rt.demo.operator_client import OperatorClient, OperatorClientConfig
from teleop_rt.measure.report import Figure
from teleop_rt.runtime import Runtime, RuntimeConfig

if TYPE_CHECKING:
    from teleop_rt.measure.floor import MachineFloor
    from teleop_rt.measure.paced import PacedRun

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DemoConfig:
    """What the demo runs and writes."""

    duration_s: float = 20.0
    out_dir: Path = Path("out/demo")
    protocol: Literal["v1", "legacy"] = "v1"
    operator_rate_hz: float = OPERATOR_RATE_HZ  # teleop_rt.demo says why not 72 (the authors' app sends 10 Hz)
    video: bool = True
    video_fps: float = 30.0
    seed: int = 0
    autonomous: bool = False  # the policy drives (runtime.autonomous); the built-in operator is a passive legacy app
    # "processes": the stand-in (physics, rendering), the MP4 composer and the built-in operator each run in a process
    # of their own, so the control loop's process holds the loop, the link and the video stream only.
    # "threads": all in this process (the in-process stand-in; tests and comparisons).
    layout: Literal["processes", "threads"] = "processes"
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    # before the runtime starts, the machine's own floor (teleop_rt.measure.floor: a spin-gap probe and a bare
    # SCHED_FIFO sleep loop, floor_s each; 0: none) and the whole-body IK alone paced at 120 Hz (ik_probe_ticks
    # solves; 0: none), so the summary states issue 13's goals against them: the wake-up error p99 within 1.5 x the
    # bare loop's, the tick p99 within the IK alone plus what the host takes from a 1 ms compute
    floor_s: float = 1.0
    ik_probe_ticks: int = 240


@dataclass
class DemoSummary:
    """What the demo measured."""

    figures: dict[str, Figure]
    counts: dict[str, object]
    video_path: Path | None
    summary_path: Path

    def lines(self) -> list[str]:
        """Human-readable summary."""
        out = [
            f"{name:28} median {f.median:9.3f} {f.unit:4} p99 {f.p99:9.3f} max {f.max:9.3f} (n={f.n})" for name, f in self.figures.items()
        ]
        out += [f"{k:28} {v}" for k, v in self.counts.items()]
        if self.video_path is not None:
            out.append(f"video: {self.video_path}")
        out.append(f"summary: {self.summary_path}")
        return out  # where all of it is and how to watch it: the CLI's last line (teleop_rt.cli._outputs_line)


def run_demo(config: DemoConfig) -> DemoSummary:
    """Run the demo end to end and write its outputs."""
    if config.layout == "processes" and config.runtime.backend == "sim":  # the stand-in becomes a child process
        config = replace(config, runtime=replace(config.runtime, backend="standin"))
    return _run(config)


def _run(config: DemoConfig) -> DemoSummary:
    """The demo on the runtime config's backend. On a Zenoh backend (the stand-in as a child, or drivers already
    running) the operator and the composer run as processes too, the composer on the backend's first endpoint."""
    out_dir = Path(config.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    token = secrets.token_urlsafe(16)
    cameras = ("head", "overview") if config.video else ("head",)
    link = replace(config.runtime.link, port=0, token=token, allow_legacy=config.protocol == "legacy" or config.autonomous)
    runtime_cfg = replace(
        config.runtime, link=link, stream_cameras=cameras, sim_seed=config.seed, autonomous=config.autonomous or config.runtime.autonomous
    )
    video_path = out_dir / "demo.mp4" if config.video else None
    head_errors: list[float] = []
    floor, ik_alone = _machine_floor(config)  # before anything of ours runs
    with Runtime(runtime_cfg) as runtime:
        from drivers.backend import ZenohBackend

        separate = isinstance(runtime.backend, ZenohBackend)  # the robot is another process: so are operator and composer
        if separate:
            from teleop_rt.measure.standin import wait_alive

            wait_alive(runtime.backend, 30.0)  # the operator's first samples engage: the robot must be there
        url = f"ws://127.0.0.1:{runtime.link.port}"
        record = runtime_cfg.dataset is not None and config.protocol == "v1"
        client: _Operator
        passive: _PassiveApp | None = None
        if runtime.policy is not None:  # autonomous: an app that only watches the robot frames coming back
            client = passive = _PassiveApp(url)
        elif separate:
            client = _OperatorChild(url, config, token, record)
        else:
            client = _OperatorThread(url, config, token, record)
        composer: _Composer | None = None
        if video_path is not None:
            endpoint = _camera_endpoint(runtime) if separate else None
            composer = _ComposerChild(endpoint, video_path, config) if endpoint else _ComposerThread(runtime, video_path, config.video_fps)
        fk = ForwardKinematics(runtime.description)
        head_frame = runtime.description.frames.head
        if composer is not None:
            composer.start()
        client.start()
        try:
            t0 = time.monotonic()
            period = 1.0 / config.video_fps
            k = 0
            while (now := time.monotonic()) - t0 < config.duration_s:
                head_errors.extend(_head_error(runtime, fk, head_frame))
                if composer is not None:
                    decision = runtime.loop.last_decision
                    composer.frame(now - t0, decision.mode.value if decision else "starting")
                k += 1
                delay = t0 + k * period - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
        finally:
            client.stop()
            frames_written = composer.stop() if composer is not None else 0
        loop = runtime.loop
        wake = loop.timer.stats()
        link_stats = runtime.link.stats()
        figures = {
            "wake_error_us": Figure.of(wake.wake_errors_ns / 1e3, "us"),
            **{
                f"{stage}_us": Figure.of(loop.times.samples(stage) / 1e3, "us")
                for stage in ("retarget", "ik", "ik_cpu", "smoothing", "backend_io", "tick")
            },
        }
        if head_errors:
            figures["head_tracking_error_deg"] = Figure.of(np.degrees(head_errors), "deg")
        goals = _floor_goals(figures, floor, ik_alone)
        peak = getattr(runtime.backend, "peak_speed", None)
        counts: dict[str, object] = {
            "layout": config.layout,
            "ticks": wake.ticks,
            "achieved_rate_hz": round(wake.achieved_rate_hz, 2),
            "overruns": wake.overruns,
            "overrun_percent": round(100.0 * wake.overruns / max(1, wake.ticks), 3),
            "engagements": loop.counters.engagements,
            "holds": loop.supervisor.holds,
            "ik_failures": loop.counters.ik_failures,
            "peak_joint_speed": None if peak is None else _peak_text(peak(), runtime.description),
            "samples_sent": client.sent,
            "samples_accepted": link_stats.accepted,
            "rejected": dict(link_stats.rejected),
            "statuses_received": client.statuses_received,
            "stream_frames_received": client.received_binary,  # compensated head-camera frames on the link
            "video_frames": frames_written,
            "operator_error": client.error,
        }
        arrival = runtime.telemetry.summary("arrival_to_command")  # operator sample received -> its command sent
        counts["arrival_to_command_ms"] = None if arrival is None else arrival.as_dict()
        counts["link_process"] = hasattr(runtime.link, "status_fields")  # the link in its own process (teleop_rt.link_proxy)
        if composer is not None and composer.error:
            counts["composer_error"] = composer.error
        counts["scheduling"] = _scheduling(runtime, client, composer)
        if floor is not None:
            counts["machine_floor"] = floor.note()
        counts.update(goals)
        if runtime.recorder is not None:
            counts["recording"] = runtime.recorder.status()
        if runtime.policy is not None:
            p = runtime.policy
            counts.update(
                mood=p.mood,
                policy_steps=p.steps,
                policy_skipped=p.skipped,
                policy_error=str(p.error) if p.error else None,
                robot_frames_sent=runtime.robot_frames_sent,
                robot_frames_received=passive.received_frames if passive is not None else None,
            )
    summary_path = out_dir / "summary.json"
    summary_path.write_text(
        json.dumps(
            {"figures": {k: vars(v) for k, v in figures.items()}, "counts": counts, "video": str(video_path) if video_path else None},
            indent=2,
        )
        + "\n"
    )
    return DemoSummary(figures=figures, counts=counts, video_path=video_path if frames_written else None, summary_path=summary_path)


# -- the machine's floor and issue 13's goals against it ------------------------------------------------------


def _machine_floor(config: DemoConfig) -> tuple[MachineFloor | None, PacedRun | None]:
    """The floor probes and the IK alone, paced, as ``measure loop`` runs them (None where switched off)."""
    from teleop_rt.measure.floor import measure_floor
    from teleop_rt.measure.ik_stage import ik_alone_paced

    floor = measure_floor(config.floor_s) if config.floor_s > 0 else None
    ik_alone = None
    if config.ik_probe_ticks > 0:
        ik_alone = ik_alone_paced(load_description(config.runtime.robot), config.ik_probe_ticks, realtime=config.runtime.loop.realtime)
    return floor, ik_alone


def _floor_goals(figures: dict[str, Figure], floor: MachineFloor | None, ik_alone: PacedRun | None) -> dict[str, object]:
    """Adds the floor's figures and the IK alone to ``figures``; returns the goals' lines for the counts."""
    from teleop_rt.measure.loop_report import WAKE_FLOOR_GOAL, tick_floor_goal, wake_floor_goal

    goals: dict[str, object] = {}
    if floor is not None:
        figures.update({f"{name}_us": figure for name, figure in floor.figures().items()})
        bare = figures["floor_sleep_wake_error_us"].p99
        if bare > 0:
            wake = wake_floor_goal(figures["wake_error_us"].p99, bare)
            goals["goal_wake_p99_vs_floor"] = (
                f"{wake.value:.1f} / {bare:.1f} us = {wake.value / bare:.2f} x "
                f"(goal < {WAKE_FLOOR_GOAL:g} x: {'holds' if wake.holds else 'missed'})"
            )
    if ik_alone is not None:
        alone = figures["ik_alone_paced_us"] = Figure.of(ik_alone.times_us, "us")
        steal = figures.get("floor_steal_1ms_us")
        if steal is not None:
            tick = tick_floor_goal(figures["tick_us"].p99, alone.p99, steal.p99)
            goals["goal_tick_p99_vs_ik_alone_plus_floor"] = (
                f"{tick.value:.0f} / ({alone.p99:.0f} + {steal.p99:.0f}) us = {tick.value / tick.limit:.2f} x "
                f"(goal < 1: {'holds' if tick.holds else 'missed'})"
            )
    return goals


# -- the built-in operator, in this process or its own ---------------------------------------------------------


class _Operator(Protocol):
    sent: int
    received_binary: int
    error: str | None

    @property
    def statuses_received(self) -> int: ...

    def start(self) -> None: ...

    def stop(self) -> None: ...


class _OperatorThread:
    """The built-in operator on a thread of this process (``layout="threads"``)."""

    def __init__(self, url: str, config: DemoConfig, token: str, record: bool) -> None:
        from teleop_rt.demo.operator_process import HoldTrigger

        self._client = OperatorClient(
            OperatorClientConfig(url=url, protocol=config.protocol, token=token, rate_hz=config.operator_rate_hz),
            hook=HoldTrigger(config.duration_s) if record else None,
        )

    sent = property(lambda self: self._client.sent)
    received_binary = property(lambda self: self._client.received_binary)
    error = property(lambda self: self._client.error)
    statuses_received = property(lambda self: len(self._client.statuses()))

    def start(self) -> None:
        self._client.start()

    def stop(self) -> None:
        self._client.stop()


class _OperatorChild:
    """The built-in operator as ``python -m teleop_rt.demo.operator_process`` (a headset is another machine too)."""

    def __init__(self, url: str, config: DemoConfig, token: str, record: bool) -> None:
        from drivers.testing import DriverProcess

        args = [
            "--url",
            url,
            "--protocol",
            config.protocol,
            "--rate",
            f"{config.operator_rate_hz:g}",
            "--duration",
            f"{config.duration_s + 30:g}",
        ]
        args += ["--realtime", config.runtime.processes.when(config.runtime.loop.realtime).operator.spec()]
        self._proc = DriverProcess(
            args + (["--record"] if record else []), module=OPERATOR_MODULE, env={"TELEOP_RT_TOKEN": token}, stdin=True
        )
        self.sent = self.received_binary = self.statuses_received = 0
        self.error: str | None = None
        self.realtime: object = None  # the scheduling the child reported (drivers.realtime)
        self._duration_s = config.duration_s

    def start(self) -> None:
        self._proc.start()

    def stop(self) -> None:
        result = _stop_child(self._proc)
        if result is None:
            self.error = "the operator process ended without a summary: " + "".join(self._proc.output[-5:]).strip()
            return
        self.sent, self.received_binary, self.statuses_received = (
            int(result["sent"]),
            int(result["received_binary"]),
            int(result["statuses"]),
        )
        self.realtime = result.get("realtime")
        self.error = _error_of(result)


# -- the MP4 composer, in this process or its own ------------------------------------------------------------------


class _Composer(Protocol):
    error: str | None

    def start(self) -> None: ...

    def frame(self, t_s: float, mode: str) -> None: ...

    def stop(self) -> int: ...


class _ComposerThread:
    """Composes in the demo's own loop (``layout="threads"``): both cameras from the in-process stand-in."""

    def __init__(self, runtime: Runtime, path: Path, fps: float) -> None:
        self._runtime, self._path, self._fps = runtime, path, fps
        self._writer: Any = None
        self.frames = 0
        self.error: str | None = None

    def start(self) -> None:
        pass

    def frame(self, t_s: float, mode: str) -> None:
        import cv2

        from teleop_rt.demo.composer import compose

        head = self._runtime.backend.latest_frame("head")
        outside = self._runtime.backend.latest_frame("overview")
        if head is None or outside is None:
            return
        image = compose(np.asarray(head.image), np.asarray(outside.image), t_s, mode)
        if self._writer is None:
            h, w = image.shape[:2]
            self._writer = cv2.VideoWriter(str(self._path), cv2.VideoWriter.fourcc(*"mp4v"), self._fps, (w, h))
        self._writer.write(image)
        self.frames += 1

    def stop(self) -> int:
        if self._writer is not None:
            self._writer.release()
        return self.frames


class _ComposerChild:
    """``python -m teleop_rt.demo.composer`` on the stand-in's camera keys; the loop's mode is forwarded on change."""

    def __init__(self, endpoint: str, path: Path, config: DemoConfig) -> None:
        from drivers.testing import DriverProcess

        # The child runs in the repository root (drivers.testing.DriverProcess), not our cwd: an absolute path.
        out = str(path.resolve())
        args = ["--connect", endpoint, "--out", out, "--fps", f"{config.video_fps:g}", "--duration", f"{config.duration_s + 30:g}"]
        args += ["--realtime", config.runtime.processes.when(config.runtime.loop.realtime).composer.spec()]
        self._proc = DriverProcess(args, module=COMPOSER_MODULE, stdin=True)
        self._mode: str | None = None
        self.error: str | None = None
        self.realtime: object = None  # the scheduling the child reported (drivers.realtime)

    def start(self) -> None:
        self._proc.start()

    def frame(self, t_s: float, mode: str) -> None:
        if mode != self._mode and self._proc.send_line(f"mode {mode}"):
            self._mode = mode

    def stop(self) -> int:
        result = _stop_child(self._proc)
        if result is None:
            self.error = "the composer ended without a summary: " + "".join(self._proc.output[-5:]).strip()
            return 0
        self.error = _error_of(result)
        self.realtime = result.get("realtime")
        return int(result["frames"])


def _camera_endpoint(runtime: Runtime) -> str | None:
    """Where a composer process finds the cameras: the stand-in child's endpoint, or the backend's first; None: unknown
    (a deployment's session file names them), then the composer runs in this process on the backend's frames."""
    if runtime.standin is not None:
        return runtime.standin.endpoint
    from drivers.backend import ZenohBackend

    backend = runtime.backend
    connect = backend.config.connect if isinstance(backend, ZenohBackend) else None
    return connect[0] if connect else None


def _scheduling(runtime: Runtime, client: object, composer: object) -> dict[str, object]:
    """What each process runs with, as each reported it: the loop's thread, the stand-in (its status), the operator
    and the composer (their summaries); None for a part in this process or one that did not say."""
    out: dict[str, object] = {"loop": runtime.loop.scheduling}
    if runtime.standin is not None:
        from drivers.backend import ZenohBackend

        status = runtime.backend.driver_status("sim") if isinstance(runtime.backend, ZenohBackend) else None
        out["standin"] = None if status is None else status.get("realtime")
    out["operator"] = getattr(client, "realtime", None)
    out["composer"] = getattr(composer, "realtime", None)
    out["link"] = getattr(runtime.link, "realtime", None)  # the link process's report; None: the link is in this process
    # the loop process's other threads, lifted below the loop when nothing heavy runs here; None: left as they were
    out["loop_process_threads"] = None if runtime.thread_lift is None else runtime.thread_lift.as_dict()
    return out


def _error_of(summary: dict[str, Any]) -> str | None:
    """A child's summary's ``error`` (None: it had none)."""
    error = summary.get("error")
    return None if error is None else str(error)


def _stop_child(proc: Any, timeout_s: float = 20.0) -> dict[str, Any] | None:
    """Close the child's stdin (it finishes and prints its JSON summary), wait for it, return the summary."""
    import subprocess

    if proc.proc is not None and proc.proc.stdin is not None:
        try:
            proc.proc.stdin.close()
        except OSError:
            pass
    try:
        if proc.proc is not None:
            proc.proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.terminate()
    deadline = time.monotonic() + 2.0  # the pump thread may still be reading its last lines
    while time.monotonic() < deadline:
        for line in reversed(proc.output):
            if line.startswith("{"):
                try:
                    parsed: dict[str, Any] = json.loads(line)  # a JSON object of the child's counts
                    return parsed
                except ValueError:
                    return None
        time.sleep(0.02)
    return None


def _peak_text(peak: np.ndarray, description: Any) -> str:
    """The fastest joint measured at the robot, against its velocity limit."""
    ratio = peak / description.velocity
    i = int(np.argmax(ratio))
    return f"{description.joint_names[i]} {peak[i]:.3f} rad/s = {ratio[i]:.3f} x its limit"


def _head_error(runtime: Runtime, fk: ForwardKinematics, head_frame: str) -> list[float]:
    """Angle [rad] between the operator's (retargeted) head target and the robot's measured head."""
    # The operator's targets, or the policy's when it drives (the source the loop polls, maybe wrapped by a recorder).
    targets = runtime.policy.latest_targets if runtime.policy is not None else runtime.teleop.latest_targets
    state = runtime.backend.read_state()
    if targets is None or state is None:
        return []
    R = fk.frame_transform(state.position, head_frame)[:3, :3]
    return [quaternion_angle(matrix_to_quaternion(R), targets.head_orientation)]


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

    statuses_received = 0  # the authors' app shows no status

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
