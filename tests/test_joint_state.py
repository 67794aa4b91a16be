"""drivers.joint_state.JointStateAssembler: the one joint-state merge of the runtime's backend and the video process.

Messages are real CDR (drivers.protocol); the last tests put them on real Zenoh sessions to a
ZenohBackend and to the video process's WireInputs, which must agree.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from drivers.backend import ZenohBackend, ZenohBackendConfig
from drivers.joint_state import COUNTERS, JointStateAssembler
from drivers.protocol import Keys, encode_joint_state
from drivers.testing import wait_for
from kinematics.description import RobotDescription
from kinematics.support.clock import WireClock
from teleop_rt.video_process import WireInputs

HANG_S = 60.0
S = 1_000_000_000


def _msg(description: RobotDescription, stamp_ns: int, joints: slice | list[int], offset: float = 0.0, velocity: bool = True) -> bytes:
    names = list(description.joint_names)
    idx = list(range(len(names)))[joints] if isinstance(joints, slice) else joints
    pos = np.array([0.01 * i + offset for i in idx])
    vel = np.array([0.1 * i for i in idx]) if velocity else np.zeros(0)
    return encode_joint_state(stamp_ns, [names[i] for i in idx], pos, vel)


def test_partial_messages_complete_the_state_in_canonical_order(description: RobotDescription) -> None:
    clock = WireClock()
    a = JointStateAssembler(description, clock)
    n = description.n_joints
    half = n // 2
    first = a.add(_msg(description, 10 * S, list(range(half, n))[::-1]), 1)  # the second half, in reverse order
    assert first.merged and first.state is None and a.state is None, "not every joint heard yet"
    done = a.add(_msg(description, 11 * S, slice(0, half), velocity=False), 2)  # no velocities: ROS allows empty
    assert done.merged and done.state is a.state is not None
    state = done.state
    np.testing.assert_allclose(state.position, 0.01 * np.arange(n))
    np.testing.assert_allclose(state.velocity[half:], 0.1 * np.arange(half, n))
    assert not state.velocity[:half].any()
    assert state.stamp_ns == clock.from_wire(11 * S)
    assert not state.position.flags.writeable and not state.velocity.flags.writeable
    np.testing.assert_array_equal(a.heard_ns(), [2] * half + [1] * (n - half))
    # a later partial message moves only its joints; the state handed out before is untouched
    later = a.add(_msg(description, 12 * S, [0], offset=1.0), 3)
    assert later.state is not None and later.state.position[0] == pytest.approx(1.0)
    np.testing.assert_allclose(later.state.position[1:], state.position[1:])
    assert state.position[0] == 0.0
    assert a.counters == {"states": 3, "bad_states": 0, "stale_states": 0, "unknown_joints": 0, "clock_steps": 0}


def _bad_messages(description: RobotDescription) -> list[bytes]:
    names = list(description.joint_names)
    return [
        b"",
        b"\x00\x01\x00\x00garbage",
        _msg(description, 20 * S, slice(None))[:-5],  # truncated
        encode_joint_state(20 * S, names, np.zeros(len(names) - 1), np.zeros(0)),  # a position missing
        encode_joint_state(20 * S, names[:2], np.zeros(2), np.zeros(3)),  # velocities do not match
        encode_joint_state(20 * S, [names[0], names[0]], np.zeros(2), np.zeros(2)),  # a duplicate name
        encode_joint_state(20 * S, names[:2], np.array([math.nan, 0.0]), np.zeros(2)),
        encode_joint_state(20 * S, names[:2], np.zeros(2), np.array([0.0, math.inf])),
    ]


def test_bad_messages_are_counted_and_change_nothing(description: RobotDescription) -> None:
    a = JointStateAssembler(description, WireClock())
    good = a.add(_msg(description, 10 * S, slice(None)), 5).state
    assert good is not None
    bad = _bad_messages(description)
    for raw in bad:
        assert a.add(raw, 6) == (False, None)
        assert a.state is good
    np.testing.assert_array_equal(a.heard_ns(), 5)
    assert a.counters["bad_states"] == len(bad) and a.counters["states"] == 1


def test_reordered_and_duplicated_messages_never_move_a_joint_back(description: RobotDescription) -> None:
    a = JointStateAssembler(description, WireClock())
    n = description.n_joints
    a.add(_msg(description, 10 * S, slice(None)), 1)
    newest = a.add(_msg(description, 10 * S + 5_000_000, [0, 1], offset=0.5), 2).state
    assert newest is not None
    for stamp, joints in ((10 * S + 5_000_000, [0, 1]), (10 * S + 1_000_000, [1]), (10 * S + 1_000_000, [1, 2])):
        assert a.add(_msg(description, stamp, joints, offset=-0.5), 3) == (False, None)  # a duplicate, then older ones
    assert a.state is newest and a.counters["stale_states"] == 3
    # joints that only the old message names were not touched either (one message is merged whole or not at all)
    np.testing.assert_allclose(a.state.position[2:], 0.01 * np.arange(2, n))
    # other joints at an older stamp are fine: each joint keeps its own newest stamp (several drivers, several clocks)
    assert a.add(_msg(description, 10 * S + 1_000_000, [3], offset=0.25), 4).merged


def test_a_publisher_clock_going_back_by_more_than_the_step_is_merged_not_locked_out(description: RobotDescription) -> None:
    a = JointStateAssembler(description, WireClock(), clock_step_s=1.0)
    a.add(_msg(description, 100 * S, slice(None)), 1)
    back = a.add(_msg(description, 50 * S, slice(None), offset=0.3), 2)  # a restarted driver on a clock behind
    assert back.merged and back.state is not None and back.state.position[0] == pytest.approx(0.3)
    assert a.counters["clock_steps"] == 1 and a.counters["stale_states"] == 0
    assert a.add(_msg(description, 50 * S + 1, slice(None)), 3).merged  # and it goes on from there


def test_unknown_joints_are_counted_and_the_known_ones_merged(description: RobotDescription) -> None:
    a = JointStateAssembler(description, WireClock())
    names = [*description.joint_names, "gripper_finger"]
    merge = a.add(encode_joint_state(10 * S, names, np.ones(len(names)), np.zeros(len(names))), 1)
    assert merge.state is not None and np.all(merge.state.position == 1.0)
    only_unknown = a.add(encode_joint_state(11 * S, ["gripper_finger"], np.ones(1), np.zeros(1)), 2)
    assert only_unknown.merged and a.counters["unknown_joints"] == 2


@pytest.mark.parametrize("step", [0, -1.0, math.inf, math.nan, True, "1"])
def test_a_bad_clock_step_is_refused(description: RobotDescription, step: Any) -> None:
    with pytest.raises(ValueError):
        JointStateAssembler(description, WireClock(), clock_step_s=step)


def test_the_backend_and_the_video_process_inputs_merge_the_wire_alike(description: RobotDescription, pair: tuple[Any, Any]) -> None:
    """Partial, bad and reordered messages on a real Zenoh key: both consumers end with the same state and counts."""
    publisher_session, consumer_session = pair
    keys = Keys("robot")
    backend = ZenohBackend(description, ZenohBackendConfig(drivers=(), images=False), session=consumer_session)
    inputs = WireInputs(description, "head", WireClock(), keys)
    subs: list[Any] = []
    backend.connect()
    try:
        subs = inputs.declare(consumer_session)
        pub = publisher_session.declare_publisher(keys.joint_states)
        n = description.n_joints
        half = n // 2
        t0 = 1_700_000_000 * S
        # the route is up once a message gets through: send the first half (a newer stamp each time) until both heard it
        tries = iter(range(10**6))
        wait_for(
            lambda: (
                pub.put(_msg(description, t0 + next(tries), slice(0, half))) or (backend.counters["states"] and inputs.counters["states"])
            ),
            HANG_S,
            "the first partial state at both",
        )
        assert backend.read_state() is None and inputs.read_state() is None
        sequence = [
            _msg(description, t0 + 2 * S // 1000, slice(half, n), offset=0.2),  # completes the state
            *_bad_messages(description),
            _msg(description, t0 + 1 * S // 1000, slice(half, n), offset=-9.0),  # reordered: older than the last
            _msg(description, t0 + 3 * S // 1000, [0], offset=0.7),  # the last word
        ]
        for raw in sequence:
            pub.put(raw)

        def settled(counters: dict[str, int]) -> bool:
            return counters["bad_states"] == 8 and counters["stale_states"] == 1 and counters["states"] >= 3

        wait_for(
            lambda: settled(backend.counters) and settled(inputs.counters),
            HANG_S,
            "every message at both",
            lambda: (backend.counters, inputs.counters),
        )
        for state in (backend.read_state(), inputs.read_state()):
            assert state is not None
            assert state.position[0] == pytest.approx(0.7)
            np.testing.assert_allclose(state.position[half:], 0.01 * np.arange(half, n) + 0.2)
        for name in COUNTERS:
            if name != "states":  # the first partial message was sent until both had it: the counts of it differ
                assert backend.counters[name] == inputs.counters[name], name
        pub.undeclare()
    finally:
        for sub in subs:
            sub.undeclare()
        backend.disconnect()
