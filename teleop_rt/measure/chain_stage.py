"""``teleop-rt measure chain``: every hop of an operator sample's life, and motion-to-photon, in the running runtime.

What runs is the real thing: a :class:`~teleop_rt.runtime.Runtime` with its
operator link on a free port, its control loop and its video stream, driven
by the built-in :class:`~teleop_rt.demo.operator_client.OperatorClient`
(v1, 72 Hz, pinging for its clock offset) over a real WebSocket. The robot
is either the in-process MuJoCo stand-in (``backend="sim"``: rendering in
the same process) or the stand-in as its own process behind Zenoh
(``backend="zenoh"``: ``python -m drivers sim``, rendering in that process;
the runtime's commands and the head camera's frames cross Zenoh). The
operator's WebSocket, and with ``backend="zenoh"`` the Zenoh link too, can
go through the ``teleop-rt netem`` proxy.

The operator's head holds still and steps in yaw by ``step_deg`` every
``step_period_s`` (the hands draw the demo's circles), so the robot view's
answer to a head motion can be timed.

Hops of one sample ``s`` (clocks: ``C`` the client's, ``S`` the runtime's;
the runtime converts its monotonic stamps to realtime with one offset, as on
the wire):

=======================  ========================================================  =====
figure                   from -> to                                                 clock
=======================  ========================================================  =====
operator_to_link         client sends ``s`` -> the link receives it                 C->S
link_to_tick             received -> the first tick that used ``s`` starts          S
tick_to_command          that tick starts -> its command handed to the backend      S
arrival_to_command       received -> command (DESIGN.md's budget)                   S
command_to_state         command handed over -> the first joint state that          S
                         acknowledges it back (Zenoh drivers only)
command_to_driver        command handed over -> the driver sends that state         S->D
driver_to_runtime        the driver sends it -> the runtime has it                  D->S
capture_to_socket        a frame captured -> handed to the socket (header stamps)   S
socket_to_client         handed to the socket -> received by the client             S->C
capture_to_client        captured -> received by the client                         S->C
motion_to_photon         client sends ``s`` -> receives the first frame whose       C
                         screen correction uses ``s`` (or a newer sample)
view_motion_to_photon    client sends a head step -> receives the first frame       C
                         whose robot camera looks within ``settle_deg`` of it
current_head_screen_err  [deg] the screen error of a client that places it with    C
                         its current head (no pose history): head motion between
                         the frame's sample and the newest sent at its arrival
=======================  ========================================================  =====

Cross-clock figures (``C->S``, ``S->C``) use the offset the client estimated
from its ``ping`` / ``pong`` exchanges (NTP's minimum-delay filter,
:class:`drivers.clock_sync.ClockSyncEstimator`); the report gives its
uncertainty beside them; ``S->D`` / ``D->S`` use the runtime's estimate of
the driver's clock over Zenoh (``ZenohBackend.estimate_clock_offset``). Here
all ends share a machine, so the estimate's
distance from 0 checks the method.

The naive baseline is the screen without compensation: a head-locked screen
answers a head motion only when the robot's camera has turned
(``view_motion_to_photon``, the same steps, the same run); the
``motion_to_photon`` of the step samples beside it is what the screen
correction gives the operator instead. The ratio of the two is the
compensation's gain.

What the operator experiences is counted too: the supervisor's holds for
stale input, frames dropped by the stream (newest wins) and frames the client
never saw (``frame_id`` gaps), and the age of the head sample a displayed
correction used.
"""

from __future__ import annotations

import contextlib
import logging
import math
import secrets
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, TextIO

import numpy as np
from numpy.typing import NDArray

from kinematics.rotations import quaternion_multiply
from teleop_rt.demo import OPERATOR_RATE_HZ
from teleop_rt.measure.chain_analysis import RATE_HZ, ChainResult, TickLog, analyse, head_step_yaw
from teleop_rt.measure.loop_stage import StatusLine
from teleop_rt.measure.standin import standin_process, wait_alive

if TYPE_CHECKING:
    from drivers.backend import ZenohBackend
    from teleop_rt.runtime import RuntimeConfig

log = logging.getLogger(__name__)

MIN_DURATION_S, MAX_DURATION_S = 2.0, 1000.0


@dataclass(frozen=True)
class ChainBenchConfig:
    """What ``measure chain`` runs."""

    duration_s: float = 20.0
    # standin (the default: the layout `teleop-rt demo` and `serve --backend standin` run): the stand-in as a child of
    # the runtime (RuntimeConfig(backend="standin")), rendering there, with the video pipeline in a process of its own
    # unless video_process is False; zenoh: the stand-in as its own process, the video in the runtime's; sim: in-process
    backend: Literal["sim", "zenoh", "standin"] = "standin"
    video_process: bool | None = None  # RuntimeConfig.video_process (backend "standin" only)
    video_input: str = "raw"  # RuntimeConfig.video_input: the frames the video process hears (raw image_raw or compressed)
    realtime: bool = True  # SCHED_FIFO + mlockall for the loop where permitted
    seed: int = 0  # the mouse's path, the netem draws
    robot: Path | None = None
    operator_rate_hz: float = OPERATOR_RATE_HZ  # the built-in operator's (teleop_rt.demo says why not 72)
    ping_hz: float = 5.0  # the client's clock-offset pings
    step_deg: float = 20.0  # head yaw steps (alternating +/-)
    step_period_s: float = 2.0
    settle_deg: float = 2.0  # a frame answers a step when the robot camera is this close to the operator's head
    camera_fps: float = 30.0
    # (upstream, downstream) teleop_rt.measure.netem.LinkImpairment on the operator WebSocket; None: direct
    netem: tuple[Any, Any] | None = None
    # (runtime -> driver, driver -> runtime) LinkImpairment on the Zenoh link (backend "zenoh" only); None: direct
    zenoh_netem: tuple[Any, Any] | None = None
    # backend "zenoh": drivers already running at these endpoints (e.g. the real robot's) instead of
    # spawning the stand-in; ``drivers`` are their liveliness names (the first one answers the clock query)
    connect: tuple[str, ...] | None = None
    drivers: tuple[str, ...] = ("sim",)
    connect_timeout_s: float = 30.0
    # --config: a drivers.deployment.Deployment whose session, drivers, keys and layouts the runtime uses (drivers already running)
    deployment: Any | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.duration_s) and MIN_DURATION_S <= self.duration_s <= MAX_DURATION_S):
            raise ValueError(f"duration_s must be in [{MIN_DURATION_S:g}, {MAX_DURATION_S:g}] s, got {self.duration_s!r}")
        if self.backend not in ("sim", "zenoh", "standin"):
            raise ValueError(f"backend must be 'sim', 'zenoh' or 'standin', got {self.backend!r}")
        if self.video_process and self.backend != "standin" and self.deployment is None:
            raise ValueError("video_process needs backend 'standin' or a deployment")
        if self.video_input not in ("raw", "compressed"):
            raise ValueError(f"video_input must be 'raw' or 'compressed', got {self.video_input!r}")
        for name, lo, hi in (
            ("operator_rate_hz", 1.0, 1000.0),
            ("ping_hz", 0.1, 100.0),
            ("step_deg", 1.0, 90.0),
            ("step_period_s", 0.5, 60.0),
            ("settle_deg", 0.1, 45.0),
            ("camera_fps", 1.0, 120.0),
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and lo <= v <= hi):
                raise ValueError(f"{name} must be in [{lo:g}, {hi:g}], got {v!r}")
        if self.settle_deg >= self.step_deg:
            raise ValueError(f"settle_deg ({self.settle_deg:g}) must be below step_deg ({self.step_deg:g})")
        if self.zenoh_netem is not None and self.backend != "zenoh":
            raise ValueError("zenoh_netem needs backend 'zenoh'")
        if self.deployment is not None and (self.backend != "zenoh" or self.zenoh_netem is not None):
            raise ValueError("a deployment needs backend 'zenoh' and no zenoh_netem")
        if (
            self.connect is not None
            and self.deployment is None
            and (self.backend != "zenoh" or not self.connect or self.zenoh_netem is not None)
        ):
            raise ValueError("connect needs backend 'zenoh', at least one endpoint, and no zenoh_netem (put the proxy in front yourself)")
        if not self.drivers:
            raise ValueError("drivers must name at least one driver")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative int, got {self.seed!r}")


# -- the operator's motion ------------------------------------------------------------------------


def _yaw_quaternion(yaw: float) -> NDArray[np.float64]:
    return np.array([0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0)])


# -- the run ----------------------------------------------------------------------------------------


def run_chain_stage(config: ChainBenchConfig | None = None, progress: TextIO | None = sys.stderr) -> ChainResult:
    """Run the runtime for ``duration_s`` under the built-in step operator and measure every hop.

    Raises:
        RuntimeError: the driver or the operator never got through, or the loop died.
    """
    from teleop_rt.loop import LoopConfig
    from teleop_rt.operator.server import OperatorLinkConfig
    from teleop_rt.runtime import RuntimeConfig

    cfg = config or ChainBenchConfig()
    from teleop_rt.measure.floor import measure_floor

    floor = measure_floor(min(2.0, cfg.duration_s))  # the machine's own floor, before anything of ours runs
    token = secrets.token_urlsafe(16)
    runtime_cfg = RuntimeConfig(
        robot=cfg.robot,
        backend=cfg.backend,
        link=OperatorLinkConfig(host="127.0.0.1", port=0, token=token, allow_legacy=False),
        loop=LoopConfig(rate_hz=RATE_HZ, realtime=cfg.realtime),
        sim_seed=cfg.seed,
        stream_cameras=("head",),
        video_process=cfg.video_process,
        video_input=cfg.video_input,
    )
    proxies: list[tuple[Any, str]] = []  # (netem proxy, which link), stopped by _run
    with contextlib.ExitStack() as stack:
        backend: ZenohBackend | None = None
        if cfg.deployment is not None:
            # as `serve --config` runs: the runtime builds the backend from the deployment and, where its session
            # allows, the video pipeline in its own process on the drivers' network (docs/video_stream.md)
            from dataclasses import replace

            runtime_cfg = replace(runtime_cfg, backend="zenoh", deployment=cfg.deployment)
        elif cfg.connect is not None:
            from drivers.backend import ZenohBackend, ZenohBackendConfig
            from kinematics.description import load_description

            zcfg = ZenohBackendConfig(connect=cfg.connect, drivers=cfg.drivers, velocity_feedforward=True)
            backend = ZenohBackend(load_description(cfg.robot), zcfg)
        elif cfg.backend == "zenoh":
            impairment = cfg.zenoh_netem
            proxy = None if impairment is None else (lambda port: _proxy(cfg, port, impairment, proxies, "zenoh"))
            _, backend = stack.enter_context(standin_process(cfg.seed, cfg.robot, camera_fps=cfg.camera_fps, proxy=proxy))
        result = _run(cfg, runtime_cfg, backend, proxies, StatusLine(progress), token)
    from teleop_rt.measure.floor import add_floor_to

    add_floor_to(result.report, floor)
    return result


def _run(
    cfg: ChainBenchConfig,
    runtime_cfg: RuntimeConfig,
    backend: ZenohBackend | None,
    proxies: list[tuple[Any, str]],
    bar: StatusLine,
    token: str,
) -> ChainResult:
    """The measured run against ``backend`` (None: the runtime builds the in-process stand-in)."""
    from kinematics.support.clock import WireClock
    from teleop_rt.demo.operator_client import OperatorClient, OperatorClientConfig
    from teleop_rt.runtime import Runtime
    from teleop_rt.supervisor import Mode

    ticks = TickLog(int(cfg.duration_s * RATE_HZ * 1.2) + 1024)
    hop_log = None  # the video process's per-frame hop stamps (teleop_rt.video_link.FrameHopLog), joined by analyse
    runtime: Runtime | None = None
    client: OperatorClient | None = None
    try:
        runtime = Runtime(runtime_cfg, backend=backend, observers=(ticks,))
        loop = runtime.loop
        wire = WireClock()  # the runtime's realtime - monotonic (the video path samples its own the same way)
        runtime.start()
        wait_alive(runtime.backend, cfg.connect_timeout_s, lambda: runtime.loop_error if runtime is not None else None)
        operator_port = runtime.link.port
        if cfg.netem is not None:
            operator_port = _start_proxy(cfg, runtime.link.port, cfg.netem, proxies)

        step = lambda t, state: _with_head_yaw(state, head_step_yaw(t, cfg.step_deg, cfg.step_period_s))  # noqa: E731
        n_samples = int(cfg.duration_s * cfg.operator_rate_hz * 1.2) + 1024
        client = OperatorClient(
            OperatorClientConfig(
                url=f"ws://127.0.0.1:{operator_port}",
                protocol="v1",
                token=token,
                rate_hz=cfg.operator_rate_hz,
                ping_hz=cfg.ping_hz,
                log_limit=n_samples,
            ),
            hook=step,
        )
        client.start()
        deadline = time.monotonic() + cfg.connect_timeout_s
        while runtime.link.latest() is None or loop.supervisor.mode is not Mode.ACTIVE:
            if client.error is not None or runtime.loop_error is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the robot never engaged: {client.error or runtime.loop_error or 'timed out'}")
            time.sleep(0.01)
        ticks.recording = True
        t0 = time.monotonic()
        holds0 = loop.supervisor.holds
        while (elapsed := time.monotonic() - t0) < cfg.duration_s:
            if runtime.loop_error is not None:
                raise RuntimeError(f"the loop died: {runtime.loop_error!r}")
            time.sleep(0.25)
            bar.update(
                f"measure chain ({cfg.backend}): {min(elapsed, cfg.duration_s):5.1f}/{cfg.duration_s:g} s, "
                f"{client.sent} samples, {client.received_binary} frames"
            )
        ticks.recording = False
        bar.done()
        video_stats = runtime.video.stats() if runtime.video is not None else None
        child = (
            runtime.video_process.status_fields()["video"] if runtime.video_process is not None else {}
        )  # the video process's own counts
        counts: dict[str, object] = {
            "samples_sent": client.sent,
            "frames_received": client.received_binary,
            "frames_dropped_by_stream": child.get("dropped") if video_stats is None else video_stats.dropped,
            "frames_sent_by_stream": child.get("sent") if video_stats is None else video_stats.sent,
            "stale_input_holds": loop.supervisor.holds - holds0,
            "ik_failures": loop.counters.ik_failures,
            "backend_errors": loop.counters.backend_errors,
            "operator_error": client.error,
            "ticks": int(ticks.n),
        }
        split = {
            k: child["process"][k]
            for k in ("sent_to_arrival_ms", "capture_to_arrival_ms", "capture_to_put_ms", "lookup_ms", "encode_ms", "stream_cpu_ms")
            if k in child.get("process", {})
        }
        if split and "capture_to_send_ms" in child:  # the video process: where a frame's time goes before the link has it
            split["capture_to_runtime_handover_ms"] = child["capture_to_send_ms"]
            counts["video_process"] = {**_standin_camera_hops(runtime), **split}
            inputs = child.get("process", {}).get("inputs", {})
            counts["video_input"] = {"input": cfg.video_input, **{k: inputs.get(k) for k in ("frames", "frames_via_shm", "bad_frames")}}
        for proxy, what in proxies:
            counts[f"netem_{what}"] = proxy.summary()
        sends = list(client.sends)
        frames = list(client.frames)
        # after the client's frames: each of them was forwarded, and its row logged, before (but for the
        # microseconds between the hand-over and the row: such a frame is left out of the split, counted)
        hop_log = runtime.video_process.hops.columns() if runtime.video_process is not None else None
        pongs = list(client.pongs)
        driver_offset = None
        if backend is None:  # backend "standin" or a deployment: the runtime built the Zenoh backend
            from drivers.backend import ZenohBackend

            backend = runtime.backend if isinstance(runtime.backend, ZenohBackend) else None
        if backend is not None:  # backend "zenoh": the driver's clock, over the Zenoh backend the runtime drove
            from kinematics.robot_interface import BackendError

            try:  # through netem each exchange takes a round trip of the impaired link, stalls included
                estimate = backend.estimate_clock_offset(cfg.drivers[0], exchanges=16, timeout_s=5.0 if cfg.zenoh_netem is None else 60.0)
                driver_offset = (float(estimate.offset_ns), float(estimate.uncertainty_ns))
            except BackendError as exc:  # the hops are still measured, only not split at the driver
                counts["driver_clock_error"] = str(exc)
                log.warning("measure chain: no driver clock offset (%s); command_to_state is not split", exc)
    finally:
        bar.done()
        if client is not None:
            client.stop()
        if runtime is not None:
            runtime.stop()
        for proxy, _ in proxies:
            proxy.stop()
    result = analyse(cfg, ticks, sends, frames, pongs, wire.offset_ns, counts, driver_offset, hop_log)
    work = counts.get("video_process")
    if isinstance(work, dict) and work:
        result.report.notes.append(
            "inside the hops (median / p99 ms over each process's last frames, not only the client's): "
            + ", ".join(
                f"{name.removesuffix('_ms')} {v['median_ms']:g} / {v['p99_ms']:g}" for name, v in work.items() if isinstance(v, dict)
            )
            + " (capture_to_rendered and rendered_to_put: the stand-in's status; lookup, encode and stream_cpu: the video"
            " process's stream thread, its work of arrival_to_encoded, the rest of which is waiting)"
        )
    if isinstance(counts.get("video_input"), dict):
        result.report.notes.append(f"video process input: {counts['video_input']}")
    return result


def _standin_camera_hops(runtime: Any) -> dict[str, Any]:
    """The stand-in's own split of a head frame's first hops (its status: capture -> rendered -> put), {} without one."""
    from drivers.backend import ZenohBackend

    backend = runtime.backend
    if runtime.standin is None or not isinstance(backend, ZenohBackend):
        return {}
    status = backend.driver_status("sim", timeout_s=2.0) or {}
    head = (status.get("cameras") or {}).get("head") or {}
    return {k: head[k] for k in ("capture_to_rendered_ms", "rendered_to_put_ms") if isinstance(head.get(k), dict)}


def _with_head_yaw(state: Any, yaw: float) -> Any:
    """The trace's state with the head turned to ``yaw`` about the vertical, looking down at the table as the trace does."""
    from dataclasses import replace

    from teleop_rt.demo.trace import OperatorTrace

    pitch = OperatorTrace().head_pitch_bias  # looking down at the table (positive pitch is down)
    q_pitch = np.array([0.0, math.sin(pitch / 2.0), 0.0, math.cos(pitch / 2.0)])
    return replace(state, head_orientation=quaternion_multiply(_yaw_quaternion(yaw), q_pitch))


@contextlib.contextmanager
def _proxy(cfg: ChainBenchConfig, target_port: int, impairment: tuple[Any, Any], proxies: list[Any], what: str) -> Iterator[int]:
    """A netem proxy in front of ``target_port`` for the length of the context (its counters end up in the report)."""
    yield _start_proxy(cfg, target_port, impairment, proxies, what)


def _start_proxy(cfg: ChainBenchConfig, target_port: int, impairment: tuple[Any, Any], proxies: list[Any], what: str = "operator") -> int:
    from teleop_rt.measure.netem import NetemConfig, NetemProxy

    up, down = impairment
    proxy = NetemProxy(
        NetemConfig(listen_port=0, target_port=target_port, upstream=up, downstream=down, duration_s=cfg.duration_s + 300, seed=cfg.seed)
    )
    port = proxy.start()
    proxies.append((proxy, what))
    return port


# -- CLI ------------------------------------------------------------------------------------------


def write_samples(result: ChainResult, path: Path) -> Path:
    """The raw per-hop samples [ms], the clock estimate and the counts, as JSON."""
    import json

    path.parent.mkdir(parents=True, exist_ok=True)
    data = {
        "stage": result.report.stage,
        "unit": "ms",
        "offset_ms": result.offset_ms,
        "offset_uncertainty_ms": result.offset_uncertainty_ms,
        "counts": result.counts,
        "samples": {k: [round(float(x), 4) for x in v] for k, v in result.samples.items()},
    }
    path.write_text(json.dumps(data, indent=1, default=str))
    return path


def _cmd_measure_chain(args: Any) -> int:
    from teleop_rt.measure.netem import NetemError, impairments_from_args

    netem = None
    if args.netem:
        try:
            netem = impairments_from_args(args)
        except NetemError as exc:
            print(f"teleop-rt: error: {exc}", file=sys.stderr)
            return 2
    deployment = None
    if args.config is not None:  # the drivers of the file, already running
        from drivers.deployment import DeploymentError, load_deployment

        try:
            deployment = load_deployment(args.config)
        except DeploymentError as exc:
            print(f"teleop-rt: error: {exc}", file=sys.stderr)
            return 2
        args.backend = "zenoh"
        args.driver = args.driver or list(deployment.required_tokens or ("sim",))
        args.robot = deployment.robot
    try:
        cfg = ChainBenchConfig(
            deployment=deployment,
            robot=getattr(args, "robot", None),
            duration_s=args.duration,
            backend=args.backend,
            realtime=args.realtime,
            seed=args.seed,
            operator_rate_hz=args.operator_rate,
            step_deg=args.step_deg,
            step_period_s=args.step_period,
            netem=netem,
            zenoh_netem=netem if args.backend == "zenoh" and not args.connect and deployment is None else None,
            connect=tuple(args.connect) if args.connect else None,
            drivers=tuple(args.driver or ("sim",)),
            video_process=args.video_process,
            video_input=args.video_input,
        )
    except ValueError as exc:
        print(f"teleop-rt: error: {exc}", file=sys.stderr)
        return 2
    print(
        f"teleop-rt measure chain: {cfg.duration_s:g} s, robot backend {cfg.backend}, head steps of {cfg.step_deg:g} deg every {cfg.step_period_s:g} s",
        file=sys.stderr,
    )
    from kinematics.robot_interface import BackendError

    try:
        result = run_chain_stage(cfg)
    except (RuntimeError, BackendError) as exc:  # no driver, no engagement, the loop died: say so, no traceback
        print(f"teleop-rt: error: {exc}", file=sys.stderr)
        return 1
    result.report.print()
    if args.json is not None:
        result.report.write_json(args.json)
        write_samples(result, args.json.with_name(args.json.stem + "_samples.json"))
    return 0


def register(measure_stages: Any) -> Any:
    """Add ``chain`` to the ``measure`` stage sub-parsers."""
    import argparse

    from kinematics.support.cli_args import float_in, int_in
    from teleop_rt.measure.netem import add_impairment_flags

    p = measure_stages.add_parser(
        "chain", help="every hop of an operator sample (link, tick, command, state, frame, client) and motion-to-photon"
    )
    p.add_argument(
        "--duration", type=float_in(MIN_DURATION_S, MAX_DURATION_S, "seconds"), default=20.0, help="measured seconds (default 20)"
    )
    p.add_argument(
        "--backend",
        choices=["sim", "zenoh", "standin"],
        default="standin",
        help="standin (default): the layout teleop-rt demo runs, the stand-in started by the runtime as its own process, "
        "the video pipeline in its own process too; zenoh: the stand-in as its own process (driver sim), the video in the "
        "runtime's; sim: the stand-in in this process",
    )
    p.add_argument(
        "--video-process",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="with --backend standin: the video pipeline in its own process (default) or, --no-video-process, in the runtime's",
    )
    p.add_argument(
        "--video-input",
        choices=["raw", "compressed"],
        default="raw",
        help="with the video process: hear the stand-in's uncompressed image_raw (default; shared memory) or its JPEG, as a camera driver sends",
    )
    p.add_argument(
        "--connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="with --backend zenoh: drivers already running there (e.g. tcp/192.168.1.20:7447; repeatable) instead of spawning the stand-in",
    )
    p.add_argument(
        "--config",
        type=Path,
        default=None,
        help="deployment TOML (docs/deployment.md): the runtime's session, drivers (already running), keys and layouts; implies --backend zenoh",
    )
    p.add_argument(
        "--driver",
        action="append",
        default=None,
        metavar="NAME",
        help="with --connect: the drivers' liveliness names (repeatable; default sim); the first answers the clock query",
    )
    p.add_argument(
        "--operator-rate",
        type=float_in(1.0, 1000.0, "Hz"),
        default=OPERATOR_RATE_HZ,
        help=f"the built-in operator's sample rate (default {OPERATOR_RATE_HZ}: a Quest's 72 Hz, 0.1 %% fast, so its phase against the tick sweeps)",
    )
    p.add_argument("--step-deg", type=float_in(1.0, 90.0, "degrees"), default=20.0, help="head yaw step of the operator (default 20)")
    p.add_argument("--step-period", type=float_in(0.5, 60.0, "seconds"), default=2.0, help="seconds between head steps (default 2)")
    p.add_argument("--seed", type=int_in(0, 2**31 - 1, "a seed"), default=0, help="the mouse's path and the netem draws")
    p.add_argument(
        "--realtime",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="SCHED_FIFO and locked memory for the loop where permitted (default on)",
    )
    p.add_argument("--json", type=Path, default=None, help="also write the figures (DESIGN.md's shape) and, beside it, the raw samples")
    p.add_argument(
        "--netem",
        action="store_true",
        help="the operator link (and with --backend zenoh the Zenoh link) through a netem proxy (the flags below)",
    )
    add_impairment_flags(p)
    p.set_defaults(func=_cmd_measure_chain, delay_ms=40.0, jitter_ms=10.0, loss=0.01)
    return p
