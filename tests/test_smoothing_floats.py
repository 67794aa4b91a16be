"""The smoother's tick on Python floats gives what its numpy version gave (a copy of it is kept here to compare with)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kinematics.description import RobotDescription
from kinematics.errors import InvalidTargetError
from kinematics.smoothing import JointSmoother, SmootherOutput


class NumpySmoother(JointSmoother):
    """The smoother's tick as it was before it moved to Python floats (kinematics/smoothing.py at main 988170b)."""

    def update(self, target=None, dt=None):  # type: ignore[no-untyped-def]
        period = self.config.dt
        step = period if dt is None or not math.isfinite(dt) else min(max(dt, 1e-4), 12.0 * period)
        if step != self._otg.delta_time:
            self._otg.delta_time = step
        rejected = None
        if not self._braking and target is not None:
            try:
                new_target = self._checked(target, "target")
            except InvalidTargetError as exc:
                rejected = str(exc)
            else:
                self._inp.target_position = new_target.tolist()
        try:
            result = self._otg.update(self._inp, self._out)
            failed = result not in (self._ruckig.Result.Working, self._ruckig.Result.Finished)
        except self._ruckig.RuckigError as exc:
            failed, result = True, exc
        if failed:
            rejected = f"trajectory generation failed ({result}); braking"
            self.brake()
            try:
                self._otg.update(self._inp, self._out)
            except self._ruckig.RuckigError:
                return self._old_output(rejected, clamped=False)
        return self._old_advance(rejected)

    def _old_advance(self, rejected):  # type: ignore[no-untyped-def]
        d = self.description
        position = np.array(self._out.new_position)
        velocity = np.array(self._out.new_velocity)
        acceleration = np.array(self._out.new_acceleration)
        clamped = not ((position >= d.lower) & (position <= d.upper)).all()
        if clamped:
            outside = (position < d.lower) | (position > d.upper)
            position = np.clip(position, d.lower, d.upper)
            velocity[outside] = 0.0
            acceleration[outside] = 0.0
            self._position, self._velocity, self._acceleration = position, velocity, acceleration
            self._load_current()
        else:
            self._out.pass_to_input(self._inp)
            self._position, self._velocity, self._acceleration = position, velocity, acceleration
        return self._old_output(rejected, clamped)

    def _old_output(self, rejected, clamped):  # type: ignore[no-untyped-def]
        for arr in (self._position, self._velocity, self._acceleration):
            arr.setflags(write=False)
        at_rest = bool((np.abs(self._velocity) < self.config.rest_velocity).all())
        return SmootherOutput(
            position=self._position,
            velocity=self._velocity,
            acceleration=self._acceleration,
            braking=self._braking,
            at_rest=at_rest,
            rejected=rejected,
            clamped=clamped,
        )


def assert_same(new: SmootherOutput, old: SmootherOutput) -> None:
    for name in ("position", "velocity", "acceleration"):
        a, b = getattr(new, name), getattr(old, name)
        assert a.shape == b.shape and a.dtype == b.dtype == np.float64
        assert not a.flags.writeable  # handed out uncopied: nobody may write the smoother's state
        np.testing.assert_array_equal(a, b)  # bit for bit: the same Ruckig calls on the same floats
    assert (new.braking, new.at_rest, new.rejected, new.clamped) == (old.braking, old.at_rest, old.rejected, old.clamped)


def random_target(d: RobotDescription, rng: np.random.Generator, previous: np.ndarray) -> object:
    """A mix of what a tick hands the smoother: small steps, jumps, targets on and just past a limit (inside the
    tolerance and beyond it), NaN, wrong shapes and types, lists, integer arrays and None."""
    kind = rng.integers(0, 12)
    span = d.upper - d.lower
    if kind <= 4:
        return np.clip(previous + 0.02 * span * rng.standard_normal(d.n_joints), d.lower, d.upper)
    if kind == 5:
        return d.lower + span * rng.uniform(0, 1, d.n_joints)
    if kind == 6:  # on a limit, a few micro-radians past it (within the tolerance: clamped) or far past it (refused)
        q = previous.copy()
        i = rng.integers(0, d.n_joints)
        q[i] = (d.upper if rng.uniform() < 0.5 else d.lower)[i] + rng.choice([0.0, 5e-7, -5e-7, 2e-6, -2e-6, 0.3])
        return q
    if kind == 7:
        q = previous.copy()
        q[rng.integers(0, d.n_joints)] = rng.choice([np.nan, np.inf, -np.inf])
        return q
    if kind == 8:
        odd: list[object] = [None, "x", [1.0, 2.0], np.zeros(d.n_joints + 1), np.zeros((2, d.n_joints))]
        return odd[rng.integers(0, len(odd))]
    if kind == 9:
        return previous.tolist()
    if kind == 10:
        return np.round(previous).astype(np.int64).clip(np.ceil(d.lower), np.floor(d.upper))
    return previous.astype(np.float32)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_ticks_give_the_numpy_smoothers_outputs(description: RobotDescription, seed: int) -> None:
    d = description
    new, old = JointSmoother(d), NumpySmoother(d)
    rng = np.random.default_rng(seed)
    previous = d.rest.copy()
    for tick in range(1500):
        if tick % 300 == 150:
            new.brake(), old.brake()
        elif tick % 300 == 200:
            new.release(), old.release()
        target = random_target(d, rng, previous)
        if isinstance(target, np.ndarray) and target.shape == previous.shape and np.isfinite(target).all():
            previous = np.clip(target.astype(np.float64), d.lower, d.upper)
        dt = float(rng.choice([1 / 120, 1 / 120, 1 / 60, 0.5 / 120, 3 / 120, 1e-6, 5.0, math.nan]))
        assert_same(new.update(target, dt=dt), old.update(target, dt=dt))
        np.testing.assert_array_equal(new.position, old.position)


def test_the_last_line_of_defence_clamps_as_before(description: RobotDescription) -> None:
    """Started at full speed toward a limit (Ruckig ignores position limits), the output is held at the limit."""
    d = description
    new, old = JointSmoother(d), NumpySmoother(d)
    position = d.upper - 1e-4 * (d.upper - d.lower)
    velocity = d.velocity * 0.999
    for smoother in (new, old):
        smoother.reset(position, velocity)
    clamped = 0
    for _ in range(30):
        a, b = new.update(), old.update()
        assert_same(a, b)
        clamped += a.clamped
        assert d.within_limits(a.position)
    assert clamped > 0  # the case was reached
