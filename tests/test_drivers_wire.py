"""What a foreign ROS 2 user meets on the wire: the stand-in as a separate driver process (``python -m drivers sim``).

The client side is plain ``zenoh`` + ``rosbags`` (no project code), written from docs/drivers.md:
command layouts are explicit (never guessed from the length), a put on a wildcard moves nothing,
``--watchdog hold-last`` latches a plain ros2_control command like a stock forward_command_controller
while the runtime's own commands keep the brake, joint states never repeat and their stamps strictly
increase, a wildcard status query says which driver answered, and a frozen (SIGSTOPped) driver
faults the runtime's loop from its state stream although its liveliness token stays.
Assertions are on outcomes; waits are generous deadlines.
"""

from __future__ import annotations

import json
import signal
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
import zenoh

from drivers.backend import ZenohBackend, ZenohBackendConfig
from drivers.protocol import typestore as ts
from drivers.testing import DriverProcess, free_port, wait_for
from kinematics.description import RobotDescription
from kinematics.robot_interface import JointCommand
from teleop_rt.loop import LoopConfig
from teleop_rt.loop_factory import build_loop
from teleop_rt.sources import SourceUpdate
from teleop_rt.supervisor import Mode


def f64(data: list[float], dims: list[tuple[str, int, int]]) -> bytes:
    t = ts()
    T = t.types
    Dim = T["std_msgs/msg/MultiArrayDimension"]
    layout = T["std_msgs/msg/MultiArrayLayout"](dim=[Dim(label=label, size=s, stride=st) for label, s, st in dims], data_offset=0)
    return bytes(
        t.serialize_cdr(
            T["std_msgs/msg/Float64MultiArray"](layout=layout, data=np.array(data, dtype=np.float64)), "std_msgs/msg/Float64MultiArray"
        )
    )


class Foreign:
    """A plain zenoh peer connected to the driver: joint states by name, status queries, puts."""

    def __init__(self, port: int) -> None:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        self.s = zenoh.open(conf)
        self.t = ts()
        self.log: list[tuple[int, tuple[float, ...], tuple[float, ...]]] = []  # (stamp ns, positions, velocities)
        self.names: list[str] = []

        def on_state(sample: zenoh.Sample) -> None:
            m = self.t.deserialize_cdr(sample.payload.to_bytes(), "sensor_msgs/msg/JointState")
            self.names = list(m.name)
            self.log.append((int(m.header.stamp.sec) * 10**9 + int(m.header.stamp.nanosec), tuple(m.position), tuple(m.velocity)))

        self.sub = self.s.declare_subscriber("robot/joint_states", on_state)
        wait_for(lambda: len(self.log) > 2, what="joint states")

    def q(self, joint: str) -> float:
        return float(self.log[-1][1][self.names.index(joint)])

    def status(self, key: str = "robot/drivers/sim/status") -> list[tuple[str, dict[str, Any]]]:
        return [(str(r.ok.key_expr), json.loads(r.ok.payload.to_bytes())) for r in self.s.get(key, timeout=5.0) if r.ok is not None]

    def sim_status(self) -> dict[str, Any]:
        replies = self.status()
        assert replies, "no status reply"
        return replies[0][1]

    def close(self) -> None:
        self.s.close()


def start_driver(*extra: str) -> tuple[DriverProcess, int]:
    port = free_port()
    proc = DriverProcess(["sim", "--listen", f"tcp/127.0.0.1:{port}", "--cameras", "none", *extra])
    proc.start()
    return proc, port


@pytest.fixture(scope="module")
def braking() -> Iterator[int]:
    proc, port = start_driver()
    try:
        yield port
    finally:
        proc.kill()


@pytest.fixture()
def foreign(braking: int) -> Iterator[Foreign]:
    f = Foreign(braking)
    try:
        yield f
    finally:
        f.close()


def test_two_values_to_the_torso_are_refused_not_read_as_position_and_velocity(foreign: Foreign) -> None:
    before = foreign.sim_status()
    q0 = foreign.q("torso_yaw")
    pub = foreign.s.declare_publisher("robot/torso_controller/commands")
    pub.put(f64([q0 + 0.3, 0.5], [("torso", 2, 2)]))  # no 'interface' layout: two values for one joint is wrong
    pub.put(f64([q0 + 0.3, 0.5], [("interface", 3, 2)]))  # a layout that does not add up
    wait_for(lambda: foreign.sim_status()["rejected_malformed"] >= before["rejected_malformed"] + 2, what="both rejections")
    after = foreign.sim_status()
    assert after["applied"] == before["applied"]
    assert "interface" in after["last_reject"]
    # The explicit layout is accepted: positions then velocities.
    pub.put(f64([q0, 0.0], [("interface", 2, 2), ("torso", 1, 1)]))
    wait_for(lambda: foreign.sim_status()["applied"] == before["applied"] + 1, what="the explicit layout applied")


def test_a_put_on_a_wildcard_key_moves_nothing(foreign: Foreign) -> None:
    time.sleep(0.2)  # earlier commands have braked
    before = foreign.sim_status()
    torso, ear = foreign.q("torso_yaw"), foreign.q("left_ear")
    foreign.s.put("robot/**", f64([0.4], [("x", 1, 1)]))  # one value: a torso command, if it were taken as one
    foreign.s.put("robot/**", f64([0.4, 0.4], [("x", 2, 2)]))  # two: an ears command
    wait_for(lambda: foreign.sim_status()["rejected_key"] >= before["rejected_key"] + 2, what="the wildcard puts refused")
    after = foreign.sim_status()
    assert after["applied"] == before["applied"]
    time.sleep(0.3)
    assert abs(foreign.q("torso_yaw") - torso) < 0.01 and abs(foreign.q("left_ear") - ear) < 0.01


def test_joint_states_never_repeat_and_stamps_strictly_increase(foreign: Foreign) -> None:
    pub = foreign.s.declare_publisher("robot/neck_controller/commands")
    start = len(foreign.log)
    for k in range(100):  # commands interleaved with the periodic states: both publishing paths
        pub.put(f64([0.2 * np.sin(k / 10), 0.0, 0.0], [("neck", 3, 3)]))
        time.sleep(0.005)
    time.sleep(0.2)
    log = foreign.log[start:]
    assert len(log) > 50
    stamps = np.array([s for s, _, _ in log], dtype=np.int64)
    assert np.all(np.diff(stamps) > 0), f"{int(np.sum(np.diff(stamps) <= 0))} of {len(stamps)} stamps did not increase"
    repeats = sum(1 for a, b in zip(log, log[1:]) if a == b)
    assert repeats == 0


def test_a_wildcard_status_query_says_which_driver_answered(foreign: Foreign) -> None:
    replies = foreign.status("robot/drivers/*/status")
    assert replies, "no reply"
    assert [k for k, _ in replies] == ["robot/drivers/sim/status"]
    assert replies[0][1]["name"] == "sim"


def test_plain_ros2_control_at_10_hz_brakes_under_the_default_watchdog(foreign: Foreign) -> None:
    """The documented default: plain commands brake after 50 ms too (teleoperation wants a fresh stream)."""
    before = foreign.sim_status()["watchdog_trips"]
    pub = foreign.s.declare_publisher("robot/ears_controller/commands")
    for _ in range(10):
        pub.put(f64([0.1, 0.1], [("ears", 2, 2)]))
        time.sleep(0.1)
    assert foreign.sim_status()["watchdog_trips"] > before


def test_hold_last_latches_plain_commands_and_the_runtime_still_brakes(description: RobotDescription) -> None:
    proc, port = start_driver("--watchdog", "hold-last", "--hold-last-ms", "30000")
    f = Foreign(port)
    backend = ZenohBackend(description, ZenohBackendConfig(connect=(f"tcp/127.0.0.1:{port}",), velocity_feedforward=True))
    try:
        assert f.sim_status()["watchdog"] == "hold-last"
        # A 10 Hz publisher, as a stock forward_command_controller user would: no stop-and-go.
        before = f.sim_status()["watchdog_trips"]
        pub = f.s.declare_publisher("robot/ears_controller/commands")
        for _ in range(20):
            pub.put(f64([0.2, 0.2], [("ears", 2, 2)]))
            time.sleep(0.1)
        assert f.sim_status()["watchdog_trips"] == before
        # A one-shot command goes all the way (under the brake it stopped at 0.606 of 0.9 rad).
        f.s.declare_publisher("robot/torso_controller/commands").put(f64([0.9], [("torso", 1, 1)]))
        wait_for(lambda: abs(f.q("torso_yaw") - 0.9) < 0.02, timeout_s=60.0, what="the torso at 0.9 rad")
        # The runtime's commands (with the attachment) keep the watchdog_s brake.
        backend.connect()
        wait_for(lambda: backend.read_state() is not None, what="the backend's state")
        before = f.sim_status()["watchdog_trips"]
        state = backend.read_state()
        assert state is not None
        backend.send_command(
            JointCommand(time.monotonic_ns(), np.array(state.position), np.zeros(description.n_joints))
        )  # once, then silence
        wait_for(lambda: f.sim_status()["watchdog_trips"] >= before + len(description.groups), what="the brake on every group")
    finally:
        backend.disconnect()
        f.close()
        proc.kill()


class Still:
    """Holds the rest pose, engaged: the loop is ACTIVE while the robot answers."""

    name = "still"

    def __init__(self, description: RobotDescription) -> None:
        from kinematics.ik import WholeBodyIK, hand_pose_of
        from kinematics.rotations import axis_angle_to_quaternion
        from kinematics.targets import BodyTargets

        ik = WholeBodyIK(description)
        left, right = hand_pose_of(ik, "left"), hand_pose_of(ik, "right")
        self.targets = lambda now: BodyTargets(
            head_orientation=axis_angle_to_quaternion([0, 0, 1], 0.0), left_hand=left, right_hand=right, stamp_ns=now
        )

    def poll(self, now_ns: int) -> SourceUpdate:
        return SourceUpdate(targets=self.targets(now_ns), sample_ns=now_ns, engage_requested=True)

    def anchor(self, hands: dict[str, Any]) -> None:
        pass


def test_a_frozen_driver_faults_the_loop_from_its_state_stream(description: RobotDescription) -> None:
    proc, port = start_driver()
    served = {"sim": tuple(description.groups)}  # as a deployment file says
    backend = ZenohBackend(
        description, ZenohBackendConfig(connect=(f"tcp/127.0.0.1:{port}",), velocity_feedforward=True, driver_groups=served)
    )
    assert proc.proc is not None
    try:
        backend.connect()
        wait_for(lambda: backend.read_state() is not None and all(h.alive for h in backend.health()), what="the sim driver")
        loop = build_loop(description, backend, Still(description), LoopConfig(rate_hz=120.0, gil_switch_interval_s=None))

        def tick_until(mode: Mode, what: str) -> None:
            wait_for(lambda: loop.tick(time.monotonic_ns()).mode is mode or time.sleep(1 / 120.0) or False, timeout_s=30.0, what=what)

        tick_until(Mode.ACTIVE, "the loop engaged")
        proc.proc.send_signal(signal.SIGSTOP)  # frozen: the process and its liveliness token stay
        try:
            tick_until(Mode.FAULT, "the fault")
            dead = {h.name: h for h in backend.health() if not h.alive}
            assert "zenoh.joint_states" in dead, dead
            assert "frozen" in dead["driver.sim"].detail, dead  # its token is still there: the state stream told, by name
        finally:
            proc.proc.send_signal(signal.SIGCONT)
        wait_for(lambda: all(h.alive for h in backend.health()), what="the driver back")
    finally:
        backend.disconnect()
        proc.kill()
