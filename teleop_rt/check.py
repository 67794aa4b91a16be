"""``teleop-rt check --config FILE``: the pre-flight of a deployment. It moves nothing.

On its own Zenoh session (the deployment's, so the runtime's credentials and ACL) it
listens for a short window and reports, per driver of the file: liveliness token,
status (counters, device health), joint names and their order against the robot
description, current positions against the limits, the clock offset and its
uncertainty, the rate of its states; per camera the frame rate and size; and whether
the ACL lets this session's commands through.

The command probe is one *empty* ``Float64MultiArray`` (0 values) per joint group a
teleop-rt driver serves: malformed for every group, so the driver rejects and counts
it (``rejected_malformed``) and never executes it; its ``received`` counter going up
says the put reached it. Token-less drivers (ros2_kortex behind the bridge) have no
status to read and are not probed. Nothing else is published: no ``ZenohBackend`` is
built, because its ``disconnect`` brakes, which is a command.

Exit status: 0 the loop could run (warnings printed), 1 something would stop it (the
reasons printed), 2 the file or the session is unusable.
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from drivers.deployment import Deployment
from drivers.session import undeclare_all

PROBE_PAYLOAD_DIMS: tuple[tuple[str, int, int], ...] = (("check", 0, 0),)


@dataclass
class CheckReport:
    """What ``check`` found: printable lines, the reasons the loop could not run, warnings, JSON detail."""

    lines: list[str] = field(default_factory=list)
    failures: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    detail: dict[str, Any] = field(default_factory=dict)
    elapsed_s: float = 0.0

    @property
    def ok(self) -> bool:
        return not self.failures

    def fail(self, why: str) -> None:
        self.failures.append(why)
        self.lines.append(f"  FAIL {why}")

    def warn(self, why: str) -> None:
        self.warnings.append(why)
        self.lines.append(f"  warn {why}")

    def text(self) -> str:
        verdict = "ready: the loop can run" if self.ok else f"NOT READY ({len(self.failures)} reason(s)): " + "; ".join(self.failures)
        return "\n".join([*self.lines, f"check: {verdict} ({len(self.warnings)} warning(s), {self.elapsed_s:.2f} s)"])

    def write_json(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        out = {"ok": self.ok, "failures": self.failures, "warnings": self.warnings, "elapsed_s": self.elapsed_s, **self.detail}
        path.write_text(json.dumps(out, indent=2, default=str) + "\n")


class _Listener:
    """Joint states (names, arrival times, last positions per message shape) and camera frames, from Zenoh threads."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.states: dict[tuple[str, ...], list[tuple[int, np.ndarray]]] = {}  # names -> [(arrival ns, positions)]
        self.bad_states = 0
        self.frames: dict[str, list[tuple[int, bytes]]] = {}  # camera -> [(arrival ns, jpeg)]
        self.infos: dict[str, tuple[int, int]] = {}

    def on_state(self, sample: Any) -> None:
        from drivers.protocol import ProtocolError, decode_joint_state

        now = time.monotonic_ns()
        try:
            msg = decode_joint_state(sample.payload.to_bytes())
        except ProtocolError:
            with self.lock:
                self.bad_states += 1
            return
        with self.lock:
            self.states.setdefault(msg.names, []).append((now, msg.position))

    def on_image(self, camera: str, sample: Any) -> None:
        from drivers.protocol import ProtocolError, decode_compressed_image

        try:
            msg = decode_compressed_image(sample.payload.to_bytes())
        except ProtocolError:
            return
        with self.lock:
            self.frames.setdefault(camera, []).append((time.monotonic_ns(), msg.data))

    def on_info(self, camera: str, sample: Any) -> None:
        from drivers.protocol import ProtocolError, decode_camera_info

        try:
            w, h, *_ = decode_camera_info(sample.payload.to_bytes())
        except ProtocolError:
            return
        with self.lock:
            self.infos[camera] = (w, h)


def _rate(times: list[int], t_start: int, t_end: int) -> float:
    """Messages per second in the window (a count, not the spread of a burst)."""
    return len(times) / max(1e-9, (t_end - t_start) * 1e-9)


def run_check(
    deployment: Deployment, timeout_s: float = 5.0, window_s: float = 0.5, probe: bool = True, clock_exchanges: int = 8
) -> CheckReport:
    """Check ``deployment`` on its own session; see the module docstring.

    Args:
        timeout_s: how long to wait for the required drivers' tokens and a complete state.
        window_s: how long to listen for rates once everything is there.
        probe: send the empty-command probe (see above) to find out whether the ACL passes our commands.

    Raises:
        ValueError, FileNotFoundError: the session config is unusable (zenoh refuses it).
    """
    import zenoh

    from drivers.clock_sync import ClockQueryError, measure_clock_offset, same_machine_offset_ns
    from drivers.protocol import Keys, encode_float64_array
    from drivers.session import session_config
    from kinematics.description import load_description
    from kinematics.support.clock import WireClock

    t0 = time.monotonic()
    rep = CheckReport()
    d = load_description(deployment.robot)
    keys = Keys(deployment.namespace)
    rep.lines.append(
        f"deployment {deployment.path}: robot {d.name} ({d.n_joints} joints), backend {deployment.backend}, namespace {deployment.namespace}"
    )
    if deployment.backend == "sim":
        rep.lines.append("  the in-process stand-in: nothing runs over Zenoh, nothing to check")
        rep.elapsed_s = time.monotonic() - t0
        return rep
    s = deployment.session
    rep.lines.append(
        f"zenoh: mode {s.mode or '(the file)'}, connect {', '.join(s.connect or ()) or '(the file)'}, config {s.config or 'config/zenoh/peer-loopback.json5'}"
    )
    try:
        session = zenoh.open(session_config(s.config, mode=s.mode, listen=s.listen, connect=s.connect))
    except zenoh.ZError as exc:
        raise ValueError(f"zenoh session: {exc}") from None
    listener = _Listener()
    entities: list[Any] = []
    phases: dict[str, float] = {"session_open_s": time.monotonic() - t0}
    rep.detail["phases"] = phases
    try:
        entities.append(session.declare_subscriber(keys.joint_states, listener.on_state))
        for cam in deployment.cameras:
            entities.append(session.declare_subscriber(keys.image(cam), partial(listener.on_image, cam)))
            entities.append(session.declare_subscriber(keys.camera_info(cam), partial(listener.on_info, cam)))
        token_drivers = [dr for dr in deployment.drivers.values() if dr.token]

        # A liveliness subscriber with history (not a get, which may wait out its whole timeout): tokens as they come and go.
        alive_tokens: set[str] = set()

        def on_token(sample: Any) -> None:
            try:
                name = keys.driver_of_liveliness_key(str(sample.key_expr))
            except ValueError:
                return
            with listener.lock:
                (alive_tokens.add if sample.kind == zenoh.SampleKind.PUT else alive_tokens.discard)(name)

        entities.append(session.liveliness().declare_subscriber(keys.all_liveliness, on_token, history=True))

        def tokens() -> set[str]:
            with listener.lock:
                return set(alive_tokens)

        def heard() -> set[str]:
            with listener.lock:
                return {n for names in listener.states for n in names}

        deadline = t0 + timeout_s
        present: set[str] = set()
        while True:
            present = tokens()
            if all(dr.name in present for dr in token_drivers if dr.required) and set(d.joint_names) <= heard():
                break
            if time.monotonic() > deadline:
                break
            time.sleep(0.02)
        phases["drivers_seen_s"] = time.monotonic() - t0
        listen_start = time.monotonic_ns()
        time.sleep(window_s)  # the rates' window
        present = tokens()
        listen_end = time.monotonic_ns()

        with listener.lock:
            states = {k: list(v) for k, v in listener.states.items()}
            frames = {k: list(v) for k, v in listener.frames.items()}
            infos = dict(listener.infos)
        clock = WireClock()
        statuses: dict[str, dict[str, Any]] = {}
        rep.detail["drivers"] = {}
        for dr in deployment.drivers.values():
            info: dict[str, Any] = {"token": dr.token, "required": dr.required, "groups": list(dr.groups)}
            rep.detail["drivers"][dr.name] = info
            alive = dr.name in present if dr.token else None
            info["alive"] = alive
            head = f"driver {dr.name}: " + (
                "no liveliness token expected (bridge)"
                if alive is None
                else ("alive (liveliness token)" if alive else "NOT PRESENT (no liveliness token)")
            )
            rep.lines.append(head + ("" if dr.required else " [optional]"))
            if alive is False:
                (rep.fail if dr.required else rep.warn)(f"{dr.name}: no liveliness token {keys.liveliness(dr.name)} within {timeout_s:g} s")
                continue
            if alive:
                replies = [r.ok for r in session.get(keys.status(dr.name), timeout=1.0) if r.ok is not None]
                if replies:
                    st = json.loads(replies[0].payload.to_bytes())
                    statuses[dr.name] = st
                    info["status"] = st
                    rep.lines.append(
                        f"  status: received {st.get('received', 0)}, applied {st.get('applied', 0)}, rejected {st.get('rejected', 0)}, "
                        f"watchdog {st.get('watchdog', 'n/a')} (trips {st.get('watchdog_trips', 0)}), device {'ok' if st.get('device_ok', True) else 'NOT OK'}"
                    )
                    if st.get("device_ok") is False:
                        rep.warn(f"{dr.name}: device not ok: {str(st.get('device', ''))[:200]}")
                else:
                    rep.warn(f"{dr.name}: no status reply on {keys.status(dr.name)}")
                try:
                    off = measure_clock_offset(
                        session, keys.clock(dr.name), clock_exchanges, 1.0, lambda: clock.to_wire(time.monotonic_ns())
                    )
                    info["clock"] = off.as_dict()
                    # A driver on this machine (same boot id in its status): the truth is the difference of the two
                    # processes' start-up wire-clock offsets, not 0, when a host moved the realtime clock between them.
                    same = same_machine_offset_ns(statuses.get(dr.name), clock.offset_ns)
                    info["clock"]["same_machine_ns"] = same
                    line = f"  clock (driver - runtime): {off.describe()}; 0 within the uncertainty: {'yes' if off.contains(0.0) else 'no'}"
                    if same is not None:
                        line += f"; same machine: start-up offsets {same / 1e3:+.1f} us apart, within the uncertainty: {'yes' if off.contains(same) else 'no'}"
                    rep.lines.append(line)
                    if same is not None and abs(same) > 1e6:
                        rep.warn(
                            f"{dr.name}: this machine's realtime clock moved {same / 1e6:+.2f} ms between the driver's start-up and this check's: "
                            "their wire stamps disagree by that (a host slewing or stepping the clock; restart the driver to re-read it)"
                        )
                    elif same is None and not off.contains(0.0) and abs(off.offset_ns) > 1e6:
                        rep.warn(
                            f"{dr.name}: clock {off.offset_ns / 1e6:+.2f} ms +- {off.uncertainty_ns / 1e6:.2f} ms off this machine's (fix chrony/PTP: capture times would be wrong)"
                        )
                except ClockQueryError as exc:
                    rep.warn(f"{dr.name}: clock: {exc}")
            _check_joints(rep, d, dr, states, listen_start, listen_end, info)
        for cam, spec in deployment.cameras.items():
            _check_camera(rep, cam, spec, frames.get(cam, []), infos.get(cam), listen_start, listen_end)
        missing = [j for j in d.joint_names if not any(j in names for names in states)]
        if missing:
            rep.fail(
                f"no joint state names {', '.join(missing[:6])}{' ...' if len(missing) > 6 else ''}: the loop never gets a complete state"
            )
        phases["status_clock_joints_s"] = time.monotonic() - t0
        if probe:
            _probe_commands(rep, session, deployment, keys, statuses, encode_float64_array)
        phases["probe_s"] = time.monotonic() - t0
    finally:
        undeclare_all(entities)
        session.close()
    rep.elapsed_s = time.monotonic() - t0
    return rep


def _check_joints(
    rep: CheckReport,
    d: Any,
    dr: Any,
    states: dict[tuple[str, ...], list[tuple[int, np.ndarray]]],
    t_start: int,
    t_end: int,
    info: dict[str, Any],
) -> None:
    """Names and order of the driver's joints in its states, positions against the limits, state rate."""
    if not dr.groups:
        return
    expect = [j for g in d.groups if g in dr.groups for j in d.groups[g]]
    mine = [(names, log) for names, log in states.items() if set(expect) & set(names)]
    if not mine:
        rep.fail(f"{dr.name}: no joint state with its joints ({', '.join(dr.groups)})")
        return
    names, log = max(mine, key=lambda m: len(m[1]))
    got = [n for n in names if n in expect]
    missing = [j for j in expect if j not in names]
    unknown = [n for n in names if n not in d._index]
    order = "as the description" if got == [j for j in expect if j in names] else "differs from the description (mapped by name)"
    rep.lines.append(
        f"  joints: {len(got)} of {len(expect)} ({', '.join(dr.groups)}), order {order}" + (f"; unknown names {unknown}" if unknown else "")
    )
    info.update(joint_names=list(names), missing=missing, unknown=unknown)
    if missing:
        rep.fail(f"{dr.name}: its joint states lack {', '.join(missing)}")
    if unknown:
        rep.warn(f"{dr.name}: joint names the description does not have (ignored): {', '.join(unknown[:6])}")
    times = [t for t, _ in log if t_start <= t <= t_end]
    rate = _rate(times, t_start, t_end)
    info["state_rate_hz"] = rate
    rep.lines.append(f"  states: {rate:.0f} Hz over {(t_end - t_start) * 1e-9:.2f} s ({len(times)} messages)")
    if not times:
        rep.fail(f"{dr.name}: no joint state in the last {(t_end - t_start) * 1e-9:.2f} s (frozen or gone)")
    elif rate and rate < 10:
        rep.warn(f"{dr.name}: states at {rate:.1f} Hz only")
    q = log[-1][1]
    outside = []
    for k, n in enumerate(names):
        if n in d._index:
            i = d._index[n]
            if not (d.lower[i] - 1e-6 <= q[k] <= d.upper[i] + 1e-6):
                outside.append(f"{n} {q[k]:+.3f} rad not in [{d.lower[i]:+.3f}, {d.upper[i]:+.3f}]")
    worst = min((min(q[k] - d.lower[d._index[n]], d.upper[d._index[n]] - q[k]) for k, n in enumerate(names) if n in d._index), default=0.0)
    rep.lines.append(
        f"  positions: {'all within the limits' if not outside else f'{len(outside)} OUTSIDE the limits'} (closest to a limit: {worst:+.3f} rad)"
    )
    info["positions"] = {n: float(q[k]) for k, n in enumerate(names)}
    for o in outside:
        rep.fail(f"{dr.name}: {o}: the first command would jump it to the limit")


def _check_camera(
    rep: CheckReport, cam: str, spec: Any, frames: list[tuple[int, bytes]], info: tuple[int, int] | None, t_start: int, t_end: int
) -> None:
    from drivers.imaging import decode_jpeg

    times = [t for t, _ in frames if t_start <= t <= t_end]
    if not frames:
        rep.lines.append(f"camera {cam}: NO FRAMES")
        rep.warn(f"camera {cam}: no frame (the operator gets no video; the loop runs)")
        return
    fps = _rate(times, t_start, t_end)
    try:
        h, w = decode_jpeg(frames[-1][1]).shape[:2]
        size = f"{w}x{h}"
    except ValueError:
        w = h = 0
        size = "undecodable"
    rep.lines.append(
        f"camera {cam}: {fps:.1f} fps, {size} (JPEG {len(frames[-1][1])} B){'' if info is None else f', CameraInfo {info[0]}x{info[1]}'}"
    )
    if spec.width is not None and spec.height is not None and (w, h) != (spec.width, spec.height):
        rep.warn(f"camera {cam}: {size}, the deployment says {spec.width}x{spec.height}")
    if spec.fps is not None and fps < 0.5 * spec.fps:
        rep.warn(f"camera {cam}: {fps:.1f} fps, the deployment says {spec.fps:g}")


def _probe_commands(
    rep: CheckReport, session: Any, deployment: Deployment, keys: Any, statuses: dict[str, dict[str, Any]], encode: Any
) -> None:
    """One empty (malformed: never executed) command per group of each teleop-rt driver; did it arrive?"""
    empty = encode(np.zeros(0), PROBE_PAYLOAD_DIMS)
    rep.detail["commands"] = {}
    for name, before in statuses.items():
        groups = deployment.drivers[name].groups
        if not groups:
            continue
        for g in groups:
            session.put(deployment.groups[g].key, empty)
        deadline = time.monotonic() + 1.0
        after = before
        while time.monotonic() < deadline:
            replies = [r.ok for r in session.get(keys.status(name), timeout=0.5) if r.ok is not None]
            after = json.loads(replies[0].payload.to_bytes()) if replies else before
            if after.get("received", 0) - before.get("received", 0) >= len(groups):
                break
            time.sleep(0.02)
        got = after.get("received", 0) - before.get("received", 0)
        applied = after.get("applied", 0) - before.get("applied", 0)
        permitted = got >= len(groups)
        rep.detail["commands"][name] = {"probes": len(groups), "received": got, "permitted": permitted}
        rep.lines.append(
            f"commands to {name}: {'permitted' if permitted else 'REFUSED'} for this session ({got} of {len(groups)} empty probes arrived, rejected as malformed; applied {applied})"
        )
        if not permitted:
            rep.fail(
                f"commands to {name} do not arrive: this session's user may not publish {', '.join(deployment.groups[g].key for g in groups)} (ACL), or they are not routed"
            )
    for dr in deployment.drivers.values():
        if not dr.token and dr.groups:
            rep.lines.append(f"commands to {dr.name}: not probed (no status queryable behind the bridge)")


def _cmd_check(args: Any) -> int:
    import sys

    from drivers.deployment import DeploymentError, load_deployment

    try:
        deployment = load_deployment(args.config)
        report = run_check(deployment, timeout_s=args.timeout, window_s=args.window, probe=args.probe)
    except (DeploymentError, ValueError, FileNotFoundError) as exc:
        print(f"teleop-rt: error: {exc}", file=sys.stderr)
        return 2
    print(report.text(), flush=True)
    if args.json:
        report.write_json(args.json)
        print(f"wrote {args.json}")
    return 0 if report.ok else 1


def register(sub: Any) -> None:
    """``teleop-rt check`` on the top-level subparsers."""
    import argparse

    from kinematics.support.cli_args import float_in

    p = sub.add_parser(
        "check", help="pre-flight of a deployment file: drivers, joints, limits, clocks, rates, cameras, command ACL; moves nothing"
    )
    p.add_argument("--config", type=Path, required=True, help="deployment TOML (docs/deployment.md)")
    p.add_argument(
        "--timeout",
        type=float_in(0.1, 600.0, "seconds"),
        default=5.0,
        help="wait this long for the required drivers and a complete state (default 5)",
    )
    p.add_argument(
        "--window", type=float_in(0.05, 60.0, "seconds"), default=0.5, help="listen this long for the state and camera rates (default 0.5)"
    )
    p.add_argument(
        "--probe",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="send one empty (malformed, never executed) command per group to see whether the ACL passes ours (default on)",
    )
    p.add_argument("--json", type=Path, default=None, help="also write the findings to this JSON file")
    p.set_defaults(func=_cmd_check)
