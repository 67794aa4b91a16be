"""The stand-in's reading on demand: a command's acknowledging state is a new reading taken after it.

`SimBackend.advance_to_now` steps the real-time physics to the present (what the sim driver's device does after a
command), never ahead of the wall clock, and only while the physics thread runs: a stopped simulation gives no new
readings, so a driver on it looks frozen. Real MuJoCo, no timing thresholds.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")

import time  # noqa: E402
from collections.abc import Iterator  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from drivers.sim_driver import SimJointDevice  # noqa: E402
from drivers.testing import wait_for  # noqa: E402
from kinematics.description import RobotDescription, load_description  # noqa: E402
from kinematics.robot_interface import JointCommand  # noqa: E402
from sim_backend import SimBackend, SimConfig  # noqa: E402
from sim_backend.backend import MIN_STEP_NS  # noqa: E402


@pytest.fixture(scope="module")
def description() -> RobotDescription:
    return load_description()


@pytest.fixture
def sim(description: RobotDescription) -> Iterator[SimBackend]:
    backend = SimBackend(description, SimConfig(realtime=True, stream_cameras=()))
    backend.connect()
    try:
        yield backend
    finally:
        backend.disconnect()


def test_a_reading_on_demand_is_new_and_never_ahead_of_the_wall_clock(sim: SimBackend) -> None:
    wait_for(lambda: sim.sim_time_s > 0.05, 30.0, "the physics thread to step")
    for _ in range(20):
        before = sim.read_state()
        assert before is not None
        state = sim.advance_to_now()
        after_ns = time.monotonic_ns()
        assert state is not None and state is sim.read_state()
        assert state.stamp_ns > before.stamp_ns  # a new reading, never the last one again
        assert state.stamp_ns <= after_ns + MIN_STEP_NS  # the sim steps toward the present, never beyond
        assert np.all(np.isfinite(state.position))
    assert all(h.alive for h in sim.health()), sim.health()


def test_a_command_moves_the_joint_from_the_reading_on_demand_on(description: RobotDescription, sim: SimBackend) -> None:
    i = description.index("neck_yaw")
    state = sim.read_state()
    assert state is not None
    q = np.array(state.position)
    q[i] += 0.2
    sim.send_command(JointCommand(stamp_ns=time.monotonic_ns(), position=q, velocity=np.zeros_like(q)))
    wait_for(lambda: sim.advance_to_now() is not None and abs(sim.read_state().position[i] - q[i]) < 1e-2, 30.0, "the neck to get there")  # type: ignore[union-attr]  # read_state is set while connected


def test_a_stopped_simulation_gives_no_reading_on_demand(description: RobotDescription) -> None:
    backend = SimBackend(description, SimConfig(realtime=True, stream_cameras=()))
    assert backend.advance_to_now() is None  # not connected
    backend.connect()
    try:
        device = SimJointDevice(backend)
        group = next(iter(description.groups))
        idx = description.group_indices(group)
        wait_for(lambda: backend.sim_time_s > 0.02, 30.0, "the physics thread to step")
        before = backend.read_state()
        device.command(group, np.array(description.rest)[idx], np.zeros(idx.size))
        fresh = device.read()
        assert fresh is not None and before is not None and fresh.stamp_ns > before.stamp_ns  # a command: a new reading at once
        backend._stop.set()  # the physics thread ends as a failed one would: the sim no longer advances
        wait_for(lambda: not any(t.name == "sim-physics" and t.is_alive() for t in backend._threads), 30.0, "the physics thread to end")
        last = backend.read_state()
        assert last is not None
        assert backend.advance_to_now() is None
        device.command(group, np.array(description.rest)[idx], np.zeros(idx.size))
        again = device.read()
        assert again is not None and again.stamp_ns == last.stamp_ns  # no new reading: the driver publishes nothing new
        assert not backend.health()[0].alive
    finally:
        backend.disconnect()
    assert backend.advance_to_now() is None


def test_readings_on_demand_back_to_back_keep_the_joint_moving_within_its_limits(description: RobotDescription, sim: SimBackend) -> None:
    # Readings far more often than a physics step (each one a short step of its own): the joint still gets to the
    # target, never faster than its limit. (A reading that held the servo reference over its short step instead of
    # stepping the follower, tried as a cheaper reading on demand, reached 1.0005-1.004 x the limit here.)
    i = description.index("neck_yaw")
    wait_for(lambda: sim.sim_time_s > 0.05, 30.0, "the physics thread to step")
    state = sim.read_state()
    assert state is not None
    q = np.array(state.position)
    q[i] = min(q[i] + 0.5, description.upper[i] - 0.05)
    sim.send_command(JointCommand(stamp_ns=time.monotonic_ns(), position=q, velocity=np.zeros_like(q)))
    speeds: list[float] = []

    def reached() -> bool:
        reading = sim.advance_to_now()
        if reading is None:
            return False
        speeds.append(abs(float(reading.velocity[i])))
        return abs(float(reading.position[i]) - q[i]) < 1e-2

    deadline = time.monotonic() + 60.0  # a hang guard only; back to back, no sleep between readings
    while not reached():
        assert time.monotonic() < deadline, "the neck did not get there under back-to-back readings on demand"
    assert len(speeds) > 10
    assert max(speeds) <= description.velocity[i], (max(speeds), description.velocity[i])


def _lockstep(description: RobotDescription) -> SimBackend:
    backend = SimBackend(description, SimConfig(realtime=False))
    backend.connect()
    return backend


def test_a_ticks_group_messages_are_one_command_to_the_follower(description: RobotDescription) -> None:
    # A tick's groups arrive one by one with one effective time (the sim driver merges each into the whole vector);
    # the follower gets what they add up to, exactly as one command with the final vector, and counts one command.
    rest = np.array(description.rest)
    zeros = np.zeros_like(rest)
    split, whole = _lockstep(description), _lockstep(description)
    try:
        t = split.read_state().stamp_ns  # type: ignore[union-attr]  # connected: there is a state
        target = rest.copy()
        for n, group in enumerate(description.groups):
            idx = description.group_indices(group)
            target[idx] = np.clip(rest[idx] + 0.1 * (n + 1), description.lower[idx], description.upper[idx])
            split.send_command(JointCommand(stamp_ns=t, position=target.copy(), velocity=zeros, effective_ns=t + 8_000_000))
        whole.send_command(JointCommand(stamp_ns=t, position=target.copy(), velocity=zeros, effective_ns=t + 8_000_000))
        for _ in range(50):
            a, b = split.step(0.004), whole.step(0.004)
            np.testing.assert_array_equal(a.position, b.position)
        assert split.command_counters().accepted == whole.command_counters().accepted == 1
        # An older tick's messages, all of them stale: each counted, none moves anything.
        before = split.last_command
        for _ in description.groups:
            split.send_command(JointCommand(stamp_ns=t, position=rest.copy(), velocity=zeros, effective_ns=t + 4_000_000))
        assert split.command_counters().stale == len(description.groups)
        assert split.last_command is before
    finally:
        split.disconnect()
        whole.disconnect()


def test_a_brake_right_after_a_command_wins_and_a_held_joint_stays_held(description: RobotDescription) -> None:
    i, j = description.index("neck_yaw"), description.index("neck_pitch")
    rest = np.array(description.rest)
    q = rest.copy()
    q[i] += 0.3
    q[j] = min(q[j] + 0.3, description.upper[j] - 0.01)
    sim = _lockstep(description)
    try:
        t = sim.read_state().stamp_ns  # type: ignore[union-attr]  # connected: there is a state
        sim.send_command(JointCommand(stamp_ns=t, position=q, velocity=np.zeros_like(q), effective_ns=t))
        sim.brake()  # before any physics step: the command came first, the brake overrides it
        state = sim.step(1.0)
        assert abs(state.position[i] - rest[i]) < 1e-3 and abs(state.position[j] - rest[j]) < 1e-3
        t = state.stamp_ns
        sim.send_command(JointCommand(stamp_ns=t, position=q, velocity=np.zeros_like(q), effective_ns=t))
        sim.brake_joints([i])  # only the neck's yaw held; the pitch goes on to its target
        state = sim.step(1.5)
        assert abs(state.position[i] - rest[i]) < 1e-3
        assert state.position[j] == pytest.approx(q[j], abs=2e-3)
    finally:
        sim.disconnect()
