"""The ``teleop-rt`` command line: builds objects from configuration and runs them."""

from __future__ import annotations

import argparse
import logging
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from kinematics.support.cli_args import float_in, int_in, port, positive_float
from teleop_rt.demo import OPERATOR_RATE_HZ

if TYPE_CHECKING:
    import threading

    from drivers.deployment import Deployment
    from teleop_rt.child_restart import RestartPolicy
    from teleop_rt.mood_zenoh import MoodZenohConfig
    from teleop_rt.operator.server import OperatorLinkConfig
    from teleop_rt.runtime import Runtime, RuntimeConfig
    from teleop_rt.webxr.link import WebXRLink

log = logging.getLogger("teleop_rt")


def _runtime_config(args: argparse.Namespace, link: OperatorLinkConfig) -> RuntimeConfig:
    from teleop_rt.loop import LoopConfig
    from teleop_rt.operator.sample import MOODS
    from teleop_rt.runtime import RuntimeConfig
    from teleop_rt.supervisor import SupervisorConfig

    if args.mood is not None and args.mood not in MOODS:
        raise argparse.ArgumentTypeError(f"--mood must be one of {', '.join(MOODS)}, got {args.mood!r}")
    loop = LoopConfig(realtime=args.realtime, supervisor=SupervisorConfig(stale_after_s=args.stale_ms / 1e3))
    autonomous = bool(getattr(args, "autonomous", False))
    checkpoint = getattr(args, "checkpoint", None)
    if autonomous and args.record is not None:
        raise argparse.ArgumentTypeError("--record is not supported in autonomous mode (record demonstrations with teleoperation)")
    if checkpoint is not None and not Path(checkpoint).is_file():
        raise argparse.ArgumentTypeError(f"--checkpoint {checkpoint}: no such file")
    deployment = _load_deployment(args)
    return RuntimeConfig(
        robot=args.robot,
        backend=args.backend,
        link=link,
        loop=loop,
        dataset=args.record,
        recording_process=getattr(args, "recording_process", None),
        mood=args.mood,
        autonomous=autonomous,
        checkpoint=checkpoint,
        deployment=deployment,
        policy_process=getattr(args, "policy_process", None),
        link_process=getattr(args, "link_process", None),
        link_restart=_restart_policy(args),
        video_restart=_restart_policy(args),
        policy_restart=_restart_policy(args),
    )


def _restart_policy(args: argparse.Namespace) -> RestartPolicy:
    """``--child-restarts`` / ``--child-restart-backoff``: when a dead link, video or inference process is started again."""
    from teleop_rt.child_restart import RestartPolicy

    backoff = float(getattr(args, "child_restart_backoff", RestartPolicy.backoff_s))
    return RestartPolicy(
        backoff_s=backoff,
        backoff_max_s=max(RestartPolicy.backoff_max_s, backoff),
        max_restarts=int(getattr(args, "child_restarts", RestartPolicy.max_restarts)),
    )


def _load_deployment(args: argparse.Namespace) -> Deployment | None:
    """``--config FILE``: the deployment (robot, backend, drivers, keys); --robot/--backend given on the line win."""
    if getattr(args, "config", None) is None:
        args.backend = args.backend or "sim"
        return None
    from drivers.deployment import load_deployment

    deployment = load_deployment(args.config)
    args.robot = args.robot or deployment.robot
    args.backend = args.backend or deployment.backend
    return deployment


def _cmd_serve(args: argparse.Namespace) -> int:
    import os
    import threading

    from teleop_rt.operator.server import OperatorLinkConfig
    from teleop_rt.runtime import Runtime

    token = args.token or os.environ.get("TELEOP_RT_TOKEN")
    if not token and not args.allow_legacy:
        print(
            "teleop-rt: error: v1 clients need a token (--token or TELEOP_RT_TOKEN); or pass --allow-legacy for the authors' app",
            file=sys.stderr,
        )
        return 2
    link = OperatorLinkConfig(host=args.host, port=args.port, token=token or None, allow_legacy=args.allow_legacy)
    webxr = _webxr_link(args, link)  # None without --webxr
    if webxr is not None:
        link = webxr.link
    stop = threading.Event()
    from teleop_rt.operator.summary import link_summary
    from teleop_rt.shutdown import install_stop_signals

    install_stop_signals(stop)  # Ctrl-C: an orderly stop, bounded; a second Ctrl-C exits at once
    with Runtime(_runtime_config(args, link)) as runtime:
        url = f"{'wss' if webxr else 'ws'}://{args.host}:{runtime.link.port}"
        print(f"teleop-rt: serving on {url} with the {args.backend} backend; Ctrl-C stops", flush=True)
        if webxr is not None:
            from teleop_rt.webxr.cli import announce

            announce(webxr, args.host, runtime.link.port)
        _wait_until_stopped(runtime, stop, args, f"teleop-rt serve: {url}, {args.backend} backend")
        status = runtime.loop.status()
        print(f"teleop-rt: {link_summary(runtime.link.stats())}", flush=True)
    print(f"teleop-rt: stopped; {status}")
    return 1 if runtime.loop_error is not None else 0


def _wait_until_stopped(runtime: Runtime, stop: threading.Event, args: argparse.Namespace, title: str) -> None:
    """``serve`` / ``autonomous``: run until Ctrl-C, ``--duration`` or a dead loop, showing the status panel meanwhile
    (a live panel when stdout is a terminal, else a summary line every few seconds; ``--no-panel``: lines)."""
    from teleop_rt.panel import StatusPanel

    terminal = sys.stdout.isatty() and not args.no_panel
    deadline = None if args.duration is None else time.monotonic() + args.duration
    with StatusPanel(runtime, title, terminal=terminal) as panel:
        while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
            stop.wait(0.2)
            panel.poll(time.monotonic())
            if runtime.loop_error is not None:
                break


def _webxr_link(args: argparse.Namespace, link: OperatorLinkConfig) -> WebXRLink | None:
    """``serve --webxr``: the link over HTTPS with the page (teleop_rt/webxr); None without the flag."""
    from teleop_rt.webxr.cli import webxr_link_from_args

    return webxr_link_from_args(args, link)


def _mood_zenoh_config(args: argparse.Namespace) -> MoodZenohConfig | None:
    """``autonomous``: the Zenoh mood key's config from the flags (None: ``--no-mood-zenoh``)."""
    from teleop_rt.mood_zenoh import DEFAULT_MOOD_LISTEN, MoodZenohConfig

    if not args.mood_zenoh:
        return None
    if args.mood_zenoh_config is not None and not Path(args.mood_zenoh_config).is_file():
        raise argparse.ArgumentTypeError(f"--mood-zenoh-config {args.mood_zenoh_config}: no such file")
    # A config file brings its own endpoints; otherwise the default loopback listener.
    listen = tuple(args.mood_listen) if args.mood_listen else (None if args.mood_zenoh_config else DEFAULT_MOOD_LISTEN)
    try:
        return MoodZenohConfig(
            key=args.mood_key,
            listen=listen,
            connect=tuple(args.mood_connect) if args.mood_connect else None,
            config_path=None if args.mood_zenoh_config is None else str(args.mood_zenoh_config),
        )
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--mood-key: {exc}") from None


def _cmd_autonomous(args: argparse.Namespace) -> int:
    import threading
    from dataclasses import replace

    from policy.flow.errors import PolicyError
    from teleop_rt.mood_zenoh import MoodZenohError
    from teleop_rt.operator.server import OperatorLinkConfig
    from teleop_rt.runtime import Runtime
    from teleop_rt.shutdown import install_stop_signals

    if args.record is not None:  # refused, not ignored: the policy's motion is no demonstration
        print(
            "teleop-rt: error: --record is not supported in autonomous mode (record demonstrations with teleoperation: teleop-rt serve --record)",
            file=sys.stderr,
        )
        return 2
    args.autonomous = True
    link = OperatorLinkConfig(host=args.host, port=args.port, token=args.token or None, allow_legacy=True)
    stop = threading.Event()
    install_stop_signals(stop)
    try:
        runtime = Runtime(replace(_runtime_config(args, link), mood_zenoh=_mood_zenoh_config(args)))
    except PolicyError as exc:
        print(f"teleop-rt: error: {exc}", file=sys.stderr)
        return 2
    try:
        runtime.start()  # stops what it started if the mood session is refused
    except MoodZenohError as exc:
        print(f"teleop-rt: error: {exc} (--mood-listen another endpoint, or --no-mood-zenoh)", file=sys.stderr)
        return 2
    except PolicyError as exc:  # the inference process could not load the checkpoint (nothing is left running)
        print(f"teleop-rt: error: {exc}", file=sys.stderr)
        return 2
    try:  # started above (not `with runtime`, whose __enter__ would start it again)
        mood_key = "" if runtime.mood_zenoh is None else f"; mood on Zenoh key {runtime.mood_zenoh.config.key!r}"
        print(
            f"teleop-rt: autonomous ({args.mood}) with the {args.backend} backend; the authors' app on ws://{args.host}:{runtime.link.port}{mood_key}; Ctrl-C stops",
            flush=True,
        )
        _wait_until_stopped(
            runtime, stop, args, f"teleop-rt autonomous ({args.mood}): ws://{args.host}:{runtime.link.port}, {args.backend} backend"
        )
        status = runtime.loop.status()
        policy = runtime.policy
        if policy is None:  # autonomous=True always builds the policy source
            raise RuntimeError("autonomous runtime without a policy")
        status.update(
            policy_steps=policy.steps,
            policy_skipped=policy.skipped,
            policy_error=str(policy.error) if policy.error else None,
            robot_frames_sent=runtime.robot_frames_sent,
        )
        if runtime.policy_process is not None:  # the inference process: why the robot held, if it did
            status.update(policy_process=runtime.policy_process.status_fields()["policy"]["failure"], policy_waiting=policy.waiting)
        if runtime.mood_zenoh is not None:
            status.update(mood=policy.mood, mood_zenoh=runtime.mood_zenoh.status())
    finally:
        runtime.stop()
    print(f"teleop-rt: stopped; {status}")
    return 1 if runtime.loop_error is not None or policy.error is not None else 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from teleop_rt.demo.run import DemoConfig, run_demo
    from teleop_rt.operator.server import OperatorLinkConfig

    runtime = _runtime_config(args, OperatorLinkConfig())
    if args.webxr:  # the WebXR page on an emulated Quest instead of the Python operator
        from teleop_rt.webxr.demo import WebXRDemoConfig, run_webxr_demo

        out = args.out if args.out != Path("out/demo") else Path("out/demo-webxr")
        print("\n".join(run_webxr_demo(WebXRDemoConfig(duration_s=args.duration, out_dir=out, runtime=runtime))))
        print(_outputs_line(out, "open the headset_*.png screenshots in an image viewer"))
        return 0
    summary = run_demo(
        DemoConfig(
            duration_s=args.duration,
            out_dir=args.out,
            protocol=args.protocol,
            operator_rate_hz=args.operator_rate,
            video=not args.no_video,
            seed=args.seed,
            runtime=runtime,
            autonomous=args.autonomous,
            layout=args.layout,
            floor_s=args.floor_s,
            ik_probe_ticks=args.ik_probe_ticks,
        )
    )
    print("\n".join(summary.lines()))
    print(
        _outputs_line(
            args.out, None if summary.video_path is None else f"ffplay {summary.video_path} (or open it in any video player or a browser)"
        )
    )
    return 0


def _outputs_line(out: Path, view: str | None) -> str:
    """``demo``'s last words: where its outputs are and how to look at them."""
    files = ", ".join(sorted(p.name for p in out.iterdir() if p.is_file())) if out.is_dir() else ""
    how = view or f"python -m json.tool {out / 'summary.json'}"
    return f"teleop-rt: outputs in {out.resolve()}/: {files}; to view: {how}"


def _add_runtime_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", type=Path, default=None, help="robot description TOML (default: the bundled robot)")
    p.add_argument(
        "--backend",
        choices=["sim", "standin", "zenoh"],
        default=None,
        help="robot backend: the in-process stand-in, the stand-in as a child process over Zenoh, or drivers over Zenoh (default: the deployment's, else sim)",
    )
    p.add_argument(
        "--config",
        type=Path,
        default=None,
        help="deployment TOML: robot, Zenoh session, drivers, command keys, cameras (docs/deployment.md; examples in config/deploy/)",
    )
    p.add_argument(
        "--stale-ms", type=positive_float, default=100.0, help="hold the robot after this long without fresh input (default 100)"
    )
    p.add_argument(
        "--realtime",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="SCHED_FIFO, CPU affinity and locked memory for the loop where permitted (warns where not; default on)",
    )
    p.add_argument(
        "--link-process",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="the operator link in its own process (default: with the stand-in as a child process; docs/operator_link.md)",
    )
    p.add_argument(
        "--child-restarts",
        type=int_in(0, 1000, "a number of restarts"),
        default=5,
        help="restart a dead link, video or inference process at most this many times within 60 s, then give up and say so in the "
        "status; 0: never (default 5; docs/operator_link.md, 'The link process')",
    )
    p.add_argument(
        "--child-restart-backoff",
        type=float_in(0.05, 600.0, "seconds"),
        default=0.5,
        help="seconds before the first restart of a dead link, video or inference process, doubling per restart (default 0.5)",
    )
    p.add_argument(
        "--record",
        type=Path,
        default=None,
        help="record demonstrations (operator-bracketed episodes) into this LeRobot v3.0 dataset folder",
    )
    p.add_argument(
        "--recording-process",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="with --record: the dataset writer in a process of its own (default: when the stand-in is one, --backend standin "
        "or the demo's process layout; docs/dataset.md)",
    )
    p.add_argument(
        "--mood",
        default=None,
        help="emotion label for episodes whose start carries none; with --autonomous / autonomous: the policy's mood (default calm)",
    )


def _add_policy_process_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--policy-process",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="autonomous: the policy's inference in a process of its own (default: with the stand-in as a process, i.e. "
        "--backend standin and the demo's process layout; --no-policy-process: a thread of the loop's process)",
    )


def _add_serve(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    serve = sub.add_parser("serve", help="run the robot backend and wait for a headset on the operator link")
    _add_runtime_flags(serve)
    serve.add_argument("--host", default="127.0.0.1", help="interface to bind (default loopback; the headset needs a LAN address)")
    serve.add_argument("--port", type=port, default=20000, help="operator link port (default 20000)")
    serve.add_argument("--token", default=None, help="shared secret v1 clients must present (or TELEOP_RT_TOKEN)")
    serve.add_argument("--allow-legacy", action="store_true", help="accept the authors' token-less Quest app protocol")
    serve.add_argument("--duration", type=positive_float, default=None, help="stop after this many seconds (default: until Ctrl-C)")
    serve.add_argument(
        "--no-panel",
        action="store_true",
        help="no live status panel on the terminal: a summary line every 5 s instead (the default when stdout is not a terminal)",
    )
    from teleop_rt.webxr.cli import add_serve_flags as add_webxr_flags

    add_webxr_flags(serve)
    serve.set_defaults(func=_cmd_serve)


def _add_demo(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    demo = sub.add_parser("demo", help="the stand-in driven through the operator link by a built-in operator; writes an MP4 and a summary")
    _add_runtime_flags(demo)
    demo.add_argument("--duration", type=positive_float, default=20.0, help="seconds to run (default 20)")
    demo.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default out/demo)")
    demo.add_argument("--protocol", choices=["v1", "legacy"], default="v1", help="wire protocol of the built-in operator")
    demo.add_argument(
        "--operator-rate",
        type=positive_float,
        default=OPERATOR_RATE_HZ,
        help=f"samples per second the operator sends (default {OPERATOR_RATE_HZ}: a Quest's 72 Hz, 0.1 %% fast, so the samples' phase against the 120 Hz tick sweeps; at exactly 72 every sample lands at one of three points of the tick all run long, at a divisor of 120 at one)",
    )
    demo.add_argument("--no-video", action="store_true", help="skip rendering the MP4")
    demo.add_argument("--seed", type=int, default=0, help="seed of the mouse's path")
    demo.add_argument(
        "--autonomous", action="store_true", help="the policy drives the robot (use --mood; the built-in operator becomes a passive app)"
    )
    demo.add_argument("--checkpoint", type=Path, default=None, help="with --autonomous: policy checkpoint (default: the bundled one)")
    _add_policy_process_flag(demo)
    demo.add_argument(
        "--layout",
        choices=["processes", "threads"],
        default="processes",
        help="processes (default): the stand-in, the MP4 composer and the built-in operator each in a process of their own; "
        "threads: everything in this process (the in-process stand-in)",
    )
    demo.add_argument(
        "--webxr", action="store_true", help="drive it with the WebXR page on an emulated Quest in headless Chromium (docs/webxr.md)"
    )
    demo.add_argument(
        "--floor-s",
        type=float_in(0.0, 60.0, "seconds"),
        default=1.0,
        help="before the run, each machine-floor probe (spin gaps, a bare SCHED_FIFO sleep loop) for this long (default 1; 0: none)",
    )
    demo.add_argument(
        "--ik-probe-ticks",
        type=int_in(0, 72_000, "solves"),
        default=240,
        help="before the run, the whole-body IK alone paced at 120 Hz for this many solves (default 240; 0: none)",
    )
    demo.set_defaults(func=_cmd_demo)


def _add_autonomous(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    auto = sub.add_parser("autonomous", help="the flow-matching policy drives the robot; the authors' app shows it (legacy link)")
    _add_runtime_flags(auto)
    auto.set_defaults(mood="calm")
    auto.add_argument(
        "--checkpoint", type=Path, default=None, help="policy checkpoint (default: the bundled policy/checkpoints/expression_small.pt)"
    )
    _add_policy_process_flag(auto)
    auto.add_argument("--host", default="127.0.0.1", help="interface the operator link binds (default loopback)")
    auto.add_argument("--port", type=port, default=20000, help="operator link port (default 20000)")
    auto.add_argument("--token", default=None, help="shared secret for v1 clients (the legacy app needs none)")
    auto.add_argument("--duration", type=positive_float, default=None, help="stop after this many seconds (default: until Ctrl-C)")
    auto.add_argument(
        "--no-panel",
        action="store_true",
        help="no live status panel on the terminal: a summary line every 5 s instead (the default when stdout is not a terminal)",
    )
    auto.add_argument(
        "--mood-zenoh",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="switch the mood from a std_msgs/String on a Zenoh key (default on; own session, see docs/policy.md)",
    )
    auto.add_argument("--mood-key", default="teleop/mood", help="Zenoh key of the mood (default teleop/mood, the ROS topic /teleop/mood)")
    auto.add_argument(
        "--mood-listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="endpoint the mood session listens on (repeatable; default tcp/127.0.0.1:7451)",
    )
    auto.add_argument(
        "--mood-connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="endpoint the mood session connects to, e.g. a router (repeatable)",
    )
    auto.add_argument(
        "--mood-zenoh-config",
        type=Path,
        default=None,
        help="JSON5 Zenoh config of the mood session (client mode, TLS; its endpoints unless given above)",
    )
    auto.set_defaults(func=_cmd_autonomous)


def _registrar(module: str) -> Callable[[argparse._SubParsersAction[argparse.ArgumentParser]], object]:
    """A part's own ``register(subparsers)``, imported when its command is built."""

    def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> object:
        import importlib

        return importlib.import_module(module).register(sub)

    return register


# Every command and what adds it, in the order of ``teleop-rt --help``. A part's module is imported only when its
# command is built: ``teleop-rt dataset info`` need not load the runtime, the operator link, zenoh or OpenCV.
COMMANDS: dict[str, Callable[[argparse._SubParsersAction[argparse.ArgumentParser]], object]] = {
    "measure": _registrar("teleop_rt.measure.cli"),  # replaced in build_parser: it builds one stage when one is named
    "serve": _add_serve,
    "demo": _add_demo,
    "autonomous": _add_autonomous,
    "dataset": _registrar("teleop_rt.recording.cli"),
    "driver": _registrar("drivers.cli"),
    "train": _registrar("policy.flow.cli"),  # torch itself loads only when a policy command runs
    "netem": _registrar("teleop_rt.measure.netem"),
    "check": _registrar("teleop_rt.check"),
    "evaluate": _registrar("teleop_rt.evaluate_cli"),  # roll-outs on the stand-in; torch loads only when it runs
}


def named_command(argv: Sequence[str]) -> tuple[str | None, str | None]:
    """The command (and the ``measure`` stage) ``argv`` names, (None, None) where it names none or asks for help first."""
    words: list[str] = []
    skip = False
    for arg in argv:
        if skip:
            skip = False
        elif arg == "--log-level":
            skip = True
        elif arg in ("-h", "--help") and not words:
            return None, None
        elif not arg.startswith("-"):
            words.append(arg)
            if len(words) == 2 or (words[0] != "measure"):
                break
    if not words or words[0] not in COMMANDS:
        return None, None
    return words[0], (words[1] if words[0] == "measure" and len(words) > 1 else None)


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The argument parser of the ``teleop-rt`` subcommands.

    ``argv``: the command line to be parsed. Where it names a command, only that command is built (and of
    ``measure``, only the stage it names); None, or a line naming no known command, builds them all.
    """
    parser = argparse.ArgumentParser(prog="teleop-rt", description="Real-time teleoperation runtime for an expressive bimanual robot.")
    parser.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    sub = parser.add_subparsers(dest="command", required=True)
    command, stage = named_command(argv) if argv is not None else (None, None)
    stages = None
    for name, add in COMMANDS.items():
        if command not in (None, name):
            continue
        if name == "measure":
            from teleop_rt.measure.cli import register as register_measure  # every `measure <stage>`, or the one named

            stages = register_measure(sub, stage)
        else:
            add(sub)

    from teleop_rt.progress import install as install_progress  # --quiet, and the renderer the parts' handlers use

    long_commands = [sub.choices[name] for name in ("train", "evaluate") if name in sub.choices]
    if stages is not None and "all" in stages.choices:
        long_commands.append(stages.choices["all"])
    install_progress(parser, long_commands)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``teleop-rt`` console script."""
    line = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(line)
    args = parser.parse_args(line)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("websockets").setLevel(max(logging.WARNING, logging.getLevelName(args.log_level)))
    from drivers.deployment import DeploymentError
    from kinematics.errors import KinematicsError

    try:
        return int(args.func(args))
    except DeploymentError as exc:  # names the file and the field
        print(f"teleop-rt: error: {exc}", file=sys.stderr)
        return 2
    except argparse.ArgumentTypeError as exc:
        print(f"teleop-rt: error: {exc}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as exc:
        extra = {"torch": "policy", "dynamixel_sdk": "servo"}.get((exc.name or "").split(".")[0])
        if extra is None:
            raise
        print(f"teleop-rt: error: this command needs the '{extra}' extra: pip install -e '.[{extra}]' ({exc})", file=sys.stderr)
        return 2
    except KinematicsError as exc:
        print(f"teleop-rt: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except Exception as exc:  # a dataset refused (in use by another recorder, other features): one line, no traceback
        from policy.dataset.lerobot import DatasetError

        if not isinstance(exc, DatasetError):
            raise
        print(f"teleop-rt: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
