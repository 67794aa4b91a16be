"""Ruckig smoothing: limits on random streams, braking time, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from kinematics.description import RobotDescription
from kinematics.errors import InvalidTargetError
from kinematics.smoothing import JointSmoother

DT = 1.0 / 120.0
TOL = 1e-6


class LimitChecker:
    """Checks position/velocity/acceleration/jerk of successive outputs."""

    def __init__(self, d: RobotDescription) -> None:
        self.d = d
        self.prev_acc: np.ndarray | None = None

    def check(self, out) -> None:  # type: ignore[no-untyped-def]
        d = self.d
        assert d.within_limits(out.position)
        assert np.all(np.abs(out.velocity) <= d.velocity * (1 + TOL) + TOL)
        assert np.all(np.abs(out.acceleration) <= d.acceleration * (1 + TOL) + TOL)
        if self.prev_acc is not None:
            jerk = np.abs(out.acceleration - self.prev_acc) / DT
            assert np.all(jerk <= d.jerk * (1 + 1e-3) + 1e-3)
        self.prev_acc = out.acceleration


def test_random_streams_with_jumps_respect_every_limit(description: RobotDescription) -> None:
    d = description
    smoother = JointSmoother(d)
    checker = LimitChecker(d)
    rng = np.random.default_rng(2)
    target = d.rest.copy()
    for tick in range(3000):
        if tick % 90 == 0:  # a jump anywhere in the workspace, edges included
            target = rng.uniform(d.lower, d.upper)
            at_limit = rng.random(d.n_joints) < 0.2
            target[at_limit] = d.upper[at_limit]
        else:  # or a smooth drift, as the IK produces
            target = np.clip(target + rng.normal(scale=0.004, size=d.n_joints), d.lower, d.upper)
        out = smoother.update(target)
        assert out.rejected is None and not out.braking and not out.clamped
        checker.check(out)


def test_limit_hugging_targets_never_leave_the_limits(description: RobotDescription) -> None:
    d = description
    smoother = JointSmoother(d)
    checker = LimitChecker(d)
    for tick in range(1200):
        target = d.upper if (tick // 120) % 2 == 0 else d.lower  # slam from limit to limit
        out = smoother.update(target)
        checker.check(out)


def test_a_constant_target_is_reached_and_held(description: RobotDescription) -> None:
    d = description
    smoother = JointSmoother(d)
    target = np.clip(d.rest + 0.3, d.lower, d.upper)
    for _ in range(600):
        out = smoother.update(target)
    assert np.allclose(out.position, target, atol=1e-6) and out.at_rest


def brake_time_bound(v: np.ndarray, a: np.ndarray, d: RobotDescription) -> float:
    """Time a jerk-limited stop needs at most, from velocity v and acceleration a."""
    # Undo an acceleration pointing the wrong way, then a trapezoidal deceleration.
    t = np.abs(a) / d.jerk + (np.abs(v) + a**2 / (2 * d.jerk)) / d.acceleration + d.acceleration / d.jerk
    return float(np.max(t))


def test_brake_stops_within_the_time_the_limits_allow(description: RobotDescription) -> None:
    d = description
    smoother = JointSmoother(d)
    target = d.rest.copy()
    target[d.group_indices("left_arm")] += 1.5
    target = np.clip(target, d.lower, d.upper)
    for _ in range(60):  # get moving fast
        out = smoother.update(target)
    assert np.max(np.abs(out.velocity)) > 0.5
    bound = brake_time_bound(out.velocity, out.acceleration, d)
    smoother.brake()
    checker = LimitChecker(d)
    checker.prev_acc = out.acceleration
    ticks = 0
    while not out.at_rest:
        out = smoother.update(d.upper)  # targets are ignored while braking
        checker.check(out)
        assert out.braking
        ticks += 1
        assert ticks * DT <= bound + 2 * DT, "brake took longer than the limits allow"
    stopped = out.position
    for _ in range(30):
        out = smoother.update(d.lower)
    assert np.allclose(out.position, stopped) and out.at_rest
    smoother.release()
    out = smoother.update(d.rest)
    assert not out.braking and not out.at_rest  # tracking again


@pytest.mark.parametrize(
    "bad",
    [
        "nan",
        "inf",
        "huge",
        "short",
        "text",
        "outside",
    ],
)
def test_bad_targets_are_refused_without_motion_change(description: RobotDescription, bad: str) -> None:
    d = description
    smoother = JointSmoother(d)
    reference = JointSmoother(d)
    target = np.clip(d.rest + 0.2, d.lower, d.upper)
    for _ in range(20):
        smoother.update(target)
        reference.update(target)
    values = {
        "nan": np.full(d.n_joints, np.nan),
        "inf": np.full(d.n_joints, np.inf),
        "huge": np.full(d.n_joints, 1e9),
        "short": np.zeros(3),
        "text": "home",
        "outside": d.upper + 0.1,
    }
    out = smoother.update(values[bad])
    expected = reference.update(None)  # what keeping the last good target does
    assert out.rejected is not None
    assert np.array_equal(out.position, expected.position)
    assert np.array_equal(out.velocity, expected.velocity)


def test_reset_refuses_invalid_states(description: RobotDescription) -> None:
    d = description
    smoother = JointSmoother(d)
    before = smoother.position
    for kwargs in (
        {"position": np.full(d.n_joints, np.nan)},
        {"position": d.upper + 1.0},
        {"position": d.rest, "velocity": d.velocity * 2},
        {"position": d.rest, "acceleration": d.acceleration * 2},
        {"position": d.rest, "velocity": np.zeros(2)},
    ):
        with pytest.raises(InvalidTargetError):
            smoother.reset(**kwargs)
        assert np.array_equal(smoother.position, before)
    smoother.reset(d.rest, velocity=d.velocity * 0.5)
    assert np.allclose(smoother.velocity, d.velocity * 0.5)


def test_the_trajectory_follows_the_time_between_updates_not_their_count(description: RobotDescription) -> None:
    """A late tick takes the longer step it is owed: one update of 3 periods lands where three updates of one do."""
    target = np.clip(np.array(description.rest) + 0.4, description.lower, description.upper)
    on_time, late = JointSmoother(description), JointSmoother(description)
    for _ in range(10):
        on_time.update(target)
        late.update(target)
    for _ in range(3):
        a = on_time.update(target)
    b = late.update(target, dt=3.0 / 120.0)
    np.testing.assert_allclose(b.position, a.position, atol=1e-9)
    np.testing.assert_allclose(b.velocity, a.velocity, atol=1e-9)
    for _ in range(5):  # and it goes on at the normal period afterwards
        a, b = on_time.update(target), late.update(target)
    np.testing.assert_allclose(b.position, a.position, atol=1e-9)


def test_an_absurd_time_step_is_bounded(description: RobotDescription) -> None:
    target = np.clip(np.array(description.rest) + 0.4, description.lower, description.upper)
    twelve_periods = JointSmoother(description).update(target, dt=12.0 / 120.0)
    one_period = JointSmoother(description).update(target)
    np.testing.assert_allclose(JointSmoother(description).update(target, dt=1e6).position, twelve_periods.position)  # capped
    for dt in (float("nan"), float("inf")):  # not a time: the configured period
        np.testing.assert_allclose(JointSmoother(description).update(target, dt=dt).position, one_period.position)
    assert np.all(np.abs(twelve_periods.velocity) <= description.velocity + 1e-9)
