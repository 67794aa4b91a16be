"""The mouse prop's path: a seeded, smooth random walk on the table top.

A pure function of time (no clock, no thread): the backend asks
:meth:`MouseTrajectory.pose_at` for the sim time it is stepping to.

The path is a uniform cubic B-spline (C2: position, velocity and
acceleration continuous) through a random walk of waypoints. That gives
three guarantees by construction, not by tuning:

- it never leaves the bounds: a B-spline lies in the convex hull of its
  control points, and every control point is inside the bounds rectangle;
- speed <= ``max_speed``: the derivative is a B-spline of the control-point
  differences divided by the knot spacing, and no step is longer than
  ``max_speed * segment_duration``;
- acceleration <= :attr:`MouseTrajectory.max_acceleration`
  (``2 * max_speed / segment_duration``), by the same argument one order up.

A waypoint repeated four or more times makes the mouse stop there, sit
still for ``multiplicity - 3`` segments, and turn on the spot towards where
it goes next: it scurries, pauses, looks around, scurries on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sim_backend.errors import SimConfigError

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class MouseConfig:
    """How the mouse moves. Distances in metres, times in seconds."""

    seed: int = 0  # same seed, same path: tests and demos are reproducible
    max_speed: float = 0.25  # [m/s] a scurry the head camera can still follow at 1.5 rad/s neck speed
    segment_duration: float = 0.35  # [s] knot spacing; with max_speed it bounds acceleration to 2*0.25/0.35 = 1.4 m/s^2
    min_step_fraction: float = 0.3  # shortest step between waypoints, as a fraction of the longest: no dithering on the spot
    turn_std: float = 0.9  # [rad] spread of the heading change between steps: wanders, rarely reverses
    pause_probability: float = 0.15  # chance that a waypoint is a stop: a pause every ~2.5 s on average
    max_pause_segments: int = 4  # a stop lasts 1..4 segments (0.35..1.4 s) still, plus the slowing down and speeding up
    margin: float = 0.06  # [m] kept free along the table edges so the whole body (8 cm long) stays on the table

    def __post_init__(self) -> None:
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise SimConfigError("mouse.seed", f"expected a non-negative int, got {self.seed!r}")
        for name in ("max_speed", "segment_duration", "turn_std"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise SimConfigError(f"mouse.{name}", f"must be a finite number > 0, got {value!r}")
        if not 0.0 < self.min_step_fraction <= 1.0:
            raise SimConfigError("mouse.min_step_fraction", f"must be in (0, 1], got {self.min_step_fraction!r}")
        if not 0.0 <= self.pause_probability < 1.0:
            raise SimConfigError("mouse.pause_probability", f"must be in [0, 1), got {self.pause_probability!r}")
        if isinstance(self.max_pause_segments, bool) or not isinstance(self.max_pause_segments, int) or self.max_pause_segments < 1:
            raise SimConfigError("mouse.max_pause_segments", f"must be an int >= 1, got {self.max_pause_segments!r}")
        if not (math.isfinite(self.margin) and self.margin >= 0):
            raise SimConfigError("mouse.margin", f"must be >= 0, got {self.margin!r}")


@dataclass(frozen=True)
class MouseState:
    """The mouse at one instant, in the frame the bounds are given in.

    Attributes:
        position: (3,) [m].
        velocity: (3,) [m/s] (z component 0).
        acceleration: (3,) [m/s^2] (z component 0).
        yaw: [rad] heading about +z; follows the velocity, turns on the spot during a stop.
    """

    position: FloatArray
    velocity: FloatArray
    acceleration: FloatArray
    yaw: float

    def quaternion(self) -> FloatArray:
        """Orientation (4,) as ``(x, y, z, w)``: the yaw about +z."""
        return np.array([0.0, 0.0, math.sin(0.5 * self.yaw), math.cos(0.5 * self.yaw)])


class MouseTrajectory:
    """A seeded, C2, bounded random path on a rectangle at constant height.

    Deterministic: the waypoints are drawn in one fixed order from
    ``numpy.random.default_rng(config.seed)``, generated lazily as later
    times are asked for (about 3 control points per second, ~100 bytes
    each), so the answer for a time never depends on which times were asked
    before. Not thread-safe: one caller (the physics thread) asks.
    """

    def __init__(self, bounds: tuple[float, float, float, float], z: float, config: MouseConfig = MouseConfig()) -> None:
        """Set up the path generator.

        Args:
            bounds: ``(x_min, x_max, y_min, y_max)`` [m] the path stays inside.
            z: [m] constant height of the mouse origin.
            config: speed, pausing and seed.

        Raises:
            SimConfigError: empty or non-finite bounds, non-finite z.
        """
        x_min, x_max, y_min, y_max = (float(b) for b in bounds)
        if not all(math.isfinite(b) for b in (x_min, x_max, y_min, y_max)) or not (x_min < x_max and y_min < y_max):
            raise SimConfigError("mouse.bounds", f"expected finite (x_min < x_max, y_min < y_max), got {bounds!r}")
        if not math.isfinite(z):
            raise SimConfigError("mouse.z", f"not finite: {z!r}")
        self.config = config
        self.bounds = (x_min, x_max, y_min, y_max)
        self.z = float(z)
        self._T = float(config.segment_duration)
        self._max_step = config.max_speed * self._T
        self._rng = np.random.default_rng(config.seed)
        # Control points, and for each the index of the waypoint it repeats.
        self._px: list[float] = []
        self._py: list[float] = []
        self._wp_of: list[int] = []
        # Waypoints: position, first control index, multiplicity.
        self._wx: list[float] = []
        self._wy: list[float] = []
        self._first: list[int] = []
        self._mult: list[int] = []
        self._heading = float(self._rng.uniform(-math.pi, math.pi))
        start_x = float(self._rng.uniform(x_min, x_max))
        start_y = float(self._rng.uniform(y_min, y_max))
        self._add_waypoint(start_x, start_y, 3 + int(self._rng.integers(1, config.max_pause_segments + 1)))  # starts sitting still

    @property
    def max_speed(self) -> float:
        """[m/s] guaranteed upper bound of the speed."""
        return self.config.max_speed

    @property
    def max_acceleration(self) -> float:
        """[m/s^2] guaranteed upper bound of the acceleration magnitude."""
        return 2.0 * self._max_step / (self._T * self._T)

    def pose_at(self, t_s: float) -> tuple[FloatArray, FloatArray]:
        """Position and orientation at time ``t_s``.

        Args:
            t_s: [s] time since the start of the path, >= 0.

        Returns:
            ``(position (3,) [m], quaternion (4,) (x, y, z, w))``; the
            heading follows the direction of travel.

        Raises:
            SimConfigError: ``t_s`` negative or not finite.
        """
        state = self.state_at(t_s)
        return state.position, state.quaternion()

    def state_at(self, t_s: float) -> MouseState:
        """Position, velocity, acceleration and heading at time ``t_s``.

        Raises:
            SimConfigError: ``t_s`` negative or not finite.
        """
        if not (isinstance(t_s, (int, float)) and math.isfinite(t_s) and t_s >= 0.0):
            raise SimConfigError("t_s", f"expected a finite time >= 0, got {t_s!r}")
        s = t_s / self._T
        i = int(s)
        u = s - i
        self._ensure(i + 3)
        px, py = self._px, self._py
        u2, u3, mu = u * u, u * u * u, 1.0 - u
        b = (mu * mu * mu / 6.0, (3.0 * u3 - 6.0 * u2 + 4.0) / 6.0, (-3.0 * u3 + 3.0 * u2 + 3.0 * u + 1.0) / 6.0, u3 / 6.0)
        db = (-0.5 * mu * mu, 0.5 * (3.0 * u2 - 4.0 * u), 0.5 * (-3.0 * u2 + 2.0 * u + 1.0), 0.5 * u2)
        ddb = (mu, 3.0 * u - 2.0, 1.0 - 3.0 * u, u)
        x = y = vx = vy = ax = ay = 0.0
        for k in range(4):
            cx, cy = px[i + k], py[i + k]
            x += b[k] * cx
            y += b[k] * cy
            vx += db[k] * cx
            vy += db[k] * cy
            ax += ddb[k] * cx
            ay += ddb[k] * cy
        inv_t = 1.0 / self._T
        vx, vy = vx * inv_t, vy * inv_t
        ax, ay = ax * inv_t * inv_t, ay * inv_t * inv_t
        yaw = self._yaw(i, u, vx, vy)
        return MouseState(
            position=np.array([x, y, self.z]),
            velocity=np.array([vx, vy, 0.0]),
            acceleration=np.array([ax, ay, 0.0]),
            yaw=yaw,
        )

    def _yaw(self, i: int, u: float, vx: float, vy: float) -> float:
        """Heading in segment ``i`` at fraction ``u``, continuous through stops."""
        wp = self._wp_of
        k0, k3 = wp[i], wp[i + 3]
        if k0 == k3:  # sitting still: turn from the arrival to the departure direction
            arrive = self._direction(k0 - 1, k0) if k0 > 0 else self._direction(k0, k0 + 1)
            depart = self._direction(k0, k0 + 1)
            run = self._mult[k0] - 3
            progress = (i - self._first[k0] + u) / run
            smooth = progress * progress * (3.0 - 2.0 * progress)
            turn = math.atan2(math.sin(depart - arrive), math.cos(depart - arrive))
            return _wrap(arrive + smooth * turn)
        if wp[i + 1] == k3:  # (A, Q, Q, Q): arriving at a stop, velocity along Q - A
            return self._direction(k0, k3)
        if wp[i + 2] == k0:  # (Q, Q, Q, B): leaving a stop, velocity along B - Q
            return self._direction(k0, k3)
        if vx * vx + vy * vy > 1e-18:
            return math.atan2(vy, vx)
        return self._direction(wp[i + 1], wp[i + 2])  # measure-zero exact stop

    def _direction(self, k_from: int, k_to: int) -> float:
        self._ensure_waypoint(k_to)
        return math.atan2(self._wy[k_to] - self._wy[k_from], self._wx[k_to] - self._wx[k_from])

    def _ensure(self, control_index: int) -> None:
        while len(self._px) <= control_index:
            self._next_waypoint()

    def _ensure_waypoint(self, k: int) -> None:
        while len(self._wx) <= k:
            self._next_waypoint()

    def _next_waypoint(self) -> None:
        cfg, rng = self.config, self._rng
        x_min, x_max, y_min, y_max = self.bounds
        self._heading += float(rng.normal(0.0, cfg.turn_std))
        length = self._max_step * float(rng.uniform(cfg.min_step_fraction, 1.0))
        dx, dy = length * math.cos(self._heading), length * math.sin(self._heading)
        x0, y0 = self._wx[-1], self._wy[-1]
        # Mirror a step that would leave the rectangle (keeps its length), then
        # clamp (non-expansive: only shortens it) for steps longer than the box.
        if not x_min <= x0 + dx <= x_max:
            dx = -dx
        if not y_min <= y0 + dy <= y_max:
            dy = -dy
        self._heading = math.atan2(dy, dx)
        x = min(max(x0 + dx, x_min), x_max)
        y = min(max(y0 + dy, y_min), y_max)
        pause = float(rng.uniform()) < cfg.pause_probability
        still = int(rng.integers(1, cfg.max_pause_segments + 1))
        self._add_waypoint(x, y, 3 + still if pause else 1)

    def _add_waypoint(self, x: float, y: float, multiplicity: int) -> None:
        k = len(self._wx)
        self._wx.append(x)
        self._wy.append(y)
        self._first.append(len(self._px))
        self._mult.append(multiplicity)
        for _ in range(multiplicity):
            self._px.append(x)
            self._py.append(y)
            self._wp_of.append(k)


def _wrap(angle: float) -> float:
    return math.atan2(math.sin(angle), math.cos(angle))
