"""Hardware-in-the-loop over Zenoh: the stand-in runs as a separate driver process (``python -m drivers sim``).

The runtime side is the real control loop on :class:`drivers.ZenohBackend`.
Waits poll for a condition with a generous deadline; assertions are on the
order of events (ticks counted), never on wall-clock thresholds.
"""

from __future__ import annotations

import json
import math
import time
from typing import Callable, Iterator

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
from teleop_rt.sources import ReplaySource, SourceUpdate
from teleop_rt.supervisor import Mode

RATE = 120.0
PERIOD_NS = round(1e9 / RATE)


def sim_args(port: int) -> list[str]:
    return ["sim", "--listen", f"tcp/127.0.0.1:{port}", "--cameras", "none"]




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
    proc = DriverProcess(sim_args(port))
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
        wait_for(lambda: b.read_state() is not None and all_alive(b), what="the sim driver")
        yield b
    finally:
        b.disconnect()


def tick_realtime(loop: ControlLoop, n: int, on_tick: Callable[[int, object], None] | None = None) -> list[Mode]:
    """Tick the loop ``n`` times at 120 Hz on the monotonic clock (sleeps between ticks)."""
    modes = []
    next_ns = time.monotonic_ns()
    for k in range(n):
        decision = loop.tick(time.monotonic_ns())
        modes.append(decision.mode)
        if on_tick is not None:
            on_tick(k, decision)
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


def test_loop_over_zenoh_tracks_neck_and_both_arms(description: RobotDescription, backend: ZenohBackend) -> None:
    targets, final = operator_script(description, seconds=3.0)
    start = time.monotonic_ns() + 50_000_000
    source = ReplaySource(targets, start_ns=start)
    loop = build_loop(description, backend, source, LoopConfig(rate_hz=RATE, gil_switch_interval_s=None))
    modes = tick_realtime(loop, int(3.0 * RATE))
    assert Mode.ACTIVE in modes and modes[-1] is Mode.ACTIVE, modes[-5:]
    wait_for(lambda: backend.state_ack >= backend.last_seq, what="the last command acknowledged")
    ack = backend.command_ack()  # the contract's acknowledgement: the same numbers, one snapshot
    assert ack.sent_seq == backend.last_seq and ack.acked_seq >= ack.sent_seq and ack.acked_ns > 0
    hops = loop.status()["latency"]  # the loop's telemetry observer heard those acknowledgements
    assert hops["command_to_state"]["n"] > 0  # type: ignore[index]  # status values are typed object
    time.sleep(0.3)  # let the servos settle on the last target
    state = backend.read_state()
    assert state is not None
    fk = ForwardKinematics(description)
    fk.update(state.position)
    frames = description.frames
    head_err = np.arccos(np.clip((np.trace(fk.transform(frames.head)[:3, :3].T @ quaternion_to_matrix(final.head_orientation)) - 1) / 2, -1, 1))
    left_err = np.linalg.norm(fk.transform(frames.left_end_effector)[:3, 3] - final.left_hand.position)
    right_err = np.linalg.norm(fk.transform(frames.right_end_effector)[:3, 3] - final.right_hand.position)
    assert head_err < math.radians(3.0), head_err
    assert left_err < 0.015 and right_err < 0.015, (left_err, right_err)
    # ...and they really moved: the neck yawed, both arms left their rest pose.
    for group in ("neck", "left_arm", "right_arm"):
        idx = description.group_indices(group)
        assert np.max(np.abs(state.position[idx] - description.rest[idx])) > 0.02, group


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


def test_killed_driver_faults_the_loop_which_holds_and_resumes_after_restart_and_reengage(description: RobotDescription) -> None:
    port = free_port()
    proc = DriverProcess(sim_args(port))
    b = backend_for(description, port)
    try:
        proc.start()
        b.connect()
        wait_for(lambda: b.read_state() is not None and all_alive(b), what="the sim driver")
        ik = WholeBodyIK(description)
        left0, right0 = hand_pose_of(ik, "left"), hand_pose_of(ik, "right")
        t0 = time.monotonic_ns()

        def sweep(now_ns: int) -> BodyTargets:  # the head sweeps back and forth: always mid-motion
            yaw = 0.6 * math.sin(2 * math.pi * 0.5 * (now_ns - t0) * 1e-9)
            return BodyTargets(head_orientation=axis_angle_to_quaternion([0, 0, 1], yaw), left_hand=left0, right_hand=right0, stamp_ns=now_ns)

        source = ScriptedOperator(sweep)
        loop = build_loop(description, b, source, LoopConfig(rate_hz=RATE, gil_switch_interval_s=None))
        modes = tick_realtime(loop, 60)
        assert modes[-1] is Mode.ACTIVE

        events: dict[str, int] = {}

        def watch(k: int, decision: object) -> None:
            if "dead" not in events and not all_alive(b):
                events["dead"] = k
            if "fault" not in events and loop.supervisor.mode is Mode.FAULT:
                events["fault"] = k

        proc.sigkill()  # mid-motion, no chance to clean up
        modes = tick_realtime(loop, 60, watch)
        assert "dead" in events and "fault" in events, (events, b.health())
        assert events["fault"] <= events["dead"] + 1  # the loop faults on the tick it sees the loss (or the next)
        # Generous: the driver's loss shows within 12 ticks (100 ms at 120 Hz) -- on loopback it is milliseconds.
        assert events["dead"] <= 12, events
        dead = [h for h in b.health() if not h.alive]
        assert any(h.name == "driver.sim" for h in dead), dead
        assert all(m is Mode.FAULT for m in modes[events["fault"] :])
        assert loop.smoother.braking if hasattr(loop.smoother, "braking") else True

        proc.start()  # the driver comes back on the same endpoint; the peer reconnects by itself
        wait_for(lambda: all_alive(b), what="the driver's return")
        modes = tick_realtime(loop, 12)
        assert modes[-1] is Mode.HOLD  # alive again, but waits for the operator
        source.engage()
        seq_before = b.state_ack
        modes = tick_realtime(loop, 30)
        assert modes[-1] is Mode.ACTIVE
        assert b.state_ack > seq_before  # the new driver process acknowledges the resumed commands
    finally:
        b.disconnect()
        proc.kill()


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
    time.sleep(0.3)
    held = backend.read_state()
    assert held is not None
    time.sleep(0.2)
    later = backend.read_state()
    assert later is not None
    # Braked and holding: it stopped well short of the goal and stays where it stopped.
    assert abs(later.position[i] - goal[i]) > 0.3, (start, later.position[i])
    assert abs(later.position[i] - held.position[i]) < 0.01
    assert abs(later.velocity[i]) < 0.05


def raw_session(port: int) -> zenoh.Session:
    return zenoh.open(session_config(connect=[f"tcp/127.0.0.1:{port}"]))


def test_out_of_limit_and_malformed_commands_are_rejected_counted_and_do_not_move(description: RobotDescription, backend: ZenohBackend, driver_port: int) -> None:
    idx = description.group_indices("neck")
    upper = description.upper[idx]
    s = raw_session(driver_port)
    try:
        wait_for(lambda: query_status(s)["name"] == "sim", what="status")
        time.sleep(0.2)  # earlier tests' commands have settled; the watchdog holds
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
        time.sleep(0.1)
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
        sub = s.declare_subscriber("robot/joint_states", lambda sample: latest.__setitem__("msg", ts.deserialize_cdr(sample.payload.to_bytes(), "sensor_msgs/msg/JointState")))
        wait_for(lambda: "msg" in latest, what="a joint state")
        msg = latest["msg"]
        names = list(msg.name)  # type: ignore[attr-defined]
        assert {"neck_yaw", "neck_pitch", "neck_roll", "left_joint_1", "right_joint_7"} <= set(names)
        yaw0 = float(msg.position[names.index("neck_yaw")])  # type: ignore[attr-defined]
        goal = 0.4 if yaw0 < 0.2 else 0.0
        pub = s.declare_publisher("robot/neck_controller/commands")
        cmd = ts.serialize_cdr(F(layout=Layout(dim=[Dim(label="neck", size=3, stride=3)], data_offset=0), data=np.array([goal, 0.0, 0.0])), "std_msgs/msg/Float64MultiArray")

        def moved() -> bool:
            pub.put(bytes(cmd))  # keep the watchdog fed, as a controller would at its rate
            m = latest["msg"]
            return abs(float(m.position[list(m.name).index("neck_yaw")]) - goal) < 0.02  # type: ignore[attr-defined]

        wait_for(moved, what="the neck to reach the foreign client's goal")
        sub.undeclare()
    finally:
        s.close()
