"""Hardware-in-the-loop over Zenoh: the stand-in runs as a separate driver process (``python -m drivers sim``).

The runtime side is the real control loop on :class:`drivers.ZenohBackend`.
Waits poll for a condition with a generous deadline; assertions are on the
order of events (ticks counted), never on wall-clock thresholds.
"""

from __future__ import annotations

import bisect
import json
import math
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest
import zenoh

from drivers.backend import ZenohBackend, ZenohBackendConfig
from drivers.protocol import encode_float64_array
from drivers.session import session_config
from drivers.testing import DriverProcess, free_port, wait_for
from kinematics.description import RobotDescription
from kinematics.fk import ForwardKinematics
from kinematics.ik import WholeBodyIK, hand_pose_of
from kinematics.robot_interface import JointCommand
from kinematics.rotations import axis_angle_to_quaternion, quaternion_to_matrix
from kinematics.targets import BodyTargets, Pose
from teleop_rt.loop import ControlLoop, LoopConfig
from teleop_rt.loop_factory import build_loop
from teleop_rt.sources import SourceUpdate
from teleop_rt.supervisor import Decision, Mode

RATE = 120.0
PERIOD_NS = round(1e9 / RATE)


def sim_args(port: int) -> list[str]:
    return ["sim", "--listen", f"tcp/127.0.0.1:{port}", "--cameras", "none"]


def sim_driver(port: int) -> DriverProcess:
    """The stand-in driver process; its start-up (MuJoCo, Zenoh) may take long on a loaded machine: a generous guard."""
    return DriverProcess(sim_args(port), ready_timeout_s=180.0)


def backend_for(description: RobotDescription, port: int) -> ZenohBackend:
    return ZenohBackend(description, ZenohBackendConfig(connect=(f"tcp/127.0.0.1:{port}",), velocity_feedforward=True))


def query_status(session: zenoh.Session, name: str = "sim") -> dict:
    replies = list(session.get(f"robot/drivers/{name}/status", timeout=5.0))
    oks = [r.ok for r in replies if r.ok is not None]
    assert oks, "no status reply"
    return json.loads(oks[0].payload.to_bytes())


def all_alive(backend: ZenohBackend) -> bool:
    return all(h.alive for h in backend.health())


@pytest.fixture(scope="module")
def driver_port() -> Iterator[int]:
    port = free_port()
    proc = sim_driver(port)
    try:
        proc.start()
        yield port
    finally:
        proc.kill()


@pytest.fixture()
def backend(description: RobotDescription, driver_port: int) -> Iterator[ZenohBackend]:
    b = backend_for(description, driver_port)
    b.connect()
    try:
        wait_for(lambda: b.read_state() is not None and all_alive(b), what="the sim driver", detail=b.health)
        yield b
    finally:
        b.disconnect()


def tick_realtime(loop: ControlLoop, n: int, on_tick: Callable[[int, Decision], None] | None = None) -> list[Mode]:
    """Tick the loop ``n`` times at 120 Hz on the monotonic clock (sleeps between ticks; a late tick runs at once)."""
    return tick_until(loop, lambda modes: len(modes) >= n, f"{n} ticks", on_tick)


def tick_until(
    loop: ControlLoop,
    done: Callable[[list[Mode]], bool],
    what: str,
    on_tick: Callable[[int, Decision], None] | None = None,
    timeout_s: float = 60.0,
) -> list[Mode]:
    """Tick the loop at 120 Hz on the monotonic clock until ``done(modes so far)``; the modes of every tick.

    ``timeout_s`` is a hang guard, not a measurement: on a loaded machine ticks come late and the loop is
    given as many as it takes.
    """
    modes: list[Mode] = []
    deadline = time.monotonic() + timeout_s
    next_ns = time.monotonic_ns()
    while not done(modes):
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out ticking until {what}: {len(modes)} ticks, last modes {modes[-5:]}, {loop.status()}")
        decision = loop.tick(time.monotonic_ns())
        modes.append(decision.mode)
        if on_tick is not None:
            on_tick(len(modes) - 1, decision)
        next_ns += PERIOD_NS
        delay = next_ns - time.monotonic_ns()
        if delay > 0:
            time.sleep(delay * 1e-9)
    return modes


def operator_script(description: RobotDescription, seconds: float, rate_hz: float = 60.0) -> tuple[list[BodyTargets], BodyTargets]:
    """Head yaws to 0.5 rad, the left hand rises 6 cm, the right hand moves 5 cm forward; ramps, then holds."""
    ik = WholeBodyIK(description)
    left0, right0 = hand_pose_of(ik, "left"), hand_pose_of(ik, "right")
    n = int(seconds * rate_hz)
    out = []
    for k in range(n):
        s = min(1.0, k / (0.5 * n))
        s = 0.5 - 0.5 * math.cos(math.pi * s)
        out.append(
            BodyTargets(
                head_orientation=axis_angle_to_quaternion([0, 0, 1], 0.5 * s),
                left_hand=Pose.make(left0.position + [0.0, 0.0, 0.06 * s], left0.orientation),
                right_hand=Pose.make(right0.position + [0.05 * s, 0.0, 0.0], right0.orientation),
                stamp_ns=int(k * 1e9 / rate_hz),
            )
        )
    return out, out[-1]


class ScriptedOperator:
    """Fresh targets every poll; engages when asked (the operator's re-engage gesture)."""

    name = "scripted"

    def __init__(self, targets: Callable[[int], BodyTargets]) -> None:
        self.targets = targets
        self._engage = True

    def engage(self) -> None:
        self._engage = True

    def poll(self, now_ns: int) -> SourceUpdate:
        engage, self._engage = self._engage, False
        return SourceUpdate(targets=self.targets(now_ns), sample_ns=now_ns, engage_requested=engage)

    def anchor(self, hands: dict[str, Pose]) -> None:
        pass

    def reengage_on_hold(self, k: int, decision: Decision) -> None:
        """An ``on_tick``: re-engage whenever the loop waits for consent, as a person at the headset would after a
        fault (on a loaded machine a driver can go silent past the backend's state timeout: a real fault)."""
        if decision.mode is Mode.HOLD:
            self.engage()


def tracking_errors(description: RobotDescription, position: np.ndarray, final: BodyTargets) -> tuple[float, float, float]:
    """Head orientation error [rad] and both hands' position errors [m] of joint positions ``position`` against ``final``."""
    assert final.left_hand is not None and final.right_hand is not None
    fk = ForwardKinematics(description)
    fk.update(position)
    frames = description.frames
    head_err = np.arccos(
        np.clip((np.trace(fk.transform(frames.head)[:3, :3].T @ quaternion_to_matrix(final.head_orientation)) - 1) / 2, -1, 1)
    )
    left_err = np.linalg.norm(fk.transform(frames.left_end_effector)[:3, 3] - final.left_hand.position)
    right_err = np.linalg.norm(fk.transform(frames.right_end_effector)[:3, 3] - final.right_hand.position)
    return float(head_err), float(left_err), float(right_err)


def test_loop_over_zenoh_tracks_neck_and_both_arms(description: RobotDescription, backend: ZenohBackend) -> None:
    targets, final = operator_script(description, seconds=3.0)
    start = time.monotonic_ns() + 50_000_000
    times = [start + t.stamp_ns for t in targets]

    def operator(now_ns: int) -> BodyTargets:  # plays the script at its pace, then holds still on its last pose
        return targets[max(0, bisect.bisect_right(times, now_ns) - 1)]

    # The operator keeps sending (as a streaming client does), so the loop is ACTIVE as long as it ticks, however
    # late its ticks come on a loaded machine; ticking stops once the script has played and the robot has settled.
    source = ScriptedOperator(operator)
    loop = build_loop(description, backend, source, LoopConfig(rate_hz=RATE, gil_switch_interval_s=None))
    modes = tick_until(loop, lambda m: time.monotonic_ns() > times[-1], "the script has played", source.reengage_on_hold)
    assert modes[-1] is Mode.ACTIVE, (modes[-5:], loop.status(), loop.supervisor.faults)
    # Never held for stale input: the operator kept sending (any hold was a backend fault's, re-engaged after).
    assert loop.supervisor.holds == 0, (loop.status(), loop.supervisor.faults)

    def settled(m: list[Mode]) -> bool:  # the servos reached the held pose and stopped (after one tick at least)
        state = backend.read_state()
        if not m or state is None:
            return False
        head_err, left_err, right_err = tracking_errors(description, state.position, final)
        return head_err < math.radians(3.0) and left_err < 0.015 and right_err < 0.015 and float(np.max(np.abs(state.velocity))) < 0.02

    modes = tick_until(loop, settled, "the robot settles on the operator's final pose", source.reengage_on_hold)
    assert modes[-1] is Mode.ACTIVE and loop.supervisor.holds == 0, (loop.status(), loop.supervisor.faults)
    wait_for(lambda: backend.state_ack >= backend.last_seq, what="the last command acknowledged")
    ack = backend.command_ack()  # the contract's acknowledgement: the same numbers, one snapshot
    assert ack.sent_seq == backend.last_seq and ack.acked_seq >= ack.sent_seq and ack.acked_ns > 0
    hops = loop.status()["latency"]  # the loop's telemetry observer heard those acknowledgements
    assert hops["command_to_state"]["n"] > 0  # type: ignore[index]  # status values are typed object
    state = backend.read_state()  # the commands stopped: the driver's watchdog holds the robot where it settled
    assert state is not None
    head_err, left_err, right_err = tracking_errors(description, state.position, final)
    assert head_err < math.radians(3.0), head_err
    assert left_err < 0.015 and right_err < 0.015, (left_err, right_err)
    # ...and they really moved: the neck yawed, both arms left their rest pose.
    for group in ("neck", "left_arm", "right_arm"):
        idx = description.group_indices(group)
        assert np.max(np.abs(state.position[idx] - description.rest[idx])) > 0.02, group


def test_killed_driver_faults_the_loop_which_holds_and_resumes_after_restart_and_reengage(description: RobotDescription) -> None:
    port = free_port()
    proc = sim_driver(port)
    b = backend_for(description, port)
    try:
        proc.start()
        b.connect()
        wait_for(lambda: b.read_state() is not None and all_alive(b), what="the sim driver", detail=b.health)
        ik = WholeBodyIK(description)
        left0, right0 = hand_pose_of(ik, "left"), hand_pose_of(ik, "right")
        t0 = time.monotonic_ns()

        def sweep(now_ns: int) -> BodyTargets:  # the head sweeps back and forth: always mid-motion
            yaw = 0.6 * math.sin(2 * math.pi * 0.5 * (now_ns - t0) * 1e-9)
            return BodyTargets(
                head_orientation=axis_angle_to_quaternion([0, 0, 1], yaw), left_hand=left0, right_hand=right0, stamp_ns=now_ns
            )

        source = ScriptedOperator(sweep)
        loop = build_loop(description, b, source, LoopConfig(rate_hz=RATE, gil_switch_interval_s=None))
        # Following mid-motion: 60 ticks in a row ACTIVE (re-engaging after a fault the load may cause at start-up).
        modes = tick_until(
            loop, lambda m: len(m) >= 60 and all(x is Mode.ACTIVE for x in m[-60:]), "60 ticks following", source.reengage_on_hold
        )

        events: dict[str, int] = {}

        def watch(k: int, decision: Decision) -> None:
            if "dead" not in events and not all_alive(b):
                events["dead"] = k
            if "fault" not in events and loop.supervisor.mode is Mode.FAULT:
                events["fault"] = k

        proc.sigkill()  # mid-motion, no chance to clean up
        # However long the loss takes to show, the loop faults on the tick it sees it (or the next); then 12 more ticks.
        modes = tick_until(loop, lambda m: "fault" in events and len(m) > events["fault"] + 12, "the loop faults", watch)
        assert "dead" in events and events["fault"] <= events["dead"] + 1, (events, b.health())
        dead = [h for h in b.health() if not h.alive]
        assert any(h.name == "driver.sim" for h in dead), dead
        assert all(m is Mode.FAULT for m in modes[events["fault"] :]), modes[events["fault"] :]  # faulted while it is dead
        assert loop.smoother.braking

        proc.start()  # the driver comes back on the same endpoint; the peer reconnects by itself
        wait_for(lambda: all_alive(b), what="the driver's return")
        modes = tick_until(loop, lambda m: bool(m) and m[-1] is not Mode.FAULT, "the fault clears")
        assert modes[-1] is Mode.HOLD  # alive again, but waits for the operator
        modes = tick_realtime(loop, 12)
        assert Mode.ACTIVE not in modes, modes  # ...and keeps waiting: no consent, no motion
        seq_before = b.state_ack
        source.engage()
        tick_until(loop, lambda m: bool(m) and m[-1] is Mode.ACTIVE, "the loop follows the re-engaged operator")
        wait_for(lambda: b.state_ack >= b.last_seq, what="the resumed commands acknowledged")
        assert b.state_ack > seq_before  # the new driver process acknowledges the resumed commands
    finally:
        b.disconnect()
        proc.kill()


def at_rest(backend: ZenohBackend, *joints: int) -> bool:
    """The newest joint state shows ``joints`` (default: all) not moving."""
    state = backend.read_state()
    idx = list(joints) if joints else slice(None)
    return state is not None and float(np.max(np.abs(state.velocity[idx]))) < 0.01


def wait_for_states(backend: ZenohBackend, n: int) -> None:
    """Until ``n`` more joint states have arrived from the driver (counted by the backend, not guessed from a sleep)."""
    seen = backend.counters["states"]
    wait_for(lambda: backend.counters["states"] >= seen + n, what=f"{n} more joint states")


def test_driver_brakes_on_its_watchdog_when_commands_stop(description: RobotDescription, backend: ZenohBackend) -> None:
    i = description.index("neck_yaw")
    state = backend.read_state()
    assert state is not None
    start = float(state.position[i])
    goal = np.array(state.position)
    goal[i] = description.lower[i] if start > 0 else description.upper[i]  # as far as the limits allow
    before = query_status(backend._session)["watchdog_trips"]
    backend.send_command(JointCommand(time.monotonic_ns(), goal, np.zeros(description.n_joints)))  # once, then silence
    n_groups = len(description.groups)
    wait_for(lambda: query_status(backend._session)["watchdog_trips"] >= before + n_groups, what="the watchdog on every group")
    status = query_status(backend._session)
    assert "neck" in status["held_groups"]
    wait_for(lambda: at_rest(backend, i), what="the neck braked to a stop")
    held = backend.read_state()
    assert held is not None
    wait_for_states(backend, 20)  # the driver keeps publishing while it holds
    later = backend.read_state()
    assert later is not None
    # Braked and holding: it stopped well short of the goal and stays where it stopped.
    assert abs(later.position[i] - goal[i]) > 0.3, (start, later.position[i])
    assert abs(later.position[i] - held.position[i]) < 0.01
    assert abs(later.velocity[i]) < 0.05


def raw_session(port: int) -> zenoh.Session:
    return zenoh.open(session_config(connect=[f"tcp/127.0.0.1:{port}"]))


def test_out_of_limit_and_malformed_commands_are_rejected_counted_and_do_not_move(
    description: RobotDescription, backend: ZenohBackend, driver_port: int
) -> None:
    idx = description.group_indices("neck")
    upper = description.upper[idx]
    s = raw_session(driver_port)
    try:
        wait_for(lambda: query_status(s)["name"] == "sim", what="status")
        # Earlier tests' commands have stopped: the watchdog holds every group and the robot is at rest.
        wait_for(lambda: set(query_status(s)["held_groups"]) == set(description.groups) and at_rest(backend), what="the robot held at rest")
        before_status = query_status(s)
        before = backend.read_state()
        assert before is not None
        pub = s.declare_publisher("robot/neck_controller/commands")
        bad = [
            encode_float64_array(upper + 0.5),  # outside the limits
            encode_float64_array(np.zeros(idx.size + 1)),  # wrong size
            encode_float64_array(np.array([0.1, math.nan, 0.0])),  # not finite
            b"\x00\x01\x00\x00garbage",  # not CDR of a Float64MultiArray
        ]
        for payload in bad:
            pub.put(payload)
        wait_for(lambda: query_status(s)["rejected"] >= before_status["rejected"] + len(bad), what="the rejections")
        after_status = query_status(s)
        assert after_status["rejected_limits"] - before_status["rejected_limits"] == 1
        assert after_status["rejected_malformed"] - before_status["rejected_malformed"] == 3
        assert after_status["applied"] == before_status["applied"]  # none executed
        wait_for_states(backend, 10)  # states published after the rejections
        after = backend.read_state()
        assert after is not None
        assert np.max(np.abs(after.position[idx] - before.position[idx])) < 0.01
    finally:
        s.close()


def test_foreign_client_with_plain_zenoh_reads_joint_states_and_commands_the_neck(driver_port: int) -> None:
    """No project code on the wire side: plain zenoh + rosbags and the documented keys."""
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    F = ts.types["std_msgs/msg/Float64MultiArray"]
    Layout, Dim = ts.types["std_msgs/msg/MultiArrayLayout"], ts.types["std_msgs/msg/MultiArrayDimension"]
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{driver_port}"]))
    s = zenoh.open(conf)
    latest: dict[str, object] = {}
    try:
        sub = s.declare_subscriber(
            "robot/joint_states",
            lambda sample: latest.__setitem__("msg", ts.deserialize_cdr(sample.payload.to_bytes(), "sensor_msgs/msg/JointState")),
        )
        wait_for(lambda: "msg" in latest, what="a joint state")
        msg = latest["msg"]
        names = list(msg.name)  # type: ignore[attr-defined]
        assert {"neck_yaw", "neck_pitch", "neck_roll", "left_joint_1", "right_joint_7"} <= set(names)
        yaw0 = float(msg.position[names.index("neck_yaw")])  # type: ignore[attr-defined]
        goal = 0.4 if yaw0 < 0.2 else 0.0
        pub = s.declare_publisher("robot/neck_controller/commands")
        cmd = ts.serialize_cdr(
            F(layout=Layout(dim=[Dim(label="neck", size=3, stride=3)], data_offset=0), data=np.array([goal, 0.0, 0.0])),
            "std_msgs/msg/Float64MultiArray",
        )

        def moved() -> bool:
            pub.put(bytes(cmd))  # keep the watchdog fed, as a controller would at its rate
            m = latest["msg"]
            return abs(float(m.position[list(m.name).index("neck_yaw")]) - goal) < 0.02  # type: ignore[attr-defined]

        wait_for(moved, what="the neck to reach the foreign client's goal")
        sub.undeclare()
    finally:
        s.close()
