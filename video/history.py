"""Joint-state history: the robot head-camera orientation at any recent instant.

A frame is stamped with the time its image was captured; the robot head
was wherever the neck was *then*, not where the newest joint state says.
:class:`JointStateHistory` keeps a bounded ring of ``(stamp_ns, q)`` and
answers :meth:`~JointStateHistory.orientation_at` by forward kinematics at
the two samples around the instant and a slerp between their orientations
(not a joint-space lerp: the slerp is exact for a rotation at constant
angular velocity about a fixed axis; a neck at its velocity limit is that).

Times are ``time.monotonic_ns()`` of the process, the same clock as the
backend's joint states and camera frames (the stand-in stamps both from one
anchor, so a frame's stamp equals the stamp of the state it shows).

Threads: :meth:`append` may be called from one thread (the loop or a
poller) while another (the streamer) queries; a lock guards the ring (held
for a copy of two rows, microseconds) and another the FK model.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinematics.description import RobotDescription
from kinematics.fk import ForwardKinematics
from kinematics.robot_interface import JointState
from kinematics.rotations import matrix_to_quaternion, quaternion_slerp
from video.errors import HistoryError, VideoConfigError

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class OrientationAt:
    """The orientation of a frame at an instant.

    Attributes:
        quaternion: (4,) ``(x, y, z, w)`` of the frame in the robot base frame (REP-103).
        stamp_ns: the instant asked for.
        extrapolated_ns: how far past the newest sample it was extrapolated (0: interpolated).
    """

    quaternion: FloatArray
    stamp_ns: int
    extrapolated_ns: int = 0


class JointStateHistory:
    """Bounded, thread-safe ring of joint states with orientation look-up by time."""

    def __init__(
        self,
        description: RobotDescription,
        capacity: int = 1024,
        frame: str | None = None,
        max_gap_s: float = 0.25,
        max_extrapolation_s: float = 0.02,
        fk: ForwardKinematics | None = None,
    ) -> None:
        """Args:
        description: the robot (joint order, FK model).
        capacity: samples kept; 1024 is 4 s of the stand-in's 250 Hz states, 8.5 s at 120 Hz.
        frame: the frame whose orientation is asked for by default (the head camera, ``description.frames.head_camera``).
        max_gap_s: two neighbouring samples farther apart than this are not interpolated between (a dropout).
        max_extrapolation_s: how far past the newest sample an instant may be (a camera frame can be
            a few ms newer than the newest joint state that arrived); extrapolated at the last two samples' rate.
        fk: a ForwardKinematics to use (one is built otherwise); this history serialises calls into it.

        Raises:
            VideoConfigError: a bad capacity or duration.
        """
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 2:
            raise VideoConfigError("capacity", f"must be an int >= 2, got {capacity!r}")
        for name, value in (("max_gap_s", max_gap_s), ("max_extrapolation_s", max_extrapolation_s)):
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value >= 0):
                raise VideoConfigError(name, f"must be a finite number >= 0, got {value!r}")
        self.description = description
        self.capacity = capacity
        self.frame = frame or description.frames.head_camera
        self.max_gap_ns = int(max_gap_s * 1e9)
        self.max_extrapolation_ns = int(max_extrapolation_s * 1e9)
        self._fk = fk or ForwardKinematics(description)
        self._fk.frame_id(self.frame)  # unknown frame: fail now
        self._n = description.n_joints
        self._stamps = np.zeros(capacity, dtype=np.int64)
        self._q = np.zeros((capacity, self._n), dtype=np.float64)
        self._count = 0  # samples ever appended
        self._lock = threading.Lock()
        self._fk_lock = threading.Lock()
        self.out_of_order = 0  # appends refused: stamp not newer than the newest (repeats of the same state included)
        self.invalid = 0  # appends refused: wrong shape or non-finite

    # --- writing -----------------------------------------------------------------------------

    def append(self, stamp_ns: int, position: ArrayLike) -> bool:
        """Add one sample; returns False (and counts it) if it is not newer than the newest, or malformed.

        Never raises: the caller may be the control loop.
        """
        try:
            q = np.asarray(position, dtype=np.float64)
            stamp = int(stamp_ns)
        except (TypeError, ValueError, OverflowError):
            self.invalid += 1
            return False
        if q.shape != (self._n,) or not np.all(np.isfinite(q)):
            self.invalid += 1
            return False
        with self._lock:
            if self._count and stamp <= self._stamps[(self._count - 1) % self.capacity]:
                self.out_of_order += 1
                return False
            i = self._count % self.capacity
            self._stamps[i] = stamp
            self._q[i] = q
            self._count += 1
        return True

    def append_state(self, state: JointState | None) -> bool:
        """:meth:`append` of a backend's :class:`JointState` (None and repeats are ignored)."""
        if state is None:
            return False
        return self.append(state.stamp_ns, state.position)

    # --- reading -----------------------------------------------------------------------------

    def __len__(self) -> int:
        return min(self._count, self.capacity)

    def window(self) -> tuple[int, int] | None:
        """(oldest, newest) stamp kept [ns], or None when empty."""
        with self._lock:
            if not self._count:
                return None
            newest = int(self._stamps[(self._count - 1) % self.capacity])
            oldest = int(self._stamps[0 if self._count <= self.capacity else self._count % self.capacity])
        return oldest, newest

    def latest(self) -> tuple[int, FloatArray] | None:
        """The newest ``(stamp_ns, q)`` (a copy), or None."""
        with self._lock:
            if not self._count:
                return None
            i = (self._count - 1) % self.capacity
            return int(self._stamps[i]), self._q[i].copy()

    def _neighbours(self, t_ns: int) -> tuple[int, FloatArray, int, FloatArray]:
        """The samples (a, b) to interpolate (t in [a, b]) or extrapolate (t > b, a before b) at ``t_ns``."""
        with self._lock:
            count = self._count
            if count == 0:
                raise HistoryError("no joint state yet")
            size = min(count, self.capacity)
            start = 0 if count <= self.capacity else count % self.capacity
            order = np.concatenate([self._stamps[start:size], self._stamps[:start]]) if start else self._stamps[:size]
            oldest, newest = int(order[0]), int(order[-1])
            if t_ns < oldest:
                raise HistoryError(
                    f"t={t_ns} ns is {(oldest - t_ns) / 1e6:.1f} ms older than the history's oldest state (window {(newest - oldest) / 1e6:.0f} ms)"
                )
            if t_ns > newest + self.max_extrapolation_ns:
                raise HistoryError(
                    f"t={t_ns} ns is {(t_ns - newest) / 1e6:.1f} ms newer than the newest joint state "
                    f"(at most {self.max_extrapolation_ns / 1e6:.0f} ms is extrapolated)"
                )
            if size == 1:
                i = start % self.capacity
                return int(self._stamps[i]), self._q[i].copy(), int(self._stamps[i]), self._q[i].copy()
            k = int(np.searchsorted(order, t_ns, side="left"))  # order[k-1] < t <= order[k]
            k = min(max(k, 1), size - 1)
            ia, ib = (start + k - 1) % self.capacity, (start + k) % self.capacity
            return int(self._stamps[ia]), self._q[ia].copy(), int(self._stamps[ib]), self._q[ib].copy()

    def positions_at(self, t_ns: int) -> FloatArray:
        """Joint positions at ``t_ns``, linear between the neighbouring samples.

        Raises:
            HistoryError: see :meth:`orientation_at`.
        """
        ta, qa, tb, qb = self._checked_neighbours(t_ns)
        if tb == ta:
            return qb
        s = (t_ns - ta) / (tb - ta)
        return qa + s * (qb - qa)

    def _checked_neighbours(self, t_ns: int) -> tuple[int, FloatArray, int, FloatArray]:
        ta, qa, tb, qb = self._neighbours(int(t_ns))
        if tb - ta > self.max_gap_ns:
            raise HistoryError(
                f"a {(tb - ta) / 1e6:.0f} ms gap in the joint states around t={t_ns} ns (at most {self.max_gap_ns / 1e6:.0f} ms is interpolated)"
            )
        if ta == tb and t_ns != tb:
            raise HistoryError(f"one joint state only, at {tb} ns; cannot extrapolate to {t_ns} ns")
        return ta, qa, tb, qb

    def frame_quaternion(self, q: ArrayLike, frame: str | None = None) -> FloatArray:
        """Orientation ``(x, y, z, w)`` of ``frame`` (default: this history's frame) at joint positions ``q``."""
        with self._fk_lock:
            R = self._fk.frame_transform(q, frame or self.frame)[:3, :3]
        return matrix_to_quaternion(R)

    def orientation_at(self, t_ns: int, frame: str | None = None) -> OrientationAt:
        """Orientation of ``frame`` (default: the head camera) in the base frame at ``t_ns``.

        FK at the two neighbouring samples, then slerp (beyond the newest
        sample, up to ``max_extrapolation_s``, the same geodesic continued).

        Raises:
            HistoryError: empty; ``t_ns`` older than the oldest sample, or newer
                than the newest by more than ``max_extrapolation_s``; or the two
                neighbours more than ``max_gap_s`` apart.
        """
        t_ns = int(t_ns)
        ta, qa, tb, qb = self._checked_neighbours(t_ns)
        quat_b = self.frame_quaternion(qb, frame)
        if t_ns == tb or ta == tb:
            return OrientationAt(quat_b, t_ns, 0)
        quat_a = self.frame_quaternion(qa, frame)
        s = (t_ns - ta) / (tb - ta)
        return OrientationAt(quaternion_slerp(quat_a, quat_b, s), t_ns, max(0, t_ns - tb))

    def head_camera_orientation_at(self, t_ns: int) -> FloatArray:
        """Quaternion ``(x, y, z, w)`` of the head camera (``frames.head_camera``, REP-103 axes) at ``t_ns``.

        Raises:
            HistoryError: see :meth:`orientation_at`.
        """
        return self.orientation_at(t_ns, self.description.frames.head_camera).quaternion

    def latest_orientation(self, frame: str | None = None) -> tuple[int, FloatArray] | None:
        """``(stamp_ns, quaternion)`` of ``frame`` at the newest sample, or None when empty."""
        latest = self.latest()
        if latest is None:
            return None
        return latest[0], self.frame_quaternion(latest[1], frame)

    def optical_in_frame(self) -> FloatArray:
        """Rotation (3, 3) of the head camera's optical frame (z forward, x right, y down) in the head-camera frame.

        A fixed mount; read from the description at its rest pose.
        """
        f = self.description.frames
        with self._fk_lock:
            self._fk.update(self.description.rest)
            R_cam = self._fk.transform(f.head_camera)[:3, :3]
            R_opt = self._fk.transform(f.head_camera_optical)[:3, :3]
        return R_cam.T @ R_opt

    def joints_moving_frame(self, frame: str | None = None) -> list[int]:
        """Indices of the joints whose motion turns ``frame`` (default: this history's frame), found by FK probing at rest."""
        d = self.description
        base = self.frame_quaternion(d.rest, frame)
        out = []
        for i in range(d.n_joints):
            q = np.array(d.rest, dtype=np.float64)
            q[i] += 0.1 if q[i] + 0.1 <= d.upper[i] else -0.1
            moved = self.frame_quaternion(q, frame)
            if 1.0 - abs(float(np.dot(base, moved))) > 1e-9:
                out.append(i)
        return out
