"""The command follower: timed commands in, a reference out that never exceeds the joint limits (issue #13)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from kinematics.command_follower import CommandFollower, FollowerConfig, JointLimiter, clip_float
from kinematics.description import load_description

VMAX = np.array([1.5, 0.6])
AMAX = np.array([8.0, 1.5])
LOWER = np.array([-1.4, -1.0])
UPPER = np.array([1.4, 1.0])
MARGIN = FollowerConfig().margin
DT = 0.004  # the stand-in's physics chunk
PERIOD_NS = 8_333_333


def follower(**cfg: float) -> CommandFollower:
    f = CommandFollower(LOWER, UPPER, VMAX, AMAX, FollowerConfig(**cfg))
    f.reset(np.zeros(2))
    return f


def run(f: CommandFollower, t0_ns: int, seconds: float) -> tuple[np.ndarray, np.ndarray]:
    """Step the follower every DT for ``seconds``: positions and velocities per step."""
    ps, vs = [], []
    for k in range(1, int(round(seconds / DT)) + 1):
        p, v = f.step(t0_ns + int(k * DT * 1e9), DT)
        ps.append(p)
        vs.append(v)
    return np.array(ps), np.array(vs)


def assert_within_limits(ps: np.ndarray, vs: np.ndarray) -> None:
    assert np.all(np.abs(vs) <= VMAX * MARGIN + 1e-9)
    assert np.all(np.abs(np.diff(ps, axis=0)) / DT <= VMAX * MARGIN + 1e-9)  # the positions too, not only the reported velocity
    assert np.all(np.abs(np.diff(vs, axis=0)) / DT <= AMAX * MARGIN + 1e-6)
    assert np.all(ps >= LOWER - 1e-12) and np.all(ps <= UPPER + 1e-12)


def simulate(
    f: CommandFollower, commands: list[tuple[int, np.ndarray, np.ndarray, int]], seconds: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step the follower every DT (the driver's clock from 0); each (arrival, position, velocity, effective) is
    submitted at the first step at or after its arrival. Returns step times [s], positions, velocities."""
    pending = sorted(commands, key=lambda c: c[0])
    ts, ps, vs = [], [], []
    for k in range(1, int(round(seconds / DT)) + 1):
        now = int(k * DT * 1e9)
        while pending and pending[0][0] <= now:
            arrival, pos, vel, eff = pending.pop(0)
            f.submit(pos, vel, eff, arrival)
        p, v = f.step(now, DT)
        ts.append(now * 1e-9)
        ps.append(p)
        vs.append(v)
    return np.array(ts), np.array(ps), np.array(vs)


def test_a_smooth_stream_inside_the_limits_passes_through_unlimited() -> None:
    f = follower()
    w = 2 * np.pi * 0.3  # 0.3 (1 - cos): starts at rest, 0.57 rad/s and 1.07 rad/s^2 at most, inside both joints' limits
    commands = []
    for k in range(int(3.0e9 / PERIOD_NS)):
        eff = k * PERIOD_NS
        te = eff * 1e-9
        commands.append(
            (eff + 300_000, 0.3 * (1 - np.cos(w * te)) * np.ones(2), 0.3 * w * np.sin(w * te) * np.ones(2), eff)
        )  # 0.3 ms in transit
    ts, ps, vs = simulate(f, commands, 3.0)
    assert_within_limits(ps, vs)
    expected = 0.3 * (1 - np.cos(w * (ts - 0.0003)))  # the least-delayed command takes effect on arrival
    assert np.max(np.abs(ps - expected[:, None])) < 1e-4  # extrapolated between commands by their velocity
    assert f.counters.stale == 0 and f.counters.late == 0
    # Inside the limits, the stream needs no limiting, but for the first 40 ms: until two commands have come, the
    # extrapolation has no acceleration and the stream's 1.07 rad/s^2 at its start is caught up with at the limit.
    assert f.counters.limited_steps <= 10


def test_a_step_is_followed_at_the_limits_without_overshoot() -> None:
    f = follower()
    target = np.array([1.2, 0.9])  # 1.2 rad at 1.5 rad/s and 0.9 rad at 0.6 rad/s: far beyond one tick
    f.submit(target, np.zeros(2), 0, 0)
    ps, vs = run(f, 0, 4.0)
    assert_within_limits(ps, vs)
    assert np.max(np.abs(vs[:, 0])) == pytest.approx(VMAX[0] * MARGIN, rel=1e-6)  # it cruises at the limit ...
    assert np.all(ps <= target + AMAX * DT**2)  # ... and brakes in time: no overshoot beyond one step's acceleration
    np.testing.assert_allclose(ps[-1], target, atol=1e-6)
    assert f.counters.limited_steps > 0


def test_bunched_late_commands_never_raise_the_speed() -> None:
    """A sender that stalls for 100 ms now and then and delivers its backlog at once, each command a full tick of motion."""
    f = follower()
    vel = VMAX * 0.95
    commands = []
    for k in range(120):
        eff = k * PERIOD_NS
        stall_end = (k // 12 + 1) * 12 * PERIOD_NS  # every 12th tick, the 12 before it arrive together
        commands.append((stall_end if k % 24 < 12 else eff, np.clip(vel * eff * 1e-9, LOWER, UPPER), vel, eff))
    _, ps, vs = simulate(f, commands, 1.2)
    assert_within_limits(ps, vs)
    assert f.counters.late > 0


def test_stale_and_duplicated_commands_are_dropped_and_counted() -> None:
    f = follower()
    assert f.submit(np.array([0.1, 0.0]), np.zeros(2), 2 * PERIOD_NS, 2 * PERIOD_NS)
    assert not f.submit(np.array([0.9, 0.9]), np.zeros(2), 1 * PERIOD_NS, 2 * PERIOD_NS + 1000)  # reordered: older
    assert f.counters.stale == 1
    assert f.reference()[0].tolist() == [0.1, 0.0]
    # The same effective time again refines the same command (drivers that merge a tick's groups).
    assert f.submit(np.array([0.1, 0.2]), np.zeros(2), 2 * PERIOD_NS, 2 * PERIOD_NS + 2000)
    assert f.reference()[0].tolist() == [0.1, 0.2] and f.counters.accepted == 1


def test_a_late_command_is_counted_and_its_age_extrapolated() -> None:
    f = follower()
    f.submit(np.zeros(2), np.zeros(2), 0, 0)  # sets the offset: effect on arrival
    f.submit(np.array([0.1, 0.1]), np.array([0.5, 0.5]), PERIOD_NS, PERIOD_NS + 20_000_000)  # 20 ms late
    assert f.counters.late == 1
    ref, _ = f.reference()
    assert ref.tolist() == [0.1, 0.1]


def test_a_restarted_sender_starts_a_new_stream() -> None:
    f = follower()
    f.submit(np.zeros(2), np.zeros(2), 10_000_000_000, 0)
    assert f.submit(np.array([0.05, 0.0]), np.zeros(2), 1_000, 1_000_000)  # 10 s older: a restart, not a reorder
    assert f.counters.stale == 0


def test_clocks_need_not_agree() -> None:
    f = follower()
    skew = 123_456_789_000_000  # the sender's clock is a day and a half ahead
    f.submit(np.array([0.2, 0.1]), np.zeros(2), skew, 0)
    ps, vs = run(f, 0, 1.5)
    assert_within_limits(ps, vs)
    np.testing.assert_allclose(ps[-1], [0.2, 0.1], atol=1e-6)


def test_brake_stops_within_the_acceleration_limit_and_holds() -> None:
    f = follower()
    f.submit(np.array([1.3, 0.9]), np.zeros(2), 0, 0)
    ps1, vs1 = run(f, 0, 0.5)  # under way
    assert np.all(np.abs(vs1[-1]) > 0.1)
    f.brake()
    ps2, vs2 = run(f, int(0.5e9), 1.0)
    ps, vs = np.concatenate([ps1, ps2]), np.concatenate([vs1, vs2])
    assert_within_limits(ps, vs)
    np.testing.assert_allclose(vs2[-1], 0.0, atol=1e-12)
    np.testing.assert_allclose(ps2[-1], ps2[-20], atol=1e-12)  # holds
    assert np.all(ps2[-1] < 1.3)  # stopped short of the target it was heading for


def test_position_limits_hold_whatever_the_reference() -> None:
    f = follower()
    f.submit(np.array([5.0, -5.0]), np.array([9.0, -9.0]), 0, 0)  # outside every limit
    ps, vs = run(f, 0, 3.0)
    assert_within_limits(ps, vs)
    np.testing.assert_allclose(ps[-1], [UPPER[0], LOWER[1]], atol=1e-6)


def test_limiter_rejects_nonsense_limits() -> None:
    from kinematics.errors import KinematicsError

    with pytest.raises(KinematicsError):
        JointLimiter(LOWER, UPPER, np.array([1.0, 0.0]), AMAX)
    with pytest.raises(KinematicsError):
        FollowerConfig(margin=1.5)


def test_the_robot_description_limits_are_usable() -> None:
    d = load_description()
    f = CommandFollower(d.lower, d.upper, d.velocity, d.acceleration)
    f.reset(d.rest)
    f.submit(d.upper.copy(), np.zeros(d.n_joints), 0, 0)
    for k in range(1, 400):
        p, v = f.step(int(k * DT * 1e9), DT)
        assert np.all(np.abs(v) <= d.velocity) and d.within_limits(p)


def test_braking_some_joints_stops_them_within_their_limits_while_the_others_go_on() -> None:
    f = follower()
    f.submit(np.array([1.3, 0.9]), np.zeros(2), 0, 0)
    ps1, vs1 = run(f, 0, 0.4)
    assert np.all(np.abs(vs1[-1]) > 0.1)
    f.brake_joints([0])
    ps2, vs2 = run(f, int(0.4e9), 2.5)
    ps, vs = np.concatenate([ps1, ps2]), np.concatenate([vs1, vs2])
    assert_within_limits(ps, vs)
    assert abs(vs2[-1, 0]) < 1e-9 and ps2[-1, 0] < 1.3  # joint 0 stopped short of its target ...
    np.testing.assert_allclose(ps2[-1, 1], 0.9, atol=1e-6)  # ... joint 1 went on to its own


def test_a_jump_between_two_commands_is_not_taken_for_a_velocity_beyond_the_limits() -> None:
    f = follower()
    f.submit(np.zeros(2), np.zeros(2), 0, 0)
    f.submit(np.array([1.0, 0.8]), np.zeros(2), PERIOD_NS, PERIOD_NS)  # 1 rad in one tick: 120 rad/s by its finite difference
    _, ps, vs = simulate(f, [], 2.0)
    assert_within_limits(ps, vs)
    np.testing.assert_allclose(ps[-1], [1.0, 0.8], atol=1e-3)  # it settles on the command, after no overshoot to speak of


def test_hostile_effective_times_change_nothing_beyond_the_limits() -> None:
    """Effective times at the int64 extremes and far in the past or future, then a normal stream: never faster than
    the limits, and the normal stream is followed again."""
    f = follower()
    commands = [(0, np.array([0.2, 0.1]), np.zeros(2), 0)]
    for k, eff in enumerate([2**63 - 1, -(2**63), 0, 10**18, -(10**15)]):
        commands.append(((k + 1) * 10_000_000, np.array([-0.3, 0.4]) * (-1) ** k, np.zeros(2), eff))
    t_normal = 200_000_000
    for k in range(120):
        eff = t_normal + k * PERIOD_NS
        commands.append((eff, np.array([0.5, -0.5]), np.zeros(2), eff))
    _, ps, vs = simulate(f, commands, 4.0)
    assert_within_limits(ps, vs)
    np.testing.assert_allclose(ps[-1], [0.5, -0.5], atol=1e-6)


def same_doubles(a: np.ndarray, b: np.ndarray) -> bool:
    """Bit for bit: equal values and equal signs (a -0.0 where the other has 0.0 is a different double)."""
    return bool(np.array_equal(a, b) and np.array_equal(np.signbit(a), np.signbit(b)))


def test_the_python_float_follower_gives_the_numpy_followers_doubles() -> None:
    """The follower on Python floats (the driver's hot path) against the numpy implementation it replaced
    (tests/reference_command_follower_numpy.py, main 988170b), on random streams of the robot's 20 joints: bunched,
    late, duplicated, reordered, refined and far-off commands, positions beyond the limits, braking, braking some
    joints, holds at a measured position, steps of every length: the same doubles and counters at every step."""
    from tests.reference_command_follower_numpy import CommandFollower as NumpyFollower

    d = load_description()
    n = d.n_joints
    rng = np.random.default_rng(13)
    for stream in range(6):
        config = FollowerConfig(margin=0.9 + 0.02 * stream, extrapolate_s=0.01 + 0.01 * stream)
        new = CommandFollower(d.lower, d.upper, d.velocity, d.acceleration, config)
        old = NumpyFollower(d.lower, d.upper, d.velocity, d.acceleration, config)
        start = rng.uniform(d.lower, d.upper)
        new.reset(start, rng.normal(0, 0.5, n))
        old.reset(start.copy(), None if stream == 0 else new.limiter.velocity)  # the same clipped velocity
        if stream == 0:
            new.reset(start)
        now, eff = 0, 10**12 * (stream + 1)
        for _ in range(1500):
            action = rng.random()
            if action < 0.55:  # a command: mostly the next tick, sometimes a refinement, stale, late or far off
                kind = rng.random()
                step = int(rng.choice([8_333_333, 4_000_000, 0, -8_333_333, 3 * 10**9, -3 * 10**9], p=[0.6, 0.1, 0.15, 0.05, 0.05, 0.05]))
                eff += step if kind < 0.97 else 0
                shape = rng.random()
                if shape < 0.1:  # beyond the limits
                    q, v = rng.uniform(d.lower - 0.2, d.upper + 0.2), rng.normal(0, 2.0, n)
                elif shape < 0.3:  # at rest on the limits or where it stands: the ties of every clip (signed zeros)
                    q = np.where(rng.random(n) < 0.5, d.lower, d.upper) if shape < 0.2 else new.limiter.position
                    v = np.zeros(n) if rng.random() < 0.5 else -np.zeros(n)
                else:
                    q, v = rng.uniform(d.lower, d.upper) * 0.3, rng.normal(0, 2.0, n)
                arrival = now + int(rng.integers(0, 30_000_000))
                assert new.submit(q, v, eff, arrival) == old.submit(q.copy(), v.copy(), eff, arrival)
            elif action < 0.93:
                dt = float(rng.choice([0.004, 0.002, 0.0003, 1e-6, 0.0, 0.05]))
                now += int(dt * 1e9) + int(rng.integers(0, 2_000_000))
                p_new, v_new = new.step(now, dt)
                p_old, v_old = old.step(now, dt)
                for a, b in ((p_new, p_old), (v_new, v_old), (new.acceleration, old.acceleration)):
                    assert same_doubles(a, b)
            elif action < 0.95:
                new.brake()
                old.brake()
            elif action < 0.975:
                idx = rng.choice(n, size=int(rng.integers(1, 6)), replace=False)
                new.brake_joints(idx)
                old.brake_joints(idx)
            else:
                idx = rng.choice(n, size=int(rng.integers(1, 6)), replace=False)
                measured = rng.uniform(d.lower[idx] - 0.1, d.upper[idx] + 0.1)
                new.hold_at(idx, measured)
                old.hold_at(idx, measured.copy())
            for a, b in zip(new.reference(), old.reference()):
                assert same_doubles(a, b)
            assert new.braking == old.braking
            assert dataclasses.astuple(new.counters) == dataclasses.astuple(old.counters)
        assert new.counters.accepted > 100 and new.counters.stale > 5 and new.counters.limited_steps > 5 and new.counters.late > 5


def test_clip_float_is_numpys_clip_to_the_bit() -> None:
    """Every tie of signed zeros and bounds, and bounds the wrong way round, as np.clip with array bounds gives them."""
    values = [-0.0, 0.0, -1.0, 1.0, 0.5, -2.0, 2.0]
    x, lo, hi = (np.array(t) for t in zip(*[(a, b, c) for a in values for b in values for c in values]))
    want = np.clip(x, lo, hi)
    got = np.array([clip_float(a, b, c) for a, b, c in zip(x.tolist(), lo.tolist(), hi.tolist())])
    assert same_doubles(got, want)
