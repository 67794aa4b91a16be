"""Ruckig online trajectory generation over the actuated joints.

Every tick :meth:`JointSmoother.update` takes the IK's joint target and
returns the next position, velocity and acceleration, within the per-joint
velocity, acceleration and jerk limits of the robot description. The
community Ruckig ignores position limits, so targets outside them are
refused, every target is one to stop at (so it is never overshot), and an
output beyond a limit is clamped as a last line of defence (and reported).

Nothing escapes as an exception from :meth:`update`: an invalid target is
refused (the trajectory keeps heading for the last good target) and a Ruckig
failure brakes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinematics.description import RobotDescription
from kinematics.errors import InvalidTargetError, KinematicsError

FloatArray = NDArray[np.float64]

_LIMIT_TOLERANCE = 1e-6  # [rad] IK outputs sit on limits up to QP tolerance
_MIN_STEP_S = 1e-4  # [s] the shortest step update() takes (ticks closer than this are bunched, not a new instant)
_FLOAT64 = np.dtype(np.float64)  # numpy's one native float64 descriptor: an identity test, not a dtype comparison


@dataclass(frozen=True)
class SmootherConfig:
    """Settings of the joint smoother."""

    dt: float = 1.0 / 120.0  # [s] control period
    rest_velocity: float = 1e-4  # [rad/s] below this on every joint, the robot counts as at rest
    limit_scale: float = 0.95  # the plan's velocity and acceleration limits, as a fraction of the description's

    def __post_init__(self) -> None:
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise KinematicsError(f"SmootherConfig.dt must be > 0, got {self.dt}")
        if not (math.isfinite(self.rest_velocity) and self.rest_velocity > 0):
            raise KinematicsError("SmootherConfig.rest_velocity must be > 0")
        if not (math.isfinite(self.limit_scale) and 0 < self.limit_scale <= 1):
            raise KinematicsError(f"SmootherConfig.limit_scale must be in (0, 1], got {self.limit_scale}")


@dataclass(frozen=True)
class SmootherOutput:
    """One tick of smoothed joint motion, in the description's joint order.

    Attributes:
        position: (n,) [rad] the command for this tick.
        velocity: (n,) [rad/s] feed-forward velocity.
        acceleration: (n,) [rad/s^2].
        braking: True while a brake is in effect.
        at_rest: True when every joint's velocity is ~0.
        rejected: why this tick's target was ignored (``None`` if it was used).
        clamped: True when the output had to be held at a position limit.
    """

    position: FloatArray
    velocity: FloatArray
    acceleration: FloatArray
    braking: bool
    at_rest: bool
    rejected: str | None = None
    clamped: bool = False


class JointSmoother:
    """Jerk-limited online smoothing of joint targets with Ruckig."""

    def __init__(self, description: RobotDescription, config: SmootherConfig | None = None) -> None:
        """Build the generator with the description's limits, starting at rest at the rest pose.

        Args:
            description: the robot (limits per joint).
            config: smoother settings (defaults: :class:`SmootherConfig`).
        """
        import ruckig  # native module: import where it is needed

        self._ruckig = ruckig
        self.description = description
        self.config = config or SmootherConfig()
        n = description.n_joints
        self._otg = ruckig.Ruckig(n, self.config.dt)
        self._inp = ruckig.InputParameter(n)
        self._out = ruckig.OutputParameter(n)
        # Plan a little inside the limits the drivers enforce (kinematics.command_follower, 96 % of them), so a
        # driver's limiter only acts on what went wrong between here and there, not on the plan itself.
        scale = self.config.limit_scale
        self._inp.max_velocity = (description.velocity * scale).tolist()
        self._inp.max_acceleration = (description.acceleration * scale).tolist()
        self._inp.max_jerk = description.jerk.tolist()
        # Joints move independently: a slow neck must not slow the arms down.
        self._inp.synchronization = ruckig.Synchronization.No
        self._lower_tolerated = description.lower - _LIMIT_TOLERANCE
        self._upper_tolerated = description.upper + _LIMIT_TOLERANCE
        # The tick's checks run on Python floats: paced at 120 Hz every numpy call starts cold (a dozen of them cost
        # the wrapper ~200 us a tick against ~90 us for Ruckig itself on the project's VM), a loop over 20 floats not.
        self._bounds = tuple(
            zip(self._lower_tolerated.tolist(), self._upper_tolerated.tolist(), description.lower.tolist(), description.upper.tolist())
        )
        self._limits = tuple(zip(description.lower.tolist(), description.upper.tolist()))
        self._delta_time = self._otg.delta_time  # a Python copy: reading the binding's property costs a call
        self._ok_results = (ruckig.Result.Working, ruckig.Result.Finished)
        self._braking = False
        self._position = np.array(description.rest, dtype=np.float64)
        self._velocity = np.zeros(n)
        self._acceleration = np.zeros(n)
        self.reset(description.rest)

    # -- state ---------------------------------------------------------------

    @property
    def braking(self) -> bool:
        """True between :meth:`brake` and :meth:`release`."""
        return self._braking

    @property
    def position(self) -> FloatArray:
        """Current commanded position (n,) [rad], a copy."""
        return self._position.copy()

    @property
    def velocity(self) -> FloatArray:
        """Current commanded velocity (n,) [rad/s], a copy."""
        return self._velocity.copy()

    def reset(self, position: ArrayLike, velocity: ArrayLike | None = None, acceleration: ArrayLike | None = None) -> None:
        """Restart from a measured state (velocity and acceleration default to 0).

        Raises:
            InvalidTargetError: malformed, non-finite, or outside the limits
                (position limits, velocity and acceleration bounds). The
                smoother's state is left unchanged.
        """
        d = self.description
        n = d.n_joints
        q = self._checked(position, "position")
        v = np.zeros(n) if velocity is None else self._checked(velocity, "velocity", limits=False)
        a = np.zeros(n) if acceleration is None else self._checked(acceleration, "acceleration", limits=False)
        if np.any(np.abs(v) > d.velocity + _LIMIT_TOLERANCE):
            raise InvalidTargetError("velocity", "exceeds the velocity limits")
        if np.any(np.abs(a) > d.acceleration + _LIMIT_TOLERANCE):
            raise InvalidTargetError("acceleration", "exceeds the acceleration limits")
        self._position, self._velocity, self._acceleration = q, v, a
        self._inp.target_position = q.tolist()
        self._inp.target_velocity = [0.0] * n
        self._load_current()

    def _load_current(self) -> None:
        self._inp.current_position = self._position.tolist()
        self._inp.current_velocity = self._velocity.tolist()
        self._inp.current_acceleration = self._acceleration.tolist()

    def _checked(self, value: ArrayLike, name: str, limits: bool = True) -> FloatArray:
        d = self.description
        try:
            arr = np.array(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise InvalidTargetError(name, "not numeric") from None
        if arr.shape != (d.n_joints,):
            raise InvalidTargetError(name, f"expected shape ({d.n_joints},), got {arr.shape}")
        if limits:
            # One comparison pass for the common case (NaN fails it too); the messages only on failure.
            if not ((arr >= self._lower_tolerated) & (arr <= self._upper_tolerated)).all():
                if not np.isfinite(arr).all():
                    raise InvalidTargetError(name, "contains NaN or inf")
                bad = [d.joint_names[i] for i in np.flatnonzero((arr < self._lower_tolerated) | (arr > self._upper_tolerated))]
                raise InvalidTargetError(name, f"outside position limits: {bad}")
            np.maximum(arr, d.lower, out=arr)  # the last micro-radians of tolerance: within limits by construction
            np.minimum(arr, d.upper, out=arr)
        elif not np.isfinite(arr).all():
            raise InvalidTargetError(name, "contains NaN or inf")
        return arr

    # -- brake ---------------------------------------------------------------

    def brake(self) -> None:
        """Decelerate every joint to rest within its limits, then hold; sticky until :meth:`release`."""
        if not self._braking:
            self._braking = True
            self._inp.control_interface = self._ruckig.ControlInterface.Velocity
            self._inp.target_velocity = [0.0] * self.description.n_joints
            self._inp.target_acceleration = [0.0] * self.description.n_joints

    def release(self) -> None:
        """End a brake: the next :meth:`update` tracks targets again from the current state."""
        if self._braking:
            self._braking = False
            self._inp.control_interface = self._ruckig.ControlInterface.Position
            self._inp.target_velocity = [0.0] * self.description.n_joints

    # -- the tick ------------------------------------------------------------

    def update(self, target: ArrayLike | None = None, dt: float | None = None) -> SmootherOutput:
        """Advance toward ``target`` (n,) [rad] by ``dt`` seconds; never raises.

        Args:
            target: joint target; ``None`` keeps the last good target. Ignored
                while braking.
            dt: the time since the last update [s], so the trajectory follows
                the wall clock rather than the tick count (a late tick takes
                the longer step it is owed, a whole missed period included);
                ``None``: the configured period. Bounded to
                [0.1 ms, 12 periods] (0.1 s at 120 Hz).

        Returns:
            The new command. An invalid target is refused (``rejected`` says
            why) and the last good target is kept.
        """
        period = self.config.dt
        step = period if dt is None or not math.isfinite(dt) else min(max(dt, _MIN_STEP_S), 12.0 * period)
        if step != self._delta_time:
            self._otg.delta_time = step
            self._delta_time = step
        rejected: str | None = None
        if not self._braking and target is not None:
            try:
                self._set_target(self._checked_target(target))
            except InvalidTargetError as exc:
                rejected = str(exc)
        try:
            result = self._otg.update(self._inp, self._out)
            failed = result not in self._ok_results
        except self._ruckig.RuckigError as exc:
            failed, result = True, exc
        if failed:
            # Should not happen with validated inputs; braking is the safe answer.
            rejected = f"trajectory generation failed ({result}); braking"
            self.brake()
            try:
                self._otg.update(self._inp, self._out)
            except self._ruckig.RuckigError:
                return self._output(rejected, clamped=False)  # hold the last command
        return self._advance(rejected)

    def _checked_target(self, target: ArrayLike) -> list[float]:
        """``target`` as Python floats within the position limits (as :meth:`_checked`, on floats for an array).

        Raises:
            InvalidTargetError: as :meth:`_checked`.
        """
        if type(target) is not np.ndarray or target.dtype is not _FLOAT64 or target.ndim != 1:
            return self._checked(target, "target").tolist()  # the general path, and its messages
        values: list[float] = target.tolist()
        if len(values) != len(self._bounds):
            return self._checked(target, "target").tolist()  # raises, saying why
        for i, (value, (lo_tol, hi_tol, lo, hi)) in enumerate(zip(values, self._bounds)):
            if not lo_tol <= value <= hi_tol:  # NaN fails it too
                return self._checked(target, "target").tolist()  # raises, saying why
            # the last micro-radians of tolerance: within limits by construction (as np.maximum / np.minimum)
            if value < lo:
                values[i] = lo
            elif value > hi:
                values[i] = hi
        return values

    def _set_target(self, target: list[float]) -> None:
        # Every target is one to stop at (zero target velocity). A trajectory
        # that can always stop at its target never overshoots it, so with
        # targets inside the limits the output stays inside them although
        # community Ruckig ignores position limits. Feeding the target's
        # velocity forward would cut the tracking lag, but could carry a joint
        # past a limit it approaches at speed.
        self._inp.target_position = target

    def _advance(self, rejected: str | None) -> SmootherOutput:
        out = self._out
        position: list[float] = out.new_position
        velocity: list[float] = out.new_velocity
        acceleration: list[float] = out.new_acceleration
        clamped = False
        for i, (value, (lo, hi)) in enumerate(zip(position, self._limits)):
            if not lo <= value <= hi:
                # Last line of defence: never command beyond a limit.
                position[i] = min(max(value, lo), hi)
                velocity[i] = acceleration[i] = 0.0
                clamped = True
        # One array for the three (one numpy call instead of three), read-only before its rows are taken: they are handed
        # out uncopied and replaced, never written in place.
        state = np.array((position, velocity, acceleration))
        state.setflags(write=False)
        self._position, self._velocity, self._acceleration = state
        if clamped:
            self._load_current()
        else:
            out.pass_to_input(self._inp)
        return self._output(rejected, clamped, velocity)

    def _output(self, rejected: str | None, clamped: bool, velocity: list[float] | None = None) -> SmootherOutput:
        """The output of the current state; ``velocity``: its floats where the caller has them (state already read-only)."""
        if velocity is None:
            # The state arrays are replaced, never written in place, once they are out: hand them out read-only, uncopied.
            for arr in (self._position, self._velocity, self._acceleration):
                arr.setflags(write=False)
            velocity = self._velocity.tolist()
        rest = self.config.rest_velocity
        at_rest = all(-rest < v < rest for v in velocity)
        return SmootherOutput(
            position=self._position,
            velocity=self._velocity,
            acceleration=self._acceleration,
            braking=self._braking,
            at_rest=at_rest,
            rejected=rejected,
            clamped=clamped,
        )
