"""The numpy CommandFollower of main 988170b, frozen: the reference the Python-float rewrite is checked against.

Not used by any code; tests/test_command_follower.py runs both on the same random command streams and asserts
the same doubles come out. (Its original module docstring follows.)


A command says where each joint should be (``position``, with its ``velocity``)
at a given time (``effective_ns``, on the sender's clock). Commands reach a
driver bunched (a late sender catching up, a network burst), late,
duplicated or out of order. :class:`CommandFollower` turns that stream into a
reference the actuators can follow, in the spirit of ros2_control's joint
limiters:

* **time**: the sender's clock is mapped onto the driver's by the smallest
  ``arrival - effective`` seen over a sliding window (``offset_window_s``),
  so the least-delayed command takes effect on arrival and the others at
  their own times relative to it. Clocks need not agree; only their rates.
* **order**: a command not newer than the newest accepted one (a duplicate,
  a reordered or replayed one) is dropped and counted; one that arrives more
  than ``late_after_s`` after its time is used, extrapolated by its age, and
  counted as late.
* **reference**: the newest command extrapolated to the present by the
  velocity and acceleration of the command stream itself (finite
  differences of the last commands' positions and times, so a
  position-only stream is followed as well as one with velocities), for at
  most ``extrapolate_s`` (then it holds), clipped to the position limits.
* **limits**: :class:`JointLimiter` moves the output toward the reference
  with every joint's velocity and acceleration bounded (times ``margin``),
  braking ahead of the reference and of the position limits so that it
  stops without overshooting either. A step that needed the limiter counts.

No I/O, no threads, no clock reads: the caller passes the times in.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinematics.errors import KinematicsError

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class FollowerConfig:
    """How a driver follows timed commands."""

    margin: float = 0.96  # fraction of the velocity/acceleration limits the output may use (the stand-in's light ears overshot 0.98 by 2 %)
    offset_window_s: float = 2.0  # [s] the sender->driver clock offset is the smallest arrival - effective over this window
    late_after_s: float = 0.010  # [s] a command arriving this much after its time counts as late (still used)
    extrapolate_s: float = 0.025  # [s] the newest command is extrapolated by its velocity for at most this long, then held
    limited_tolerance: float = 0.01  # a step counts as limited when a clamp bit by more than this fraction of the limit

    def __post_init__(self) -> None:
        if not (0.0 < self.margin <= 1.0):
            raise KinematicsError(f"FollowerConfig.margin must be in (0, 1], got {self.margin}")
        for name in ("offset_window_s", "late_after_s", "extrapolate_s", "limited_tolerance"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise KinematicsError(f"FollowerConfig.{name} must be a finite number >= 0, got {value}")


@dataclass
class FollowerCounters:
    """What the follower saw since it started."""

    accepted: int = 0  # commands taken as the newest
    stale: int = 0  # dropped: not newer than the newest accepted one (duplicate, reordered)
    late: int = 0  # used, but arrived more than late_after_s after their time
    limited_steps: int = 0  # output steps where the velocity or acceleration clamp was needed


class JointLimiter:
    """Second-order per-joint rate limiter: position, velocity and acceleration bounded, no overshoot of the reference.

    The approach toward the reference is at most the speed from which the joint can still stop at it
    (about ``sqrt(2 a |e|)``, relative to the reference's own velocity), so a step in the reference becomes an
    accelerate-cruise-brake motion. The reference is clipped into the position limits, so the same braking
    keeps the joint inside them.
    """

    def __init__(self, lower: ArrayLike, upper: ArrayLike, velocity: ArrayLike, acceleration: ArrayLike, margin: float = 1.0) -> None:
        self.lower = np.array(lower, dtype=np.float64)
        self.upper = np.array(upper, dtype=np.float64)
        self.vmax = np.array(velocity, dtype=np.float64) * margin
        self.amax = np.array(acceleration, dtype=np.float64) * margin
        n = self.lower.shape[0]
        if not all(a.shape == (n,) for a in (self.upper, self.vmax, self.amax)) or np.any(self.vmax <= 0) or np.any(self.amax <= 0):
            raise KinematicsError("JointLimiter: limits must be (n,) arrays with positive velocity and acceleration")
        self.position = np.zeros(n)
        self.velocity = np.zeros(n)
        self.acceleration = np.zeros(n)  # over the last step: what a servo's acceleration feed-forward wants

    def reset(self, position: ArrayLike, velocity: ArrayLike | None = None) -> None:
        """Start from a measured state (clipped into the limits)."""
        self.position = np.clip(np.array(position, dtype=np.float64), self.lower, self.upper)
        v = np.zeros_like(self.position) if velocity is None else np.array(velocity, dtype=np.float64)
        self.velocity = np.clip(v, -self.vmax, self.vmax)
        self.acceleration = np.zeros_like(self.position)

    def track(self, ref_position: FloatArray, ref_velocity: FloatArray, dt: float, tolerance: float = 0.01) -> bool:
        """Advance ``dt`` toward the reference; True when a clamp bit by more than ``tolerance`` of its limit."""
        if dt <= 0:
            return False
        p_ref = np.clip(ref_position, self.lower, self.upper)
        # A reference held at a position limit does not push on through it.
        v_ref = np.clip(ref_velocity, np.where(p_ref <= self.lower, 0.0, -self.vmax), np.where(p_ref >= self.upper, 0.0, self.vmax))
        e = p_ref - self.position  # the reference is where the joint should be at the end of this step
        # Land on it in this step, unless closing the gap that fast relative to the reference would not leave
        # room to stop: then close it no faster than the speed from which steps of dt decelerating by a dt
        # each cover exactly |e| (v^2 / 2a + v dt / 2 = |e|), so the approach lands without overshoot.
        a_dt = self.amax * dt
        closing = a_dt * (np.sqrt(0.25 + 2.0 * np.abs(e) / (a_dt * dt)) - 0.5)
        wanted = v_ref + np.clip(e / dt - v_ref, -closing, closing)
        v_des = np.clip(wanted, -self.vmax, self.vmax)
        v_new = self.velocity + np.clip(v_des - self.velocity, -a_dt, a_dt)
        # Within one step's acceleration of the reference (position relative to its own motion, and velocity):
        # lock onto it, landing on it exactly and leaving at its velocity. Without this the discrete approach
        # chatters around a reached target by +-a dt^2.
        lock = (np.abs(e - v_ref * dt) <= a_dt * dt) & (np.abs(v_ref - self.velocity) <= a_dt) & (np.abs(e) <= self.vmax * dt)
        limited = bool(
            (~lock & ((np.abs(wanted) > self.vmax * (1.0 + tolerance)) | (np.abs(v_des - self.velocity) > a_dt * (1.0 + tolerance)))).any()
        )
        self._integrate(np.where(lock, e / dt, v_new), dt, np.where(lock, v_ref, v_new))
        return limited

    def brake(self, dt: float) -> None:
        """Decelerate every joint toward rest at the acceleration limit (and hold there)."""
        if dt <= 0:
            return
        dv = np.clip(-self.velocity, -self.amax * dt, self.amax * dt)
        self._integrate(self.velocity + dv, dt)

    def _integrate(self, v_step: FloatArray, dt: float, v_end: FloatArray | None = None) -> None:
        # Semi-implicit Euler: the position moves by exactly v_step * dt, so the bounds on it bound the motion;
        # the step ends at v_end (default v_step). Braking toward a reference inside the limits keeps the position
        # inside them but for the last step's rounding (< a dt^2); the clip absorbs that, and the velocity still
        # decays within the acceleration limit over the next step instead of jumping to zero.
        v_end = v_step if v_end is None else v_end
        self.position = np.clip(self.position + v_step * dt, self.lower, self.upper)
        self.acceleration = (v_end - self.velocity) / dt
        self.velocity = v_end


class _SlidingMin:
    """The minimum of (time, value) samples over the last ``window_ns`` (a monotonic deque)."""

    def __init__(self, window_ns: int) -> None:
        self._window_ns = window_ns
        self._q: deque[tuple[int, int]] = deque()

    def add(self, t_ns: int, value: int) -> int:
        q = self._q
        while q and q[-1][1] >= value:
            q.pop()
        q.append((t_ns, value))
        while q[0][0] < t_ns - self._window_ns:
            q.popleft()
        return q[0][1]


class CommandFollower:
    """A driver's view of a timed command stream: newest command, mapped to the driver's clock, extrapolated, limited."""

    def __init__(
        self, lower: ArrayLike, upper: ArrayLike, velocity: ArrayLike, acceleration: ArrayLike, config: FollowerConfig | None = None
    ) -> None:
        self.config = config or FollowerConfig()
        self.limiter = JointLimiter(lower, upper, velocity, acceleration, self.config.margin)
        self.counters = FollowerCounters()
        self._offset = _SlidingMin(int(self.config.offset_window_s * 1e9))
        self._offset_ns = 0
        self._newest_effective: int | None = None  # sender clock
        n = self.limiter.position.shape[0]
        self._ref_position = self.limiter.position.copy()
        self._cmd_velocity = np.zeros(n)  # as the newest command gave it
        self._ref_velocity = np.zeros(n)  # the motion the extrapolation uses (see _motion)
        self._ref_acceleration = np.zeros(n)
        self._ref_local_ns: int | None = None  # driver clock; None: hold the reference (no command yet, or braking)
        self._prev: tuple[FloatArray, FloatArray | None, int] | None = (
            None  # the command before the newest: position, its _v_mid, local time
        )
        self._v_mid: FloatArray | None = None  # mean velocity between the newest two commands (None: not known)
        self._braking = True

    @property
    def braking(self) -> bool:
        """True from :meth:`brake` (and from the start) until the next accepted command."""
        return self._braking

    def reset(self, position: ArrayLike, velocity: ArrayLike | None = None) -> None:
        """Start where the joints are, braking until the first command."""
        self.limiter.reset(position, velocity)
        self._ref_position = self.limiter.position.copy()
        self._cmd_velocity = np.zeros_like(self._ref_position)
        self._ref_velocity = np.zeros_like(self._ref_position)
        self._ref_acceleration = np.zeros_like(self._ref_position)
        self._ref_local_ns = None
        self._prev = self._v_mid = None
        self._braking = True

    def submit(self, position: FloatArray, velocity: FloatArray, effective_ns: int, arrival_ns: int) -> bool:
        """Offer a command (checked finite and of the right shape by the caller). False: dropped as stale."""
        newest, ref_local_ns = self._newest_effective, self._ref_local_ns
        # (ref_local_ns is set with newest and cleared only with braking: not braking implies it is set.)
        if newest is not None and effective_ns == newest and not self._braking and ref_local_ns is not None:
            # The same command again, or more of it (drivers that get a tick's joint groups as separate messages
            # merge them into one vector): a refinement of the reference, not a new point in time.
            self._set_reference(position, velocity, ref_local_ns)
            return True
        if newest is not None and effective_ns <= newest:
            if newest - effective_ns <= self.config.offset_window_s * 1e9:
                self.counters.stale += 1
                return False
            # Far older than the newest: the sender restarted or its clock was stepped back. A new stream:
            # the limiter still bounds the motion, and the offset is learnt afresh.
            self._offset = _SlidingMin(int(self.config.offset_window_s * 1e9))
            self._prev = self._v_mid = None
        self._offset_ns = self._offset.add(arrival_ns, arrival_ns - effective_ns)
        local_ns = effective_ns + self._offset_ns
        if arrival_ns - local_ns > self.config.late_after_s * 1e9:
            self.counters.late += 1
        if self._braking or self._ref_local_ns is None:
            self._prev = self._v_mid = None  # a new stream after a brake: no motion carried over
        else:
            self._prev = (self._ref_position, self._v_mid, self._ref_local_ns)
        self._newest_effective = effective_ns
        self._set_reference(position, velocity, local_ns)
        self._braking = False
        self.counters.accepted += 1
        return True

    def _set_reference(self, position: FloatArray, velocity: FloatArray, local_ns: int) -> None:
        self._ref_position = np.array(position, dtype=np.float64)
        self._cmd_velocity = np.array(velocity, dtype=np.float64)
        self._ref_local_ns = local_ns
        self._ref_velocity, self._ref_acceleration = self._motion()

    def _motion(self) -> tuple[FloatArray, FloatArray]:
        """Velocity and acceleration of the reference at the newest command, for the extrapolation.

        From the commands' own positions and times (their finite difference), so a position-only stream (a
        plain ros2_control user, velocity zero or absent) is followed as closely as one that carries its
        velocity; the command's velocity only for the first command of a stream.
        """
        prev = self._prev
        amax = self.limiter.amax
        if prev is None or self._ref_local_ns is None:
            self._v_mid = None
            return self._cmd_velocity.copy(), np.zeros_like(self._cmd_velocity)
        p0, v_mid0, t0 = prev
        gap = (self._ref_local_ns - t0) * 1e-9
        if not (0.0 < gap <= 0.1):
            self._v_mid = None
            return self._cmd_velocity.copy(), np.zeros_like(self._cmd_velocity)
        v_mid = (self._ref_position - p0) / gap  # the mean velocity over the gap: the velocity at its middle
        v_mid[np.abs(v_mid) > self.limiter.vmax] = 0.0  # faster than the joint can go: a step to reach, not a motion to carry on
        self._v_mid = v_mid
        if v_mid0 is None:
            return v_mid, np.zeros_like(v_mid)
        a = np.clip((v_mid - v_mid0) / gap, -amax, amax)  # between the middles of the last two gaps (about one gap apart)
        return v_mid + 0.5 * gap * a, a

    def reference(self) -> tuple[FloatArray, FloatArray]:
        """The newest command's (position, velocity), a copy; while braking, where the output is, at rest."""
        if self._braking or self._ref_local_ns is None:
            return self.limiter.position.copy(), np.zeros_like(self._cmd_velocity)
        return self._ref_position.copy(), self._cmd_velocity.copy()

    def brake(self) -> None:
        """Stop within the acceleration limits and hold, until the next accepted command."""
        self._braking = True
        self._ref_local_ns = None

    def brake_joints(self, indices: ArrayLike) -> None:
        """Brake these joints within their acceleration limits and hold them where they stop; the others go on."""
        idx = np.asarray(indices, dtype=np.intp)
        lim = self.limiter
        v = lim.velocity[idx]
        stop = np.clip(lim.position[idx] + v * np.abs(v) / (2.0 * lim.amax[idx]), lim.lower[idx], lim.upper[idx])
        self._freeze(idx, stop)

    def _freeze(self, idx: NDArray[np.intp], position: FloatArray) -> None:
        """The reference of these joints: ``position``, at rest, with no motion carried across."""
        self._ref_position[idx] = position
        for arr in (self._cmd_velocity, self._ref_velocity, self._ref_acceleration):
            arr[idx] = 0.0
        if self._prev is not None:
            self._prev[0][idx] = position
            self._prev = (self._prev[0], None, self._prev[2])
        self._v_mid = None

    def hold_at(self, indices: ArrayLike, position: ArrayLike) -> None:
        """Hold these joints at a measured position, at rest (a stalled joint is not driven on toward where the
        output had got to); the others go on. The next command for them moves them from there, within the limits."""
        idx = np.asarray(indices, dtype=np.intp)
        q = np.clip(np.asarray(position, dtype=np.float64), self.limiter.lower[idx], self.limiter.upper[idx])
        lim = self.limiter
        lim.position[idx], lim.velocity[idx], lim.acceleration[idx] = q, 0.0, 0.0
        self._freeze(idx, q)  # no motion across the hold: the next command's finite difference starts here

    @property
    def acceleration(self) -> FloatArray:
        """The output's acceleration over the last step (a copy)."""
        return self.limiter.acceleration.copy()

    def step(self, now_ns: int, dt: float) -> tuple[FloatArray, FloatArray]:
        """The output at ``now_ns`` (driver clock) after ``dt`` seconds since the last step: (position, velocity)."""
        lim = self.limiter
        if self._braking or self._ref_local_ns is None:
            lim.brake(dt)
        else:
            age = min(max((now_ns - self._ref_local_ns) * 1e-9, 0.0), self.config.extrapolate_s)
            moving = age < self.config.extrapolate_s
            ref = self._ref_position + (self._ref_velocity + 0.5 * self._ref_acceleration * age) * age
            v_ref = self._ref_velocity + self._ref_acceleration * age if moving else np.zeros_like(ref)
            if lim.track(ref, v_ref, dt, self.config.limited_tolerance):
                self.counters.limited_steps += 1
        return lim.position.copy(), lim.velocity.copy()
