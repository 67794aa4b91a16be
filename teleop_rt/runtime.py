"""The composition root: builds backend, operator link, source and loop from configuration.

``Runtime`` owns every thread it starts (backend threads through the
backend, the link's server thread, the loop thread) and stops them in
``finally`` order: loop (which brakes the robot), link, backend.
"""

from __future__ import annotations

import contextlib
import logging
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from drivers.realtime import ThreadLift, lift_normal_threads
from kinematics.description import RobotDescription, load_description
from kinematics.robot_interface import RobotBackend
from kinematics.targets import BodyTargets
from policy.dataset import build_features
from teleop_rt.child_restart import RestartPolicy
from teleop_rt.loop import ControlLoop, LoopConfig
from teleop_rt.loop_factory import build_loop
from teleop_rt.mood_zenoh import MoodZenoh, MoodZenohConfig
from teleop_rt.observers import TickObserver
from teleop_rt.operator.api import OperatorLink
from teleop_rt.operator.legacy import legacy_frame_of
from teleop_rt.operator.moods import LinkMoods
from teleop_rt.operator.server import OperatorLinkConfig, OperatorLinkServer
from teleop_rt.policy_source import PolicySource, PolicySourceConfig
from teleop_rt.process_realtime import LOOP_PROCESS_THREADS_PRIORITY, ChildRealtime, light_loop_process
from teleop_rt.recording import EpisodeWriter, Recorder, RecorderConfig, RecordingSource
from teleop_rt.retarget import RetargetConfig, Retargeter
from teleop_rt.sources import TargetSource
from teleop_rt.telemetry import LatencyTelemetry
from teleop_rt.teleop_source import TeleopSource, TeleopSourceConfig
from video import BackendFrameSource, OperatorHead, VideoConfig, VideoService, robot_flags_from_mode

if TYPE_CHECKING:
    from drivers.backend import ZenohBackend
    from drivers.deployment import Deployment
    from teleop_rt.policy_link import PolicyProcess
    from teleop_rt.recording.writer_link import WriterProcess
    from teleop_rt.standin import StandInProcess
    from teleop_rt.video_link import VideoProcess

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RuntimeConfig:
    """Everything ``teleop-rt serve`` needs."""

    robot: Path | None = None  # robot description TOML; None: the bundled robot
    # "sim": the in-process MuJoCo stand-in; "standin": the stand-in as a child process over Zenoh (started and stopped
    # with the runtime); "zenoh": drivers over Zenoh (loopback peer by default)
    backend: str = "sim"
    link: OperatorLinkConfig = field(default_factory=OperatorLinkConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    retarget: RetargetConfig = field(default_factory=RetargetConfig)
    teleop: TeleopSourceConfig = field(default_factory=TeleopSourceConfig)
    sim_seed: int = 0  # the mouse's path
    stream_cameras: tuple[str, ...] = ("head",)  # cameras the stand-in renders continuously
    video: VideoConfig = field(default_factory=VideoConfig)  # the head-camera stream with screen compensation
    dataset: Path | None = None  # record demonstrations into this LeRobot v3.0 dataset folder; None: no recording
    mood: str | None = None  # label for episodes whose start carries none (the CLI's --mood); autonomous: the policy's mood
    autonomous: bool = False  # the flow-matching policy drives the robot (PolicySource) instead of the operator
    checkpoint: Path | None = None  # autonomous: policy checkpoint; None: the bundled policy/checkpoints/expression_small.pt
    policy: PolicySourceConfig = field(default_factory=PolicySourceConfig)  # autonomous: stepping and chunking
    mood_zenoh: MoodZenohConfig | None = None  # autonomous: hear the mood on a Zenoh key (teleop/mood); None: not
    deployment: Deployment | None = None  # the --config file: the zenoh backend's session, drivers, keys (docs/deployment.md)
    # the child processes' own scheduling (the stand-in's, the demo's operator and composer), applied by each child;
    # all "off" without loop.realtime (teleop_rt/process_realtime.py)
    processes: ChildRealtime = field(default_factory=ChildRealtime)
    # the video pipeline in its own process (teleop_rt/video_process.py; docs/video_stream.md, "The video process");
    # None: when the stand-in is a child process (backend "standin"), and with backend "zenoh" when the runtime builds
    # the backend and its session has no credentials (the drivers' network, the deployment's session settings); True:
    # also then (the router's access control must allow the video keys); False: in this process (threads)
    video_process: bool | None = None
    # what the video process hears from the stand-in: "raw" (uncompressed image_raw through Zenoh's shared memory:
    # no JPEG encoded by the stand-in and decoded again) or "compressed" (the camera driver's JPEG, as hardware sends);
    # backend "zenoh": always "compressed"
    video_input: str = "raw"
    # when a dead video process is started again (teleop_rt/child_restart.py; docs/video_stream.md, "The video process")
    video_restart: RestartPolicy = field(default_factory=RestartPolicy)
    # when a dead (or hung) inference process is started again (teleop_rt/policy_link.py; docs/policy.md)
    policy_restart: RestartPolicy = field(default_factory=RestartPolicy)
    # the recording writer in its own process (teleop_rt/recording/writer_process.py; docs/dataset.md, "The recorder's
    # writer process"); None: exactly when the stand-in is a child process (backend "standin"); False: in this process
    recording_process: bool | None = None
    # autonomous: the policy's inference in its own process (teleop_rt/policy_process.py; docs/policy.md, "Autonomous
    # mode"); None: exactly when the stand-in is a child process (backend "standin"); False: a thread of this process
    policy_process: bool | None = None
    # the operator link in its own process (teleop_rt/link_process.py; docs/operator_link.md, "The link process");
    # None: exactly when the robot is another process (backend "standin": the stand-in as a child; "zenoh": drivers)
    # and the link is plain ws:// (no WebXR page); False: in this process (threads; tests and library use)
    link_process: bool | None = None
    # when a dead link process is started again (teleop_rt/child_restart.py; docs/operator_link.md, "The link process")
    link_restart: RestartPolicy = field(default_factory=RestartPolicy)


def build_backend(description: RobotDescription, config: RuntimeConfig) -> RobotBackend:
    """The robot backend named by ``config.backend``.

    Raises:
        ValueError: unknown backend name.
    """
    if config.backend == "sim":
        from dataclasses import replace

        from sim_backend import SimBackend, SimConfig

        sim = SimConfig(realtime=True, stream_cameras=config.stream_cameras)
        sim = replace(sim, mouse=replace(sim.mouse, seed=config.sim_seed))
        return SimBackend(description, sim)
    if config.backend == "zenoh":
        from drivers.backend import ZenohBackend, ZenohBackendConfig

        return ZenohBackend(description, config.deployment.backend_config() if config.deployment is not None else ZenohBackendConfig())
    raise ValueError(f"unknown backend {config.backend!r}; available: sim, standin, zenoh")


class Runtime:
    """Backend + operator link + target source (teleoperation, or the policy when autonomous) + control loop, started and stopped together.

    Autonomous mode (``config.autonomous``): a :class:`PolicySource` drives the
    loop; the operator link keeps running, its samples' mood switches the
    policy's mood, and every 10 Hz policy step goes back to the authors' app as
    an autonomous-mode frame (``legacy_robot_frame``) so it can show its
    virtual robot.
    """

    loop: ControlLoop  # declared here: the video and recording callbacks built before it refer to it

    def __init__(self, config: RuntimeConfig, backend: RobotBackend | None = None, observers: Sequence[TickObserver] = ()) -> None:
        """Args:
        config: what to build.
        backend: use this backend instead of the one ``config.backend`` names (not connected yet).
        observers: tick observers beside the runtime's latency telemetry (a benchmark's probes).
        """
        self.config = config
        self.description = load_description(config.robot)
        self.standin: StandInProcess | None = None
        if backend is None and config.backend == "standin":
            from teleop_rt.standin import StandInProcess

            self.standin = StandInProcess(
                config.sim_seed, config.robot, config.stream_cameras, realtime=config.processes.when(config.loop.realtime).standin
            )
            backend = self.standin.backend
        self.backend = backend or build_backend(self.description, config)
        self.link: OperatorLink = self._build_link()
        self.video_process: VideoProcess | None = None
        self._video_session_backend: ZenohBackend | None = None  # whose session reaches the video process
        if self.standin is not None and config.video.enabled and config.video_process is not False:
            self._build_video_process(self.standin)
        elif backend is None and config.backend == "zenoh" and config.video.enabled and config.video_process is not False:
            self._build_hardware_video_process()
        if config.video_process and self.video_process is None:
            raise ValueError(
                "video_process needs video enabled and backend 'standin', or backend 'zenoh' with the backend built by the runtime"
            )
        self.teleop = TeleopSource(self.link, Retargeter(self.description, config.retarget), config.teleop)
        self.source: TargetSource = self.teleop
        self.policy: PolicySource | None = None
        self.policy_process: PolicyProcess | None = None
        if config.autonomous:
            if config.dataset is not None:
                raise ValueError("recording is not supported in autonomous mode (record demonstrations with teleoperation)")
            self.policy = self._build_policy(config)
            self.source = self.policy
        # Mood over Zenoh (teleop_rt/mood_zenoh.py): no I/O here; start() opens its session last, stop() closes it.
        self.mood_zenoh: MoodZenoh | None = None
        if self.policy is not None and config.mood_zenoh is not None:
            self.mood_zenoh = MoodZenoh(self.policy, config.mood_zenoh)
        self.robot_frames_sent = 0
        self.writer: EpisodeWriter | WriterProcess | None = None
        self.recorder: Recorder | None = None
        self.video: VideoService | None = None
        if config.video.enabled and self.video_process is None:
            self.video = VideoService(
                self.description,
                BackendFrameSource(self.backend, config.video.camera),
                send_binary=self.link.send_binary,
                read_state=self.backend.read_state,
                send_head=self.link.publish_robot_head,
                operator_head=self._operator_head,
                robot_flags=lambda: robot_flags_from_mode(self.loop.last_decision.mode.value if self.loop.last_decision else None),
                consumer_ready=lambda: self.link.active_protocol == "v1",
                config=config.video,
            )
        status_sink = self._publish_status
        self.telemetry = LatencyTelemetry()  # the loop's per-hop latencies, in every status message and recording row
        if config.dataset is not None:
            if config.recording_process if config.recording_process is not None else config.backend == "standin":
                from teleop_rt.recording.writer_link import WriterProcess

                realtime = self.config.processes.when(self.config.loop.realtime).recorder
                self.writer = WriterProcess(config.dataset, robot=config.robot, realtime=realtime)  # started (and locks) in start()
            else:
                self.writer = EpisodeWriter(config.dataset, build_features(self.description.joint_names))
            self.recorder = Recorder(
                self.writer, self.description, RecorderConfig(default_mood=config.mood), on_change=self._publish_recording_status
            )
            self.source = RecordingSource(
                self.teleop, self.recorder, self.backend, expression=lambda: self.loop.last_expression, latency=self.telemetry.latest
            )
        self.loop = build_loop(
            self.description, self.backend, self.source, config.loop, status_sink=status_sink, observers=(self.telemetry, *observers)
        )
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.loop_error: BaseException | None = None
        self.last_status: dict[str, object] | None = None  # the newest status the headset was sent (set by the loop's thread)
        self.thread_lift: ThreadLift | None = None  # what start() did to this process's other threads (None: nothing)

    def _build_link(self) -> OperatorLink:
        """The in-process server, or the link process (``config.link_process``; None: when the robot is another process)."""
        config = self.config
        plain = config.link.ssl_context is None and config.link.process_request is None
        wanted = config.link_process
        if wanted is None:
            wanted = config.backend in ("standin", "zenoh") and plain
        if not wanted:
            return OperatorLinkServer(config.link)
        if not plain:
            raise ValueError("link_process serves plain ws:// only: the WebXR page (TLS, its files) runs with the link in this process")
        from teleop_rt.link_proxy import LinkProcess

        return LinkProcess(config.link, realtime=config.processes.when(config.loop.realtime).link, restart=config.link_restart)

    def _new_video_process(self, connect: tuple[str, ...] | None, **reach: Any) -> VideoProcess:
        """A video process wired to this runtime's link, loop and settings; ``reach``: how it hears the robot."""
        from teleop_rt.video_link import VideoProcess

        return VideoProcess(
            connect,
            send_binary=self.link.send_binary,
            send_head=self.link.publish_robot_head,
            operator_head=self._operator_head,
            robot_flags=lambda: int(robot_flags_from_mode(self.loop.last_decision.mode.value if self.loop.last_decision else None)),
            consumer_ready=lambda: self.link.active_protocol == "v1",
            config=self.config.video,
            robot=self.config.robot,
            realtime=self.config.processes.when(self.config.loop.realtime).video,
            restart=self.config.video_restart,
            **reach,
        )

    def _build_video_process(self, standin: StandInProcess) -> None:
        """The video pipeline as a child (teleop_rt/video_link.py); the backend also connects to it and requires its token."""
        from teleop_rt.video_wire import LIVELINESS_NAME

        self.video_process = self._new_video_process((standin.endpoint,), image=self.config.video_input)
        # the frames go to the video process only: this process neither copies nor decodes them
        backend = standin.backend_via(standin.port, (self.video_process.endpoint,), ("sim", LIVELINESS_NAME), images=False)
        self.backend = standin.backend = self._video_session_backend = backend

    def _build_hardware_video_process(self) -> None:
        """Backend "zenoh": the video process on the drivers' network, with this backend's session settings.

        A peer's (or router's) video process listens on loopback and the backend connects there too; a client's
        reaches the backend through their router. Not by default where the session has credentials (the router's
        access control must allow the video keys: the shipped secure router's does not) or ``session_extra``
        settings (the child takes a file, not them). The backend then subscribes to no images.
        """
        from dataclasses import replace

        from drivers.backend import ZenohBackend
        from teleop_rt.video_link import session_settings
        from teleop_rt.video_wire import LIVELINESS_NAME

        if not isinstance(self.backend, ZenohBackend):
            return
        zcfg = self.backend.config
        session = session_settings(zcfg.config_path, zcfg.mode, zcfg.connect)
        if self.config.video_process is None and (session.user is not None or zcfg.session_extra):
            log.info("video pipeline in this process: the Zenoh session has credentials (video_process=True to move it out)")
            return
        if zcfg.session_extra:
            raise ValueError("video_process cannot take the backend's session_extra settings: put them in its config_path file")
        self.video_process = self._new_video_process(
            zcfg.connect,
            namespace=zcfg.namespace,
            image="compressed",  # what a camera driver publishes
            zenoh_config=zcfg.config_path,
            mode=zcfg.mode,
        )
        also = () if session.mode == "client" else (self.video_process.endpoint,)  # a client connects to one endpoint only
        zcfg = replace(zcfg, connect=session.connect + also, images=False, drivers=(*zcfg.drivers, LIVELINESS_NAME))
        self.backend = self._video_session_backend = ZenohBackend(self.description, zcfg)

    def _build_policy(self, config: RuntimeConfig) -> PolicySource:
        """The policy source: its chunks from the inference process (started by start()) or from a thread here.

        Raises:
            UnknownMoodError: a bad mood; CheckpointError: a bad checkpoint (in-process; the process's is refused by start()).
        """
        from policy.flow.inference import check_mood
        from teleop_rt.policy_chunks import ChunkService, LocalChunkService

        mood = config.mood or "calm"
        check_mood(mood)
        service: ChunkService
        if config.policy_process if config.policy_process is not None else config.backend == "standin":
            from drivers.realtime import RealtimeSettings
            from teleop_rt.policy_link import PolicyProcess

            self.policy_process = PolicyProcess(
                config.checkpoint,
                seed=config.policy.seed,
                realtime=None if config.loop.realtime else RealtimeSettings(),
                restart=config.policy_restart,
            )
            service = self.policy_process
        else:
            service = LocalChunkService.from_checkpoint(config.checkpoint, config.policy.seed, threaded=True)
        return PolicySource.from_service(
            self.description,
            self.backend,
            service,
            mood,
            config.policy,
            moods=LinkMoods(self.link),
            on_step=self._send_robot_frame,
            owns_service=self.policy_process is None,
        )

    def _send_robot_frame(self, targets: BodyTargets, mood: str) -> None:
        """A policy step to the authors' app (their autonomous-mode frame; dropped when no legacy app is connected)."""
        if self.link.active_protocol == "legacy" and self.link.send_legacy_robot_frame(legacy_frame_of(targets, mood)):
            self.robot_frames_sent += 1

    def _publish_status(self, status: dict[str, object]) -> None:
        """The loop's status, plus what video and recording add to it."""
        extra: dict[str, object] = {}
        if self.video is not None:
            extra.update(self.video.status_fields())
        elif self.video_process is not None:
            extra.update(self.video_process.status_fields())
        if self.policy_process is not None:
            extra.update(self.policy_process.status_fields())  # the inference process: alive, failure (why the robot holds)
        if self.recorder is not None:
            extra["recording"] = self.recorder.status()
        extra.update(self.teleop.status_fields())  # head_reach
        link_fields = getattr(self.link, "status_fields", None)  # the link process: alive, exit code, heartbeat
        if link_fields is not None:
            extra.update(link_fields())
        self.last_status = {**status, **extra}  # what the terminal's status panel shows (teleop_rt/panel.py)
        self.link.publish_status(self.last_status)

    def _publish_recording_status(self, status: dict[str, object]) -> None:
        """The recorder's state changed: tell the headset at once (dropped when no client is connected)."""
        self.link.publish_status(status)

    def _operator_head(self) -> OperatorHead | None:
        """The operator head mapped into the robot frame, and the sample it came from."""
        targets = self.teleop.latest_targets
        sample = self.teleop.last_sample
        if targets is None or sample is None:
            return None
        return OperatorHead(targets.head_orientation, seq=sample.seq, sent_ns=sample.sent_ns)

    def start(self) -> Runtime:
        """Start the inference process (autonomous), connect the backend, open the link (and the dataset), start the loop thread.

        A start that fails part-way stops what it had started, newest first, before the error is raised: no child
        process, session, port, dataset lock or loop thread is left behind.

        Raises:
            CheckpointError: the inference process could not load the checkpoint (nothing else was started).
            OSError: the link's port is taken. DatasetLockedError: another writer holds the dataset.
            BackendError, RuntimeError, MoodZenohError: a part did not start (the message says which).
        """
        if self.policy_process is None:
            return self._start()
        self.policy_process.start()  # first: a bad checkpoint stops the start before anything else runs
        try:
            from teleop_rt.policy_chunks import ChunkExecutor

            if self.policy is not None and isinstance(self.policy.chunker, ChunkExecutor):
                self.policy.chunker.configure()  # the child's chunking against lead / blend: a clear PolicyError now
            return self._start()
        except BaseException:
            self.policy_process.stop()
            raise

    def _start(self) -> Runtime:
        # a start that fails part-way stops what it had started, newest first, before it raises: no child process,
        # Zenoh session, dataset lock or loop thread outlives it (a daemon loop thread with open sessions hangs the exit)
        with contextlib.ExitStack() as undo:
            if self.writer is not None:
                # what it recovered from an earlier crash it has logged already; the writer process locks the dataset
                # here (DatasetLockedError, as the in-process writer's constructor raises it)
                self.writer.start()
                undo.callback(_undo, self.writer.close)
            if self.standin is not None:
                self.standin.start()  # the robot first: the backend connects to it
                undo.callback(_undo, self.standin.stop)
            if self.video_process is not None:
                self.video_process.start()  # then the video process: it connects to the robot, the backend to it
                undo.callback(_undo, self.video_process.stop)
            self.backend.connect()
            undo.callback(_undo, self.backend.disconnect)
            self.link.start()  # OSError: the port is taken; RuntimeError: the link process did not get ready
            undo.callback(_undo, self.link.stop)
            if self.video is not None:
                self.video.start()
                undo.callback(_undo, self.video.stop)
            if (
                self.video_process is not None
                and self._video_session_backend is not None
                and self._video_session_backend.session is not None
            ):
                self.video_process.attach(self._video_session_backend.session)
                undo.callback(_undo, self.video_process.detach)
            if self.policy is not None:
                self.policy.start()  # its worker before the loop that polls it
                undo.callback(_undo, self.policy.close)
            self._thread = threading.Thread(target=self._run_loop, name="control-loop", daemon=True)
            self._thread.start()
            undo.callback(_undo, self._stop_loop_thread)
            log.info(
                "operator link on ws://%s:%d (legacy %s)",
                self.config.link.host,
                self.link.port,
                "on" if self.config.link.allow_legacy else "off",
            )
            if self.mood_zenoh is not None:
                self.mood_zenoh.start()  # MoodZenohError: the endpoint is in use, a bad config
                undo.callback(_undo, self.mood_zenoh.close)
            self._lift_loop_process_threads()
            undo.pop_all()  # started: stop() undoes it from here on
        return self

    def _in_process_work(self) -> dict[str, bool]:
        """Which bulk work runs in this process (teleop_rt/process_realtime.py, :func:`light_loop_process`)."""
        from drivers.backend import ZenohBackend
        from teleop_rt.link_proxy import LinkProcess

        return {
            "stand-in": not isinstance(self.backend, ZenohBackend),
            "video": self.video is not None,
            "link": not isinstance(self.link, LinkProcess),
            "policy": self.policy is not None and self.policy_process is None,
            "recorder": isinstance(self.writer, EpisodeWriter),
        }

    def _lift_loop_process_threads(self) -> None:
        """With ``--realtime`` and nothing heavy here: this process's other threads ``SCHED_FIFO`` below the loop's."""
        self.thread_lift = None
        if not self.config.loop.realtime or self._thread is None or not light_loop_process(self._in_process_work()):
            return
        skip = {threading.main_thread().native_id, self._thread.native_id}
        self.thread_lift = lift_normal_threads(LOOP_PROCESS_THREADS_PRIORITY, frozenset(t for t in skip if t is not None))

    def _run_loop(self) -> None:
        try:
            self.loop.run(stop=self._stop)
        except BaseException as exc:  # reported by stop(); the loop has braked in its finally
            self.loop_error = exc
            log.exception("control loop died")

    def wait(self, duration_s: float | None = None) -> None:
        """Block until ``duration_s`` passes (None: until the loop stops)."""
        if self._thread is not None:
            self._thread.join(duration_s)

    def stop(self) -> None:
        """Stop the loop (it brakes), then the link, then the backend; bounded."""
        self._stop_loop_thread()
        if self.video is not None:
            self.video.stop()
        if self.video_process is not None:
            self.video_process.detach()
        if self.mood_zenoh is not None:
            self.mood_zenoh.close()
        if self.policy is not None:
            self.policy.close()
        if self.policy_process is not None:
            self.policy_process.stop()
        self.link.stop()
        self.backend.disconnect()
        if self.video_process is not None:
            self.video_process.stop()
        if self.standin is not None:
            self.standin.stop()
        if self.writer is not None:
            self.writer.close()  # commits a running episode

    def _stop_loop_thread(self) -> None:
        """Stop the loop (it brakes in its finally) and wait for its thread; bounded."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None

    def __enter__(self) -> Runtime:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _undo(stop: Callable[[], object]) -> None:
    """Run one step of a failed start's undo; its own error is logged so that the start's error is the one raised."""
    try:
        stop()
    except Exception:
        log.exception("while undoing a failed start")
