"""Head-rotation compensation of the virtual screen: the math, pure (no I/O, no threads).

Conventions (written down once; docs/video_stream.md repeats them for clients):

* Quaternions are ``(x, y, z, w)``, Hamilton product, ``q_a * q_b`` applies
  ``q_b`` first; a quaternion ``q_B_X`` rotates vectors of frame ``X`` into
  frame ``B``. Robot frames follow REP-103 (x forward, y left, z up); ``B``
  is the robot base frame.
* ``q_robot`` (``R_B_C``): the robot's head camera frame
  (``frames.head_camera``, x along the viewing direction, z up) in the base
  frame **at the frame's capture time**, interpolated from the joint-state
  history (:mod:`video.history`).
* ``q_operator`` (``R_B_H*``): the operator's head orientation mapped into
  the robot frame, i.e. the orientation the operator commands for the
  robot's head frame (``BodyTargets.head_orientation``: neutral head pose ->
  the robot head at rest). For the bundled robot the head and head-camera
  frames coincide at rest, so "where the operator looks" and "where the
  camera would look if the neck were instantaneous" are the same rotation.
* The rotation difference

      q_diff = q_operator^-1 * q_robot          (R_diff = R_B_H*^T  R_B_C)

  is the robot camera at capture **seen from the operator's head**, in the
  head's own axes (x forward, y left, z up). When the neck keeps up,
  ``q_diff`` is the identity.
* The client makes the screen a child of its head (eye centre) with local
  rotation ``q_diff``; in world terms ``q_screen = q_head * q_diff``. With
  the head pose of the very sample the server used (``operator_seq``), that
  places the screen at exactly ``q_robot`` in the operator's world: aligned
  with the robot's real viewing direction at capture, however far the neck
  lags (:func:`screen_orientation`).
* A head-locked screen (what other open systems do) sits at ``q_head``: it is
  off by the whole angle of ``q_diff`` (the neck's lag), :func:`angle_deg`.

Comfort (:class:`ScreenCompensator`): the screen's orientation in the robot
frame (the measured ``q_robot``) is slew-limited to a rate above anything
the neck can do (so it is exact while the robot moves normally, and a
glitch, a dropped frame or a recovering fault becomes a bounded-speed turn,
never a jump); when the robot orientation at capture is unknown, the last
screen orientation is held; ``q_diff`` is bounded to ``max_correction_deg``
so the screen never leaves the operator's view.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinematics.robot_interface import CameraIntrinsics
from kinematics.rotations import normalize_quaternion, quaternion_conjugate, quaternion_multiply, quaternion_slerp
from video.errors import VideoConfigError

FloatArray = NDArray[np.float64]
IDENTITY: FloatArray = np.array([0.0, 0.0, 0.0, 1.0])
IDENTITY.setflags(write=False)


def rotation_difference(q_operator: ArrayLike, q_robot: ArrayLike) -> FloatArray:
    """``q_diff = q_operator^-1 * q_robot``: the robot camera seen from the operator's head (``w >= 0``)."""
    q = quaternion_multiply(quaternion_conjugate(normalize_quaternion(q_operator, "q_operator")), normalize_quaternion(q_robot, "q_robot"))
    return normalize_quaternion(q, "q_diff")


def screen_orientation(q_head: ArrayLike, q_diff: ArrayLike) -> FloatArray:
    """Where a client puts its screen: ``q_head * q_diff`` (same frame as ``q_head``)."""
    q = quaternion_multiply(normalize_quaternion(q_head, "q_head"), normalize_quaternion(q_diff, "q_diff"))
    return normalize_quaternion(q, "q_screen")


def rotation_angle(q: ArrayLike) -> float:
    """Angle [rad] in ``[0, pi]`` of the rotation ``q``."""
    qn = normalize_quaternion(q)
    return 2.0 * math.acos(min(1.0, abs(float(qn[3]))))


def angle_deg(a: ArrayLike, b: ArrayLike) -> float:
    """Angle [deg] between two orientations (the rotation taking one to the other)."""
    qa, qb = normalize_quaternion(a, "a"), normalize_quaternion(b, "b")
    return math.degrees(2.0 * math.acos(min(1.0, abs(float(np.dot(qa, qb))))))


def rms(values: ArrayLike) -> float:
    """Root mean square (nan for no values)."""
    arr = np.asarray(values, dtype=np.float64)
    return float(np.sqrt(np.mean(arr * arr))) if arr.size else float("nan")


def clamp_rotation(q: ArrayLike, max_angle_rad: float) -> tuple[FloatArray, bool]:
    """``q`` with its angle limited to ``max_angle_rad`` about the same axis; and whether it was limited."""
    qn = normalize_quaternion(q)
    angle = 2.0 * math.acos(min(1.0, float(qn[3])))
    if angle <= max_angle_rad:
        return qn, False
    axis = qn[:3] / np.linalg.norm(qn[:3])
    half = 0.5 * max_angle_rad
    return np.array([*(axis * math.sin(half)), math.cos(half)]), True


def slew(q_from: ArrayLike, q_to: ArrayLike, max_step_rad: float) -> tuple[FloatArray, bool]:
    """Move from ``q_from`` toward ``q_to`` by at most ``max_step_rad`` (geodesic); and whether it was limited."""
    qa, qb = normalize_quaternion(q_from, "q_from"), normalize_quaternion(q_to, "q_to")
    angle = 2.0 * math.acos(min(1.0, abs(float(np.dot(qa, qb)))))
    if angle <= max_step_rad or angle < 1e-12:
        return qb, False
    return quaternion_slerp(qa, qb, max_step_rad / angle), True


@dataclass(frozen=True)
class ScreenQuad:
    """Size and placement of the screen in its own frame (REP-103 axes: x toward the image, y left, z up).

    Attributes:
        width_m, height_m: the image's extent at ``distance_m`` (it then subtends the camera's field of view).
        centre_m: (3,) the image centre's position; off the x axis when the principal point is off-centre.
    """

    width_m: float
    height_m: float
    centre_m: FloatArray
    distance_m: float


def screen_quad(intrinsics: CameraIntrinsics, distance_m: float = 2.0) -> ScreenQuad:
    """The quad on which a frame's image subtends exactly the camera's field of view.

    Pixel ``(u, v)`` (centre-of-pixel integer coordinates, OpenCV's) lies at
    ``distance * (1, -(u - cx) / fx, -(v - cy) / fy)`` in the screen frame, so
    the quad is ``distance * w / fx`` wide and ``distance * h / fy`` high.
    """
    k = intrinsics
    d = float(distance_m)
    u_mid, v_mid = 0.5 * (k.width - 1), 0.5 * (k.height - 1)
    centre = np.array([d, -d * (u_mid - k.cx) / k.fx, -d * (v_mid - k.cy) / k.fy])
    return ScreenQuad(width_m=d * k.width / k.fx, height_m=d * k.height / k.fy, centre_m=centre, distance_m=d)


@dataclass(frozen=True)
class ComfortConfig:
    """Bounds of the correction.

    Attributes:
        max_correction_deg: largest ``q_diff`` angle sent; beyond it the screen stays at this angle
            from the operator's forward direction (a lagging neck at 1.5 rad/s builds up ~25 deg
            against a fast head turn, so 60 never limits normal work).
        max_screen_rate_deg_s: fastest the screen may turn in the robot frame; None: 1.5x the
            fastest the head camera can turn with every joint that moves it at its velocity limit.
        resync_after_s: after a pause of the frames this long the screen goes straight to the
            measured orientation (the client showed no new frame meanwhile, so nothing jumps
            under the operator's eyes).
    """

    max_correction_deg: float = 60.0
    max_screen_rate_deg_s: float | None = None
    resync_after_s: float = 1.0

    def __post_init__(self) -> None:
        if not (isinstance(self.max_correction_deg, (int, float)) and 0 < self.max_correction_deg <= 180):
            raise VideoConfigError("max_correction_deg", f"must be in (0, 180], got {self.max_correction_deg!r}")
        rate = self.max_screen_rate_deg_s
        if rate is not None and not (isinstance(rate, (int, float)) and math.isfinite(rate) and rate > 0):
            raise VideoConfigError("max_screen_rate_deg_s", f"must be a finite number > 0 or None, got {rate!r}")
        if not (isinstance(self.resync_after_s, (int, float)) and self.resync_after_s > 0):
            raise VideoConfigError("resync_after_s", f"must be > 0, got {self.resync_after_s!r}")


@dataclass(frozen=True)
class Correction:
    """What the compensator says for one frame.

    Attributes:
        q_robot: robot head camera at capture used for the screen (the measured one, or the held one).
        q_screen: the screen's orientation in the robot frame after the rate limit.
        q_operator: the operator head orientation used.
        q_diff: ``q_operator^-1 * q_screen``, bounded: what the client places its screen by.
        raw_angle_deg: angle between the operator's head and the measured robot camera, before any limiting
            (the head-locked error of this frame).
        rate_limited, angle_limited: a bound acted on this frame.
        orientation_held: the robot orientation at capture was unknown; the last screen orientation is kept.
        no_operator: no operator head orientation known; ``q_operator`` is the screen's (``q_diff`` identity).
    """

    q_robot: FloatArray
    q_screen: FloatArray
    q_operator: FloatArray
    q_diff: FloatArray
    raw_angle_deg: float
    rate_limited: bool = False
    angle_limited: bool = False
    orientation_held: bool = False
    no_operator: bool = False


class ScreenCompensator:
    """Turns (robot camera at capture, operator head) into a bounded, rate-limited screen correction.

    One instance per stream, called in capture order (the streamer never goes back in time).
    """

    def __init__(self, config: ComfortConfig | None = None, max_camera_rate_rad_s: float = math.radians(150.0)) -> None:
        """Args:
        config: the bounds.
        max_camera_rate_rad_s: fastest the robot's head camera can turn (used when
            ``config.max_screen_rate_deg_s`` is None: the limit is 1.5x this).
        """
        self.config = config or ComfortConfig()
        rate = self.config.max_screen_rate_deg_s
        self.max_rate_rad_s = math.radians(rate) if rate is not None else 1.5 * float(max_camera_rate_rad_s)
        self.max_correction_rad = math.radians(self.config.max_correction_deg)
        self._resync_ns = int(self.config.resync_after_s * 1e9)
        self._screen: FloatArray | None = None
        self._robot: FloatArray | None = None
        self._operator: FloatArray | None = None
        self._last_ns: int | None = None

    def reset(self) -> None:
        """Forget the screen (the next frame sets it directly)."""
        self._screen = self._robot = self._operator = None
        self._last_ns = None

    def update(self, capture_ns: int, q_robot: ArrayLike | None, q_operator: ArrayLike | None) -> Correction:
        """The correction of the frame captured at ``capture_ns``.

        Args:
            capture_ns: the frame's capture time [ns]; not older than the previous call's.
            q_robot: robot head camera at capture (None: unknown, e.g. a gap in the joint states).
            q_operator: operator head mapped into the robot frame (None: none known; the last one is reused).
        """
        dt_ns = None if self._last_ns is None else max(0, int(capture_ns) - self._last_ns)
        self._last_ns = int(capture_ns) if self._last_ns is None else max(self._last_ns, int(capture_ns))
        rate_limited = held = False
        screen: FloatArray | None
        if q_robot is not None:
            measured = normalize_quaternion(q_robot, "q_robot")
            if self._screen is None or dt_ns is None or dt_ns > self._resync_ns:
                screen = measured
            else:
                screen, rate_limited = slew(self._screen, measured, self.max_rate_rad_s * dt_ns * 1e-9)
            self._robot = measured
        else:
            held = True
            screen = self._screen
        if q_operator is not None:
            self._operator = normalize_quaternion(q_operator, "q_operator")
        operator = self._operator
        no_operator = operator is None
        if screen is None:  # nothing known about the robot: head-locked is all one can do
            screen = operator if operator is not None else IDENTITY.copy()
        if operator is None:
            operator = screen
        self._screen = screen
        robot = self._robot if self._robot is not None else screen
        diff, angle_limited = clamp_rotation(rotation_difference(operator, screen), self.max_correction_rad)
        raw = angle_deg(operator, robot)
        return Correction(
            q_robot=robot,
            q_screen=screen,
            q_operator=operator,
            q_diff=diff,
            raw_angle_deg=raw,
            rate_limited=rate_limited,
            angle_limited=angle_limited,
            orientation_held=held,
            no_operator=no_operator,
        )
