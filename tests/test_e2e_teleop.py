"""End to end: a real WebSocket client -> operator link -> retargeting -> 120 Hz loop -> MuJoCo stand-in.

Everything runs for real, in threads of this process: the stand-in steps in
real time, the link serves on a loopback port. Waits poll for a condition
with a generous deadline; nothing asserts on timing.
"""

from __future__ import annotations

import json
import math
import secrets
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest
from websockets.sync.client import connect

from drivers.testing import wait_for
from kinematics.fk import ForwardKinematics
from kinematics.rotations import axis_angle_to_quaternion
from teleop_rt.demo.operator_client import OperatorClient, OperatorClientConfig
from teleop_rt.demo.trace import OperatorState, OperatorTrace, v1_sample
from teleop_rt.loop import LoopConfig
from teleop_rt.operator.sample import BLEND_SHAPES
from teleop_rt.operator.server import OperatorLinkConfig
from teleop_rt.runtime import Runtime, RuntimeConfig
from teleop_rt.supervisor import Mode

HEAD = np.array([0.0, 0.0, 1.6])
RIGHT = HEAD + [0.32, -0.22, -0.33]
LEFT = HEAD + [0.30, 0.22, -0.33]
IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])


def still(head_q=IDENTITY, right=RIGHT, left=LEFT, face=None, grip=(0.0, 0.0)) -> OperatorState:
    return OperatorState(
        head_position=HEAD,
        head_orientation=np.asarray(head_q, float),
        left_position=np.asarray(left, float),
        left_orientation=IDENTITY,
        right_position=np.asarray(right, float),
        right_orientation=IDENTITY,
        face={name: 0.0 for name in BLEND_SHAPES} | (face or {}),
        gaze=np.asarray(head_q, float),
        mood="calm",
        grip=grip,
    )


class Operator:
    """A scripted operator: whatever ``state`` is now gets sent at 60 Hz."""

    def __init__(self, runtime: Runtime, token: str, protocol: str = "v1") -> None:
        self.state = still()
        self.paused = False
        self.client = OperatorClient(
            OperatorClientConfig(url=f"ws://127.0.0.1:{runtime.link.port}", protocol=protocol, token=token, rate_hz=60.0),  # type: ignore[arg-type]
            trace=OperatorTrace(),
            hook=self._hook,
        )

    def _hook(self, t: float, _: OperatorState) -> OperatorState:
        while self.paused:
            time.sleep(0.01)
        return self.state


@pytest.fixture()
def runtime_and_token() -> Iterator[tuple[Runtime, str]]:
    token = secrets.token_urlsafe(12)
    config = RuntimeConfig(link=OperatorLinkConfig(port=0, token=token, allow_legacy=True), loop=LoopConfig(realtime=False))
    with Runtime(config) as runtime:
        yield runtime, token


def measured(runtime: Runtime, joint: str) -> float:
    state = runtime.backend.read_state()
    assert state is not None
    return float(state.position[runtime.description.index(joint)])


def hand_position(runtime: Runtime, side: str) -> np.ndarray:
    state = runtime.backend.read_state()
    assert state is not None
    frame = getattr(runtime.description.frames, f"{side}_end_effector")
    return ForwardKinematics(runtime.description).frame_transform(state.position, frame)[:3, 3]


def head_yaw(runtime: Runtime) -> float:
    state = runtime.backend.read_state()
    assert state is not None
    R = ForwardKinematics(runtime.description).frame_transform(state.position, runtime.description.frames.head)[:3, :3]
    return math.atan2(R[1, 0], R[0, 0])


def settled(runtime: Runtime, seconds: float = 0.4) -> None:
    """Wait until the robot stops moving (velocity ~0) for a moment."""

    def still_now() -> bool:
        state = runtime.backend.read_state()
        return state is not None and float(np.max(np.abs(state.velocity))) < 0.01

    assert wait_for(still_now)
    time.sleep(seconds)


def test_v1_head_arms_and_face_drive_the_robot(runtime_and_token: tuple[Runtime, str]) -> None:
    runtime, token = runtime_and_token
    operator = Operator(runtime, token)
    with operator.client:
        assert wait_for(lambda: runtime.loop.last_decision is not None and runtime.loop.last_decision.mode is Mode.ACTIVE)
        settled(runtime)
        right_before = hand_position(runtime, "right")

        # Head turns left by 0.4 rad -> the robot head yaws +0.4 (REP-103: positive yaw looks left), by the neck.
        operator.state = still(head_q=axis_angle_to_quaternion([0, 0, 1], 0.4))
        assert wait_for(lambda: abs(head_yaw(runtime) - 0.4) < 0.005), (head_yaw(runtime), runtime.loop.status())
        # The torso may help in the transient; at rest the neck carries the turn.
        assert wait_for(lambda: measured(runtime, "neck_yaw") > 0.95 * 0.4), measured(runtime, "neck_yaw")
        # Hands are head-relative in the room's heading: turning the head did not move the right hand.
        settled(runtime)
        assert np.linalg.norm(hand_position(runtime, "right") - right_before) < 0.01

        # The right controller moves 10 cm forward -> the right hand moves 15 cm forward.
        operator.state = still(head_q=axis_angle_to_quaternion([0, 0, 1], 0.4), right=RIGHT + [0.10, 0, 0])
        assert wait_for(lambda: abs(hand_position(runtime, "right")[0] - (right_before[0] + 0.15)) < 0.005)
        settled(runtime)
        moved = hand_position(runtime, "right") - right_before
        assert np.allclose(moved, [0.15, 0, 0], atol=0.006), moved

        # Face: brow lowered, chin raised -> ears and eyes by the paper's formulas.
        operator.state = still(face={"BrowLowererL": 0.8, "ChinRaiserB": 0.2, "EyesClosedR": 0.5, "DimplerL": 0.4})
        expected_left_ear = math.pi / 2 * (-0.2 + 0.8)
        assert wait_for(lambda: abs(measured(runtime, "left_ear") - expected_left_ear) < 0.02)
        expression = runtime.loop.last_expression
        assert expression is not None
        assert expression.left_eye.lower_lid == pytest.approx(0.4)
        assert expression.left_eye.upper_lid == pytest.approx(-(0.2 + 0.8) / 2)
        assert expression.right_eye.scale == pytest.approx(1 - 0.9 * 0.5)
    assert operator.client.error is None
    assert runtime.link.stats().rejected == {}


def unity_frame(yaw_left_deg: float, right_forward: float) -> dict[str, object]:
    """A legacy frame written by hand in Unity axes (x right, y up, z forward, left-handed)."""
    a = math.radians(-yaw_left_deg)  # Unity: positive rotation about +y turns right
    return {
        "Head": {"position": {"x": 0.0, "y": 1.6, "z": 0.0}, "rotation": {"x": 0.0, "y": math.sin(a / 2), "z": 0.0, "w": math.cos(a / 2)}},
        "RightHand": {"position": {"x": 0.22, "y": 1.27, "z": 0.32 + right_forward}, "rotation": {"x": 0, "y": 0, "z": 0, "w": 1}},
        "LeftHand": {"position": {"x": -0.22, "y": 1.27, "z": 0.30}, "rotation": {"x": 0, "y": 0, "z": 0, "w": 1}},
        "ActionName": "curious",
        "FacialExpression": {name: 0.0 for name in BLEND_SHAPES},
    }


def test_legacy_unity_frames_land_in_robot_directions() -> None:
    """Directions, not timing: each pose is streamed until the robot has settled on it (a generous hang guard only).

    The staleness bound is raised for this test so that a loaded machine
    cannot turn a late frame into a hold (and a re-anchoring of the hands)
    in the middle of a move: holds are tested below and in test_hold_cause.py.
    """
    import threading

    from teleop_rt.teleop_source import TeleopSourceConfig

    config = RuntimeConfig(
        link=OperatorLinkConfig(port=0, token=secrets.token_urlsafe(12), allow_legacy=True),
        loop=LoopConfig(realtime=False),
        teleop=TeleopSourceConfig(legacy_stale_after_s=30.0),
    )
    with Runtime(config) as runtime, connect(f"ws://127.0.0.1:{runtime.link.port}") as ws:
        ws.send("Hello from Unity!")
        ws.send("start_transmit")
        pose = {"yaw": 0.0, "forward": 0.0}
        done = threading.Event()

        def stream() -> None:  # the app's 30 Hz, whatever pose is current
            while not done.is_set():
                ws.send(json.dumps(unity_frame(pose["yaw"], pose["forward"])))
                time.sleep(1 / 30)

        sender = threading.Thread(target=stream, daemon=True)
        sender.start()

        def settled_on(condition: Callable[[], bool]) -> bool:
            state = runtime.backend.read_state()
            return state is not None and float(np.max(np.abs(state.velocity))) < 1e-3 and condition()

        try:
            assert wait_for(lambda: runtime.loop.last_decision is not None and runtime.loop.last_decision.mode is Mode.ACTIVE, 120)
            assert wait_for(lambda: settled_on(lambda: True), 120)
            before = hand_position(runtime, "right")
            pose["yaw"] = 30.0  # the operator looks 30 deg to the left
            assert wait_for(lambda: settled_on(lambda: abs(head_yaw(runtime) - math.radians(30)) < 0.005), 120), head_yaw(runtime)
            pose["forward"] = 0.10  # right controller 10 cm further forward (Unity +z): 15 cm for the robot, along its x
            assert wait_for(
                lambda: settled_on(lambda: np.allclose(hand_position(runtime, "right") - before, [0.15, 0.0, 0.0], atol=0.01)), 120
            ), hand_position(runtime, "right") - before
            assert runtime.loop.supervisor.holds == 0 and runtime.loop.counters.engagements == 1  # one engagement: no re-anchoring
        finally:
            done.set()
            sender.join(5)
        sample = runtime.link.latest()
        assert sample is not None and sample.protocol == "legacy" and sample.mood == "curious"


def test_stale_input_brakes_and_resumes_only_after_re_engagement(runtime_and_token: tuple[Runtime, str]) -> None:
    runtime, token = runtime_and_token
    operator = Operator(runtime, token)
    with operator.client:
        assert wait_for(lambda: runtime.loop.last_decision is not None and runtime.loop.last_decision.mode is Mode.ACTIVE)
        # Get the neck moving fast, then go silent mid-motion.
        operator.state = still(head_q=axis_angle_to_quaternion([0, 0, 1], 1.2))
        assert wait_for(lambda: measured(runtime, "neck_yaw") > 0.3)
        operator.paused = True
        assert wait_for(lambda: runtime.loop.last_decision is not None and runtime.loop.last_decision.mode is Mode.HOLD)
        # The smoother brakes to rest and holds (how fast, in ticks, is tests/test_loop_lockstep.py's job).
        assert wait_for(lambda: runtime.loop.last_command is not None and float(np.max(np.abs(runtime.loop.last_command.velocity))) < 1e-6)
        assert runtime.loop.supervisor.holds == 1
        stopped_at = measured(runtime, "neck_yaw")
        assert stopped_at < 1.1  # it did not carry on to the target
        # Input resumes without a re-centre: a v1 operator must re-engage explicitly.
        operator.paused = False
        time.sleep(1.0)
        assert runtime.loop.last_decision.mode is Mode.HOLD
        assert abs(measured(runtime, "neck_yaw") - stopped_at) < 0.01
    # A new session re-centres on its first samples, which re-engages.
    operator2 = Operator(runtime, token)
    operator2.state = still(head_q=axis_angle_to_quaternion([0, 0, 1], 0.5))
    with operator2.client:
        assert wait_for(lambda: runtime.loop.last_decision is not None and runtime.loop.last_decision.mode is Mode.ACTIVE)
        assert runtime.loop.counters.engagements == 2
        # Re-centred on the current head: the neck heads back to neutral, with no jump of the hands.
        assert wait_for(lambda: abs(measured(runtime, "neck_yaw")) < 0.02), (measured(runtime, "neck_yaw"), runtime.loop.status())


def test_clutch_repositions_hands_without_moving_the_arm(runtime_and_token: tuple[Runtime, str]) -> None:
    runtime, token = runtime_and_token
    operator = Operator(runtime, token)
    with operator.client:
        assert wait_for(lambda: runtime.loop.last_decision is not None and runtime.loop.last_decision.mode is Mode.ACTIVE)
        settled(runtime)
        start = hand_position(runtime, "right")
        operator.state = still(right=RIGHT + [0.0, 0.0, 0.15], grip=(0.0, 1.0))  # clutch held: hand moves up
        time.sleep(1.0)
        assert np.linalg.norm(hand_position(runtime, "right") - start) < 0.005
        operator.state = still(right=RIGHT + [0.0, 0.0, 0.15])  # released where it is: no jump
        time.sleep(1.0)
        assert np.linalg.norm(hand_position(runtime, "right") - start) < 0.005
        operator.state = still(right=RIGHT + [0.0, 0.0, 0.05])  # and relative motion again: 10 cm down
        assert wait_for(lambda: abs(hand_position(runtime, "right")[2] - (start[2] - 0.15)) < 0.005)


def test_bad_messages_are_rejected_counted_and_change_nothing(runtime_and_token: tuple[Runtime, str]) -> None:
    runtime, token = runtime_and_token
    url = f"ws://127.0.0.1:{runtime.link.port}"
    state = still(head_q=axis_angle_to_quaternion([0, 0, 1], 0.3))
    with connect(url, close_timeout=1) as ws:  # it never reads the video it is sent: do not wait on a graceful close
        ws.send(json.dumps({"type": "hello", "version": 1, "token": token}))
        seq = 0

        def good(recentre: bool = False) -> None:
            nonlocal seq
            ws.send(json.dumps(v1_sample(state, seq=seq, sent_ns=time.time_ns(), recentre=recentre)))
            seq += 1

        end = time.monotonic() + 2.0
        guard = time.monotonic() + 120.0  # a hang guard: on a loaded machine engaging can take longer than 2 s
        while time.monotonic() < end or runtime.loop.last_decision is None or runtime.loop.last_decision.mode is not Mode.ACTIVE:
            assert time.monotonic() < guard, runtime.loop.status()
            good(recentre=seq < 3)
            time.sleep(1 / 60)
        assert runtime.loop.last_decision.mode is Mode.ACTIVE
        command_before = runtime.loop.last_command
        assert command_before is not None
        last_good = seq - 1
        wait_for(
            lambda: (s := runtime.link.latest()) is not None and s.seq == last_good, 120.0, "the last good sample"
        )  # none still in flight
        sample_before = runtime.link.latest()
        bad_messages = [
            "{not json",
            json.dumps(v1_sample(state, seq=seq, sent_ns=1)).replace('"w": 1.0', '"w": NaN', 1),
            json.dumps(
                {
                    **v1_sample(state, seq=seq + 1, sent_ns=1),
                    "head": {"position": {"x": 1e9, "y": 0, "z": 0}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}, "tracked": True},
                }
            ),
            json.dumps({**v1_sample(state, seq=seq + 2, sent_ns=1), "mood": "furious"}),
            json.dumps({**v1_sample(state, seq=seq + 3, sent_ns=1), "head": "up"}),
        ]
        rejected_before = sum(runtime.link.stats().rejected.values())
        for message in bad_messages:
            ws.send(message)
        # The link reports the rejections once it has read them (a count, not a guess of how long that takes).
        wait_for(lambda: sum(runtime.link.stats().rejected.values()) >= rejected_before + len(bad_messages) - 1, 120)
        assert runtime.link.latest() is sample_before
        rejected = runtime.link.stats().rejected
        assert sum(rejected.values()) - rejected_before >= len(bad_messages) - 1, rejected
        # The robot keeps its last good command (the link went quiet only briefly).
        command_after = runtime.loop.last_command
        assert command_after is not None
        assert np.allclose(command_after.position, command_before.position, atol=0.01)
        good()  # and the same connection keeps working
        assert wait_for(lambda: runtime.link.latest() is not sample_before, 120)


def test_status_messages_reach_the_headset(runtime_and_token: tuple[Runtime, str]) -> None:
    runtime, token = runtime_and_token
    operator = Operator(runtime, token)
    with operator.client:
        assert wait_for(lambda: len(operator.client.statuses()) >= 3)
    status = operator.client.statuses()[-1]
    for key in ("mode", "rate_hz", "overruns", "source", "faults", "latency", "last_sample"):
        assert key in status, status


def test_status_carries_the_latency_of_the_link_and_the_sample_stamps(runtime_and_token: tuple[Runtime, str]) -> None:
    """The headset reads its own latency from status: per-hop windows, and the stamps of a sample it sent."""
    runtime, token = runtime_and_token
    client = OperatorClient(OperatorClientConfig(url=f"ws://127.0.0.1:{runtime.link.port}", token=token, rate_hz=60.0, log_limit=10_000))
    with client:
        assert wait_for(lambda: any(s.get("last_sample") for s in client.statuses()) and runtime.loop.supervisor.mode is Mode.ACTIVE)
        assert wait_for(lambda: any((s.get("latency") or {}).get("arrival_to_command", {}).get("n", 0) > 10 for s in client.statuses()))
    status = client.statuses()[-1]
    hops = status["latency"]
    for hop in ("link_to_tick", "tick_to_command", "arrival_to_command"):
        h = hops[hop]
        assert 0.0 <= h["median_ms"] <= h["p99_ms"] <= h["max_ms"], (hop, h)
    # the in-process stand-in applies commands directly: no acknowledged command -> state hop
    assert "command_to_state" not in hops
    last = status["last_sample"]
    sent = dict(client.sends)
    assert last["sent_ns"] == sent[last["seq"]]  # the sample the headset sent, by its own stamp
    # one machine, one realtime clock: sent <= received <= used <= commanded
    assert last["sent_ns"] <= last["received_ns"] <= last["used_ns"] <= last["commanded_ns"]
