"""What a driver does with a stream of timed joint commands: follow it in time, never faster than the limits.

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
from collections.abc import Sequence
from dataclasses import dataclass
from math import sqrt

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


def clip_float(x: float, lo: float, hi: float) -> float:
    """``np.clip`` with array bounds on one float, to the bit: the bound on a tie (0.0 clipped to [-0.0, 0.0] is
    the upper 0.0, -0.0 to [0.0, 1] the lower 0.0), ``hi`` when ``lo > hi``."""
    m = lo if x <= lo else x
    return hi if m >= hi else m


class JointLimiter:
    """Second-order per-joint rate limiter: position, velocity and acceleration bounded, no overshoot of the reference.

    The approach toward the reference is at most the speed from which the joint can still stop at it
    (about ``sqrt(2 a |e|)``, relative to the reference's own velocity), so a step in the reference becomes an
    accelerate-cruise-brake motion. The reference is clipped into the position limits, so the same braking
    keeps the joint inside them.

    The state is kept in Python floats, one joint after the other: a driver steps this on every physics
    chunk and every reading on demand, where some 25 numpy calls on 20-element arrays cost ~145 us a step
    (the plain loop ~20 us) on the command -> acknowledging state path. The arithmetic is numpy's, in the
    same order, so the results are the same doubles (tests/test_command_follower.py checks it against the
    numpy implementation it replaced). ``position``, ``velocity`` and ``acceleration`` are numpy copies.
    """

    def __init__(self, lower: ArrayLike, upper: ArrayLike, velocity: ArrayLike, acceleration: ArrayLike, margin: float = 1.0) -> None:
        self.lower = np.array(lower, dtype=np.float64)
        self.upper = np.array(upper, dtype=np.float64)
        self.vmax = np.array(velocity, dtype=np.float64) * margin
        self.amax = np.array(acceleration, dtype=np.float64) * margin
        n = self.lower.shape[0]
        if not all(a.shape == (n,) for a in (self.upper, self.vmax, self.amax)) or np.any(self.vmax <= 0) or np.any(self.amax <= 0):
            raise KinematicsError("JointLimiter: limits must be (n,) arrays with positive velocity and acceleration")
        self.n = n
        self._lo: list[float] = self.lower.tolist()
        self._hi: list[float] = self.upper.tolist()
        self._vmax: list[float] = self.vmax.tolist()
        self._amax: list[float] = self.amax.tolist()
        self._p = [0.0] * n
        self._v = [0.0] * n
        self._a = [0.0] * n  # over the last step: what a servo's acceleration feed-forward wants

    @property
    def position(self) -> FloatArray:
        """The output's position (a copy)."""
        return np.array(self._p)

    @property
    def velocity(self) -> FloatArray:
        """The output's velocity (a copy)."""
        return np.array(self._v)

    @property
    def acceleration(self) -> FloatArray:
        """The output's acceleration over the last step (a copy)."""
        return np.array(self._a)

    def reset(self, position: ArrayLike, velocity: ArrayLike | None = None) -> None:
        """Start from a measured state (clipped into the limits)."""
        p = np.clip(np.array(position, dtype=np.float64), self.lower, self.upper)
        v = np.zeros_like(p) if velocity is None else np.array(velocity, dtype=np.float64)
        self._p = p.tolist()
        self._v = np.clip(v, -self.vmax, self.vmax).tolist()
        self._a = [0.0] * self.n

    def set_joints(self, indices: Sequence[int], position: Sequence[float]) -> None:
        """Put these joints at ``position`` (within the limits: the caller's), at rest."""
        for i, q in zip(indices, position):
            self._p[i], self._v[i], self._a[i] = float(q), 0.0, 0.0

    def track(
        self, ref_position: Sequence[float] | FloatArray, ref_velocity: Sequence[float] | FloatArray, dt: float, tolerance: float = 0.01
    ) -> bool:
        """Advance ``dt`` toward the reference; True when a clamp bit by more than ``tolerance`` of its limit."""
        if dt <= 0:
            return False
        refs = ref_position.tolist() if isinstance(ref_position, np.ndarray) else ref_position
        vrefs = ref_velocity.tolist() if isinstance(ref_velocity, np.ndarray) else ref_velocity
        return self._track(refs, vrefs, dt, tolerance)

    def _track(self, refs: Sequence[float], vrefs: Sequence[float], dt: float, tolerance: float) -> bool:
        limited = False
        grow = 1.0 + tolerance
        p_out, v_out, a_out = [], [], []
        for r, vr, lo, hi, vmax, amax, p, v in zip(refs, vrefs, self._lo, self._hi, self._vmax, self._amax, self._p, self._v):
            # (Each clip written out as clip_float is, bound on a tie: a call per clip would double this loop's time.)
            m = lo if r <= lo else r
            p_ref = hi if m >= hi else m
            # A reference held at a position limit does not push on through it.
            lo_v = 0.0 if p_ref <= lo else -vmax
            hi_v = 0.0 if p_ref >= hi else vmax
            m = lo_v if vr <= lo_v else vr
            v_ref = hi_v if m >= hi_v else m
            e = p_ref - p  # the reference is where the joint should be at the end of this step
            # Land on it in this step, unless closing the gap that fast relative to the reference would not leave
            # room to stop: then close it no faster than the speed from which steps of dt decelerating by a dt
            # each cover exactly |e| (v^2 / 2a + v dt / 2 = |e|), so the approach lands without overshoot.
            a_dt = amax * dt
            closing = a_dt * (sqrt(0.25 + 2.0 * abs(e) / (a_dt * dt)) - 0.5)
            m = e / dt - v_ref
            m = -closing if m <= -closing else m
            wanted = v_ref + (closing if m >= closing else m)
            m = -vmax if wanted <= -vmax else wanted
            v_des = vmax if m >= vmax else m
            m = v_des - v
            m = -a_dt if m <= -a_dt else m
            v_new = v + (a_dt if m >= a_dt else m)
            # Within one step's acceleration of the reference (position relative to its own motion, and velocity):
            # lock onto it, landing on it exactly and leaving at its velocity. Without this the discrete approach
            # chatters around a reached target by +-a dt^2.
            if abs(e - v_ref * dt) <= a_dt * dt and abs(v_ref - v) <= a_dt and abs(e) <= vmax * dt:
                v_step, v_end = e / dt, v_ref
            else:
                v_step = v_end = v_new
                if abs(wanted) > vmax * grow or abs(v_des - v) > a_dt * grow:
                    limited = True
            # Semi-implicit Euler (see brake): the position moves by exactly v_step * dt.
            m = p + v_step * dt
            m = lo if m <= lo else m
            p_out.append(hi if m >= hi else m)
            a_out.append((v_end - v) / dt)
            v_out.append(v_end)
        self._p, self._v, self._a = p_out, v_out, a_out
        return limited

    def brake(self, dt: float) -> None:
        """Decelerate every joint toward rest at the acceleration limit (and hold there)."""
        if dt <= 0:
            return
        # Semi-implicit Euler: the position moves by exactly v_step * dt, so the bounds on it bound the motion.
        # Braking toward a reference inside the limits keeps the position inside them but for the last step's
        # rounding (< a dt^2); the clip absorbs that, and the velocity still decays within the acceleration limit
        # over the next step instead of jumping to zero.
        p_out, v_out, a_out = [], [], []
        for lo, hi, amax, p, v in zip(self._lo, self._hi, self._amax, self._p, self._v):
            a_dt = amax * dt
            v_step = v + clip_float(-v, -a_dt, a_dt)
            p_out.append(clip_float(p + v_step * dt, lo, hi))
            a_out.append((v_step - v) / dt)
            v_out.append(v_step)
        self._p, self._v, self._a = p_out, v_out, a_out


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
    """A driver's view of a timed command stream: newest command, mapped to the driver's clock, extrapolated, limited.

    Like :class:`JointLimiter`, on Python floats (lists) inside: every group command a driver gets goes through
    :meth:`submit` and every physics chunk through :meth:`step`; arrays go in and come out.
    """

    def __init__(
        self, lower: ArrayLike, upper: ArrayLike, velocity: ArrayLike, acceleration: ArrayLike, config: FollowerConfig | None = None
    ) -> None:
        self.config = config or FollowerConfig()
        self.limiter = JointLimiter(lower, upper, velocity, acceleration, self.config.margin)
        self.counters = FollowerCounters()
        self._offset = _SlidingMin(int(self.config.offset_window_s * 1e9))
        self._offset_ns = 0
        self._newest_effective: int | None = None  # sender clock
        n = self.limiter.n
        self._n = n
        self._ref_position: list[float] = list(self.limiter._p)
        self._cmd_velocity = [0.0] * n  # as the newest command gave it
        self._ref_velocity = [0.0] * n  # the motion the extrapolation uses (see _motion)
        self._ref_acceleration = [0.0] * n
        self._ref_local_ns: int | None = None  # driver clock; None: hold the reference (no command yet, or braking)
        self._prev: tuple[list[float], list[float] | None, int] | None = (
            None  # the command before the newest: position, its _v_mid, local time
        )
        self._v_mid: list[float] | None = None  # mean velocity between the newest two commands (None: not known)
        self._braking = True

    @property
    def braking(self) -> bool:
        """True from :meth:`brake` (and from the start) until the next accepted command."""
        return self._braking

    def reset(self, position: ArrayLike, velocity: ArrayLike | None = None) -> None:
        """Start where the joints are, braking until the first command."""
        self.limiter.reset(position, velocity)
        n = self._n
        self._ref_position = list(self.limiter._p)
        self._cmd_velocity, self._ref_velocity, self._ref_acceleration = [0.0] * n, [0.0] * n, [0.0] * n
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

    def _set_reference(self, position: ArrayLike, velocity: ArrayLike, local_ns: int) -> None:
        # New lists (never the caller's arrays, never a list _prev still holds): a refinement replaces, not edits.
        self._ref_position = np.asarray(position, dtype=np.float64).tolist()
        self._cmd_velocity = np.asarray(velocity, dtype=np.float64).tolist()
        self._ref_local_ns = local_ns
        self._ref_velocity, self._ref_acceleration = self._motion()

    def _motion(self) -> tuple[list[float], list[float]]:
        """Velocity and acceleration of the reference at the newest command, for the extrapolation.

        From the commands' own positions and times (their finite difference), so a position-only stream (a
        plain ros2_control user, velocity zero or absent) is followed as closely as one that carries its
        velocity; the command's velocity only for the first command of a stream.
        """
        prev = self._prev
        if prev is None or self._ref_local_ns is None:
            self._v_mid = None
            return list(self._cmd_velocity), [0.0] * self._n
        p0, v_mid0, t0 = prev
        gap = (self._ref_local_ns - t0) * 1e-9
        if not (0.0 < gap <= 0.1):
            self._v_mid = None
            return list(self._cmd_velocity), [0.0] * self._n
        # the mean velocity over the gap (the velocity at its middle); faster than the joint can go: a step to
        # reach, not a motion to carry on
        v_mid = [(p - q) / gap for p, q in zip(self._ref_position, p0)]
        v_mid = [0.0 if abs(v) > vmax else v for v, vmax in zip(v_mid, self.limiter._vmax)]
        self._v_mid = v_mid
        if v_mid0 is None:
            return list(v_mid), [0.0] * self._n
        # between the middles of the last two gaps (about one gap apart)
        a = [clip_float((v - v0) / gap, -amax, amax) for v, v0, amax in zip(v_mid, v_mid0, self.limiter._amax)]
        half_gap = 0.5 * gap
        return [v + half_gap * ai for v, ai in zip(v_mid, a)], a

    def reference(self) -> tuple[FloatArray, FloatArray]:
        """The newest command's (position, velocity), a copy; while braking, where the output is, at rest."""
        if self._braking or self._ref_local_ns is None:
            return self.limiter.position, np.zeros(self._n)
        return np.array(self._ref_position), np.array(self._cmd_velocity)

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
        self._freeze(idx.tolist(), stop.tolist())

    def _freeze(self, idx: list[int], position: list[float]) -> None:
        """The reference of these joints: ``position``, at rest, with no motion carried across."""
        # copies, edited: a list may be shared with _prev (see _set_reference)
        ref, cmd_v, ref_v, ref_a = (
            list(self._ref_position),
            list(self._cmd_velocity),
            list(self._ref_velocity),
            list(self._ref_acceleration),
        )
        for i, q in zip(idx, position):
            ref[i], cmd_v[i], ref_v[i], ref_a[i] = q, 0.0, 0.0, 0.0
        self._ref_position, self._cmd_velocity, self._ref_velocity, self._ref_acceleration = ref, cmd_v, ref_v, ref_a
        if self._prev is not None:
            p0 = list(self._prev[0])
            for i, q in zip(idx, position):
                p0[i] = q
            self._prev = (p0, None, self._prev[2])
        self._v_mid = None

    def hold_at(self, indices: ArrayLike, position: ArrayLike) -> None:
        """Hold these joints at a measured position, at rest (a stalled joint is not driven on toward where the
        output had got to); the others go on. The next command for them moves them from there, within the limits."""
        idx = np.asarray(indices, dtype=np.intp)
        q = np.clip(np.asarray(position, dtype=np.float64), self.limiter.lower[idx], self.limiter.upper[idx])
        self.limiter.set_joints(idx.tolist(), q.tolist())
        self._freeze(idx.tolist(), q.tolist())  # no motion across the hold: the next command's finite difference starts here

    @property
    def acceleration(self) -> FloatArray:
        """The output's acceleration over the last step (a copy)."""
        return self.limiter.acceleration

    def step(self, now_ns: int, dt: float) -> tuple[FloatArray, FloatArray]:
        """The output at ``now_ns`` (driver clock) after ``dt`` seconds since the last step: (position, velocity)."""
        lim = self.limiter
        if self._braking or self._ref_local_ns is None:
            lim.brake(dt)
        else:
            age = min(max((now_ns - self._ref_local_ns) * 1e-9, 0.0), self.config.extrapolate_s)
            moving = age < self.config.extrapolate_s
            ref = [p + (v + 0.5 * a * age) * age for p, v, a in zip(self._ref_position, self._ref_velocity, self._ref_acceleration)]
            v_ref = [v + a * age for v, a in zip(self._ref_velocity, self._ref_acceleration)] if moving else [0.0] * self._n
            if dt > 0 and lim._track(ref, v_ref, dt, self.config.limited_tolerance):
                self.counters.limited_steps += 1
        return np.array(lim._p), np.array(lim._v)
