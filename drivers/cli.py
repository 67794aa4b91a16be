"""Command-line glue of the drivers: ``teleop-rt driver <name>`` and ``driver clock``.

``register(subparsers)`` adds them to the ``teleop-rt`` parser; ``python -m drivers <name> ...`` runs the same driver commands
without the runtime (a robot computer needs only ``drivers``,
``kinematics`` and, for the stand-in, ``sim_backend``).
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from drivers.session import DRIVER_PORTS, loopback_endpoint
from kinematics.support.cli_args import int_in, positive_float

log = logging.getLogger("drivers")


def _session_flags(p: argparse.ArgumentParser, driver: str | None) -> None:
    default_listen = [loopback_endpoint(DRIVER_PORTS[driver])] if driver in DRIVER_PORTS else None
    p.add_argument(
        "--config",
        type=Path,
        default=None,
        help="deployment TOML (docs/deployment.md): session and settings from its [drivers.<name>] table; a .json5/.json file here is read as --zenoh-config",
    )
    p.add_argument("--zenoh-config", type=Path, default=None, help="Zenoh JSON5 session config (default: config/zenoh/peer-loopback.json5)")
    p.add_argument("--mode", choices=["peer", "client", "router"], default=None, help="override the config's mode")
    p.add_argument(
        "--listen", action="append", default=None, help=f"endpoint to listen on (repeatable; default {default_listen or 'the config'})"
    )
    p.add_argument("--connect", action="append", default=None, help="endpoint to connect to (repeatable; default: the config's)")
    p.add_argument("--namespace", default=None, help="key prefix of this robot (default: the deployment's, else robot)")
    p.set_defaults(default_listen=default_listen)


def _node_flags(p: argparse.ArgumentParser, name: str, rate: float) -> None:
    p.add_argument("--name", default=name, help=f"driver name: its liveliness token is <ns>/drivers/<name> (default {name})")
    p.add_argument("--rate", type=positive_float, default=rate, help=f"joint states per second at least (default {rate:g})")
    p.add_argument("--watchdog-ms", type=positive_float, default=50.0, help="hold and brake after this long without a command (default 50)")
    p.add_argument(
        "--out-of-limits",
        choices=["reject", "clamp"],
        default="reject",
        help="what to do with commands outside the limits (default reject)",
    )
    p.add_argument(
        "--watchdog",
        choices=["brake", "hold-last"],
        default="brake",
        help="commands without the teleop-rt attachment (plain ros2_control): brake after --watchdog-ms (default), or hold-last: latched, brake after --hold-last-ms",
    )
    p.add_argument(
        "--hold-last-ms",
        type=positive_float,
        default=1000.0,
        help="with --watchdog hold-last: brake after this long without a plain command (default 1000)",
    )
    p.add_argument("--duration", type=positive_float, default=None, help="stop after this many seconds (default: until SIGINT/SIGTERM)")


def _deployment(args: argparse.Namespace) -> Any:
    """The deployment of ``--config`` (None without one); a .json5/.json ``--config`` is the Zenoh config (older spelling)."""
    if "deployment" not in vars(args):
        from drivers.deployment import load_deployment

        cfg = args.config
        if cfg is not None and cfg.suffix in (".json5", ".json"):
            args.zenoh_config, args.config = args.zenoh_config or cfg, None
        args.deployment = load_deployment(args.config) if args.config is not None else None
        if args.namespace is None:
            args.namespace = args.deployment.namespace if args.deployment is not None else "robot"
    return args.deployment


def _open(args: argparse.Namespace) -> Any:
    from drivers.session import open_session

    dep = _deployment(args)
    path, mode, listen, connect = args.zenoh_config, args.mode, args.listen, args.connect
    if dep is not None and "name" in vars(args):
        own = dep.driver(args.name).session  # the driver's [drivers.<name>.zenoh]; flags given override it
        path = path or own.config
        mode = mode or own.mode
        listen = listen if listen is not None else (None if own.listen is None else list(own.listen))
        connect = connect if connect is not None else (None if own.connect is None else list(own.connect))
    # The per-driver loopback port only with the default config and no deployment: those keep their own endpoints.
    if listen is None and path is None and (dep is None or mode is None):
        listen = args.default_listen
    import zenoh

    try:
        return open_session(path=path, mode=mode, listen=listen, connect=connect)
    except zenoh.ZError as exc:  # no router where the file says, refused credentials: say so, no traceback
        print(f"driver {getattr(args, 'name', '')}: error: zenoh session: {str(exc).split(' at /')[0]}", file=sys.stderr, flush=True)
        raise SystemExit(1) from None


def _node_config(args: argparse.Namespace) -> Any:
    from drivers.node import NodeConfig

    dep = _deployment(args)
    if dep is not None:  # the file's [drivers.<name>] settings
        d = dep.driver(args.name)
        args.rate, args.watchdog, args.watchdog_ms, args.hold_last_ms = d.rate_hz, d.watchdog, d.watchdog_ms, d.hold_last_ms
    return NodeConfig(
        name=args.name,
        namespace=args.namespace,
        rate_hz=args.rate,
        watchdog_s=args.watchdog_ms * 1e-3,
        out_of_limits=args.out_of_limits,
        watchdog=args.watchdog,
        hold_last_s=args.hold_last_ms * 1e-3,
    )


def _ready(name: str) -> Any:
    def ready() -> None:
        print(f"driver {name}: ready", flush=True)  # tests and scripts wait for this line

    return ready


def _cmd_sim(args: argparse.Namespace) -> int:
    from drivers.node import run_until_signal
    from drivers.sim_driver import SimDriverConfig, build_sim_driver
    from kinematics.description import load_description

    dep = _deployment(args)
    if args.cameras is None:
        args.cameras = ",".join(dep.driver(args.name).cameras) if dep is not None else "head"
    cameras = tuple(c for c in args.cameras.split(",") if c and c != "none")
    description = load_description(args.robot or (dep.robot if dep is not None else None))
    session = _open(args)
    config = SimDriverConfig(node=_node_config(args), cameras=cameras, camera_fps=args.camera_fps, seed=args.seed)
    node = build_sim_driver(session, description, config)
    run_until_signal(node, args.duration, _ready(args.name))
    print(f"driver {args.name}: stopped; {node.status()}", flush=True)
    return 0


def _cmd_router(args: argparse.Namespace) -> int:
    """A Zenoh router as a Python session: no zenohd binary needed."""
    from drivers.session import CONFIG_DIR, open_session
    from drivers.signals import stop_on_signals

    _deployment(args)
    config = args.zenoh_config or CONFIG_DIR / "router.json5"
    listen = args.listen if args.listen is not None else None
    session = open_session(path=config, mode="router", listen=listen, connect=args.connect)
    stop = threading.Event()
    stop_on_signals(stop)
    try:
        print("driver router: ready", flush=True)
        stop.wait(args.duration)
    finally:
        session.close()
    return 0


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 640x480, got {text!r}") from None
    if w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError(f"width and height must be > 0, got {text!r}")
    return w, h


def _quality(text: str) -> int:
    try:
        q = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer in [1, 100], got {text!r}") from None
    if not 1 <= q <= 100:
        raise argparse.ArgumentTypeError(f"expected an integer in [1, 100], got {text!r}")
    return q


def _intrinsics(text: str) -> Any:
    from drivers.camera_driver import Intrinsics

    try:
        return Intrinsics.parse(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _key_chunk(text: str) -> str:
    if not text or any(c in text for c in "/*$?#@ "):
        raise argparse.ArgumentTypeError(f"expected one key chunk (no '/', '*', '$', '?', '#', '@', space), got {text!r}")
    return text


def _plain_node_config(args: argparse.Namespace, watchdog_s: float = 0.05) -> Any:
    from drivers.node import NodeConfig

    _deployment(args)
    return NodeConfig(name=args.name, namespace=args.namespace, watchdog_s=watchdog_s)


def _cmd_camera(args: argparse.Namespace) -> int:
    from drivers.camera_driver import CameraConfig, build_camera_driver
    from drivers.node import run_until_signal

    w, h = args.size if args.size is not None else (None, None)
    config = CameraConfig(
        node=_plain_node_config(args),
        camera=args.camera,
        source=args.source,
        width=w,
        height=h,
        fps=args.fps,
        jpeg_quality=args.quality,
        frame_id=args.frame_id,
        intrinsics=args.intrinsics,
        loop=not args.no_loop,
        reconnect_max_s=args.reconnect_max,
    )
    node = build_camera_driver(_open(args), config)
    run_until_signal(node, args.duration, _ready(args.name))
    print(f"driver {args.name}: stopped; {node.status()}", flush=True)
    return 0


def _cmd_eyes(args: argparse.Namespace) -> int:
    from drivers.eye_display_driver import EyeDisplayConfig, build_eye_display_driver
    from drivers.node import run_until_signal

    w, h = args.size
    try:
        config = EyeDisplayConfig(
            node=_plain_node_config(args, args.watchdog_ms * 1e-3),
            width=w,
            height=h,
            fps=args.fps,
            publish=not args.no_publish,
            jpeg_quality=args.quality,
            snapshot_dir=args.snapshot_dir,
            snapshot_every_s=args.snapshot_every,
            window=args.window,
            on_timeout=args.on_timeout,
        )
    except ValueError as exc:
        args.parser.error(str(exc))
    node = build_eye_display_driver(_open(args), config)
    run_until_signal(node, args.duration, _ready(args.name))
    print(f"driver {args.name}: stopped; {node.status()}", flush=True)
    return 0


def _cmd_servo(args: argparse.Namespace) -> int:
    from drivers.node import run_until_signal
    from drivers.servo_driver import ServoBusError, ServoConfigError, ServoDriverConfig, build_servo_driver, load_servo_config
    from kinematics.description import load_description

    try:
        bus = load_servo_config(args.config_file, port=args.port, baud=args.baud)
        dep = _deployment(args)
        description = load_description(args.robot or (dep.robot if dep is not None else None))
        node = build_servo_driver(_open(args), description, ServoDriverConfig(node=_node_config(args), bus=bus))
    except (FileNotFoundError, ServoConfigError) as exc:
        args.parser.error(str(exc))
    try:
        run_until_signal(node, args.duration, _ready(args.name))
    except (ImportError, ServoBusError) as exc:
        print(f"driver {args.name}: {exc}", file=sys.stderr, flush=True)
        return 1
    print(f"driver {args.name}: stopped; {node.status()}", flush=True)
    return 0


def add_driver_commands(sub: Any) -> None:
    """The driver subcommands (sim, router) on ``sub``."""
    sim = sub.add_parser("sim", help="the MuJoCo stand-in served over Zenoh (joints, head camera, eyes, mouse pose)")
    _session_flags(sim, "sim")
    _node_flags(sim, "sim", 250.0)
    sim.add_argument("--robot", type=Path, default=None, help="robot description TOML (default: the bundled robot)")
    sim.add_argument("--cameras", default=None, help="comma-separated cameras to stream, or 'none' (default: the deployment's, else head)")
    sim.add_argument("--camera-fps", type=positive_float, default=30.0, help="camera frames per second (default 30)")
    sim.add_argument("--seed", type=int, default=0, help="seed of the mouse's path")
    sim.set_defaults(func=_cmd_sim)

    cam = sub.add_parser("camera", help="an OpenCV camera (device index, video file or URL) as JPEG CompressedImage (+ CameraInfo)")
    _session_flags(cam, "camera")
    cam.add_argument("--name", type=_key_chunk, default="camera", help="driver name (liveliness <ns>/drivers/<name>; default camera)")
    cam.add_argument(
        "--camera", type=_key_chunk, default="head", help="camera name in the keys <ns>/<camera>/image_raw/compressed (default head)"
    )
    cam.add_argument("--source", default="0", help="device index (e.g. 0), video file or URL (default 0)")
    cam.add_argument("--size", type=_size, default=None, help="published WIDTHxHEIGHT (default: as captured)")
    cam.add_argument("--fps", type=positive_float, default=30.0, help="frames per second at most (files are paced at it; default 30)")
    cam.add_argument("--quality", type=_quality, default=80, help="JPEG quality 1..100 (default 80)")
    cam.add_argument("--frame-id", default="", help="header.frame_id (default <camera>_camera_optical)")
    cam.add_argument("--intrinsics", type=_intrinsics, default=None, help="fx,fy,cx,cy [px] at the published size: also publish CameraInfo")
    cam.add_argument("--no-loop", action="store_true", help="do not rewind a file at its end (it is then reopened after the backoff)")
    cam.add_argument("--reconnect-max", type=positive_float, default=5.0, help="longest wait between reconnect attempts [s] (default 5)")
    cam.add_argument("--duration", type=positive_float, default=None, help="stop after this many seconds (default: until SIGINT/SIGTERM)")
    cam.set_defaults(func=_cmd_camera)

    eyes = sub.add_parser("eyes", help="the face display: eye_display/commands drawn with OpenCV (published image, PNG snapshots, window)")
    _session_flags(eyes, "eyes")
    eyes.add_argument("--name", type=_key_chunk, default="eyes", help="driver name (liveliness <ns>/drivers/<name>; default eyes)")
    eyes.add_argument("--size", type=_size, default=(640, 240), help="display WIDTHxHEIGHT (default 640x240)")
    eyes.add_argument("--fps", type=positive_float, default=30.0, help="redraw rate (default 30)")
    eyes.add_argument("--quality", type=_quality, default=90, help="JPEG quality of the published image 1..100 (default 90)")
    eyes.add_argument("--no-publish", action="store_true", help="do not publish <ns>/eye_display/image_raw/compressed")
    eyes.add_argument("--snapshot-dir", type=Path, default=None, help="write <dir>/eye_display.png (replaced atomically)")
    eyes.add_argument("--snapshot-every", type=positive_float, default=1.0, help="at most one snapshot per this many seconds (default 1)")
    eyes.add_argument(
        "--window", action="store_true", help="show an OpenCV window (needs GUI OpenCV and a display; not the headless build)"
    )
    eyes.add_argument(
        "--on-timeout",
        choices=["neutral", "hold"],
        default="hold",
        help="no command for --watchdog-ms: hold the last expression (default; the runtime sends on change only) or neutral eyes",
    )
    eyes.add_argument("--watchdog-ms", type=positive_float, default=1000.0, help="command timeout (default 1000)")
    eyes.add_argument("--duration", type=positive_float, default=None, help="stop after this many seconds (default: until SIGINT/SIGTERM)")
    eyes.set_defaults(func=_cmd_eyes, parser=eyes)

    servo = sub.add_parser(
        "servo", help="Dynamixel protocol 2.0 servos (neck, ears) in position mode (needs the 'servo' extra: dynamixel-sdk)"
    )
    _session_flags(servo, "servos")
    _node_flags(servo, "servos", 100.0)
    servo.add_argument(
        "--config-file", type=Path, required=True, help="servo TOML: port, baud, [joints.<name>] id/zero/direction (docs/drivers.md)"
    )
    servo.add_argument("--port", default=None, help="serial port, e.g. /dev/ttyUSB0 (overrides the file's)")
    servo.add_argument("--baud", type=int, default=None, help="baud rate, e.g. 1000000 (overrides the file's)")
    servo.add_argument("--robot", type=Path, default=None, help="robot description TOML (default: the bundled robot)")
    servo.set_defaults(func=_cmd_servo, parser=servo)

    router = sub.add_parser("router", help="a Zenoh router (Python session in router mode) for several machines")
    _session_flags(router, None)
    router.add_argument("--duration", type=positive_float, default=None, help="stop after this many seconds")
    router.set_defaults(func=_cmd_router)

    clock = sub.add_parser(
        "clock",
        help="not a driver: measure a running driver's clock offset against this machine (NTP-style, its <ns>/drivers/<name>/clock)",
    )
    _session_flags(clock, None)
    clock.add_argument("--name", type=_key_chunk, default="sim", help="driver name (default sim; default endpoint: its loopback port)")
    clock.add_argument(
        "--exchanges", type=int_in(1, 1024, "a number of exchanges"), default=16, help="clock exchanges, back to back (1..1024; default 16)"
    )
    clock.add_argument("--timeout", type=positive_float, default=5.0, help="for finding the driver and all exchanges [s] (default 5)")
    clock.add_argument("--json", type=Path, default=None, help="also write the estimate to this JSON file")
    clock.set_defaults(func=_cmd_clock)


def _cmd_clock(args: argparse.Namespace) -> int:
    """``driver clock``: query a running driver's clock queryable and print its offset."""
    import json
    import time

    from drivers.clock_sync import ClockQueryError, clock_line, measure_clock_offset
    from drivers.protocol import Keys
    from drivers.session import open_session
    from kinematics.support.clock import WireClock

    dep = _deployment(args)
    keys = Keys(args.namespace)
    connect = args.connect
    zenoh_config, mode = args.zenoh_config, args.mode
    if dep is not None:  # the runtime's session of the file
        zenoh_config, mode = zenoh_config or dep.session.config, mode or dep.session.mode
        connect = connect if connect is not None else (None if dep.session.connect is None else list(dep.session.connect))
    if connect is None and zenoh_config is None:  # the default config: the driver's own loopback port, else all of them
        connect = (
            [loopback_endpoint(DRIVER_PORTS[args.name])]
            if args.name in DRIVER_PORTS
            else [loopback_endpoint(p) for p in DRIVER_PORTS.values()]
        )
    clock = WireClock()  # the runtime's wire clock: the offset is the one to apply to this driver's stamps
    deadline = time.monotonic() + args.timeout
    with open_session(path=zenoh_config, mode=mode, listen=args.listen, connect=connect) as session:
        # Wait (bounded) for the driver's liveliness token: its queryables are declared before it.
        token = keys.liveliness(args.name)
        while not [r for r in session.liveliness().get(token, timeout=0.5) if r.ok is not None]:
            if time.monotonic() > deadline:
                print(
                    f"teleop-rt: error: driver {args.name!r} not present (no liveliness token {token} within {args.timeout:g} s)",
                    file=sys.stderr,
                )
                return 1
            time.sleep(0.05)
        try:
            left = max(0.1, deadline - time.monotonic())
            offset = measure_clock_offset(session, keys.clock(args.name), args.exchanges, left, lambda: clock.to_wire(time.monotonic_ns()))
        except ClockQueryError as exc:
            print(f"teleop-rt: error: {exc}", file=sys.stderr)
            return 1
    print(clock_line(args.name, offset))
    print(f"  key {keys.clock(args.name)}; a stamp of this driver minus {offset.offset_ns / 1e3:.1f} us is on this machine's clock")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"driver": args.name, "key": keys.clock(args.name), **offset.as_dict()}, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


def register(subparsers: Any) -> None:
    """Add ``driver ...`` to the ``teleop-rt`` subcommands (its benchmark, ``measure zenoh``, is teleop_rt's)."""
    driver = subparsers.add_parser("driver", help="run a driver process (the sim stand-in, a camera, servos, the eye display, a router)")
    add_driver_commands(driver.add_subparsers(dest="driver", required=True))


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m drivers <driver> ...``."""
    from drivers.realtime import add_realtime_argument, apply_process_realtime
    from drivers.testing import exit_with_parent

    exit_with_parent()  # started by a runtime or a benchmark: never outlive it
    parser = argparse.ArgumentParser(prog="python -m drivers", description="teleop-rt driver processes (Zenoh).")
    parser.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    add_realtime_argument(parser)  # before anything starts a thread: every thread of the driver inherits it
    sub = parser.add_subparsers(dest="driver", required=True)
    add_driver_commands(sub)
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    apply_process_realtime(args.realtime)
    from drivers.deployment import DeploymentError

    try:
        return int(args.func(args))
    except DeploymentError as exc:
        print(f"python -m drivers: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
