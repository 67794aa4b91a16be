"""Frame and rotation conventions, in one place.

Conventions:
    * Robot frames follow ROS REP-103: x forward, y left, z up, right-handed.
    * Quaternions are stored ``(x, y, z, w)`` (scalar last, as ROS and Unity do).
    * Rotation matrices act on column vectors: ``p_a = R_a_b @ p_b``.
    * The 6D rotation representation (Zhou et al., CVPR 2019) is the first two
      columns of the matrix, concatenated: ``(r11, r21, r31, r12, r22, r32)``.
    * Unity (the headset app) is left-handed, x right, y up, z forward. The
      conversion from Unity to robot frames lives here and nowhere else.

All functions are pure and accept a single rotation; they validate their
input and raise :class:`~kinematics.errors.InvalidTargetError` on bad input.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinematics.errors import InvalidTargetError

FloatArray = NDArray[np.float64]

# Basis change Unity -> robot: robot x = Unity z, robot y = -Unity x, robot z = Unity y.
# det = -1: it also flips handedness.
UNITY_TO_ROBOT: FloatArray = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
UNITY_TO_ROBOT.setflags(write=False)

_QUAT_NORM_TOLERANCE = 0.1  # |q| outside [0.9, 1.1] is a malformed quaternion, not rounding
_FLOAT64 = np.dtype(np.float64)  # numpy's one native float64 descriptor: an identity test, not a dtype comparison

#: A 3 x 3 matrix as nine Python floats, row by row: the tick's rotations (teleop_rt.retarget) are composed on these.
Rows = tuple[float, float, float, float, float, float, float, float, float]


def as_vector(value: ArrayLike, size: int, field: str = "value") -> FloatArray:
    """Return ``value`` as a finite float64 vector of length ``size``.

    Raises:
        InvalidTargetError: wrong shape, wrong type or non-finite entries.
    """
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidTargetError(field, f"not numeric ({exc})") from None
    if arr.shape != (size,):
        raise InvalidTargetError(field, f"expected shape ({size},), got {arr.shape}")
    # The sum of a few floats is finite unless one is NaN or inf (or it overflows, when the exact check below decides):
    # several times cheaper than np.isfinite on a small vector, and this runs a dozen times per retargeted sample.
    if not math.isfinite(sum(arr.tolist())) and not np.isfinite(arr).all():
        raise InvalidTargetError(field, "contains NaN or inf")
    return arr


def as_floats(value: ArrayLike, size: int, field: str = "value") -> list[float]:
    """``as_vector(value, size, field).tolist()``, without making an array when ``value`` is already floats.

    A float64 vector, or a tuple or list of Python floats, is checked as it is: paced at the loop's rate every
    numpy call starts cold (tens of microseconds each on the project's VM), and the tick validates a dozen vectors.

    Raises:
        InvalidTargetError: as :func:`as_vector`.
    """
    values: list[float] = []
    if isinstance(value, np.ndarray):
        if value.dtype is _FLOAT64 and value.ndim == 1:
            values = value.tolist()
    elif isinstance(value, (tuple, list)) and all(type(v) is float for v in value):
        values = list(value)
    if len(values) != size:
        return as_vector(value, size, field).tolist()  # anything else, and the errors, as before
    if not math.isfinite(sum(values)) and not all(math.isfinite(v) for v in values):
        raise InvalidTargetError(field, "contains NaN or inf")
    return values


def unit_quaternion(x: float, y: float, z: float, w: float, field: str = "quaternion") -> tuple[float, float, float, float]:
    """The finite quaternion ``(x, y, z, w)`` normalised with ``w >= 0``, on Python floats.

    Raises:
        InvalidTargetError: its norm is far from 1.
    """
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if abs(norm - 1.0) > _QUAT_NORM_TOLERANCE:
        raise InvalidTargetError(field, f"quaternion norm {norm:.3g} is not ~1")
    if w < 0:
        norm = -norm
    return x / norm, y / norm, z / norm, w / norm


def _unit_quaternion(q: ArrayLike, field: str) -> tuple[float, float, float, float]:
    """``q`` validated and normalised with ``w >= 0``, as Python floats.

    The loop calls the functions below several times per tick; arithmetic on
    four Python floats costs a fraction of the same on a (4,) array.
    """
    x, y, z, w = as_floats(q, 4, field)
    return unit_quaternion(x, y, z, w, field)


def normalize_quaternion(q: ArrayLike, field: str = "quaternion") -> FloatArray:
    """Return the unit quaternion ``(x, y, z, w)`` of ``q``, with ``w >= 0``.

    Raises:
        InvalidTargetError: non-finite, wrong shape, or norm far from 1.
    """
    return np.array(_unit_quaternion(q, field))


def quaternion_to_matrix(q: ArrayLike) -> FloatArray:
    """Rotation matrix (3, 3) of a quaternion ``(x, y, z, w)``."""
    m = quaternion_to_rows(q)
    return np.array((m[0:3], m[3:6], m[6:9]))


def quaternion_to_rows(q: ArrayLike) -> Rows:
    """:func:`quaternion_to_matrix` as nine Python floats, row by row."""
    x, y, z, w = _unit_quaternion(q, "quaternion")
    return (
        1 - 2 * (y * y + z * z),
        2 * (x * y - z * w),
        2 * (x * z + y * w),
        2 * (x * y + z * w),
        1 - 2 * (x * x + z * z),
        2 * (y * z - x * w),
        2 * (x * z - y * w),
        2 * (y * z + x * w),
        1 - 2 * (x * x + y * y),
    )


def rows_multiply(a: Rows, b: Rows) -> Rows:
    """``a @ b`` of two 3 x 3 matrices given as rows (:data:`Rows`)."""
    a0, a1, a2, a3, a4, a5, a6, a7, a8 = a
    b0, b1, b2, b3, b4, b5, b6, b7, b8 = b
    return (
        a0 * b0 + a1 * b3 + a2 * b6,
        a0 * b1 + a1 * b4 + a2 * b7,
        a0 * b2 + a1 * b5 + a2 * b8,
        a3 * b0 + a4 * b3 + a5 * b6,
        a3 * b1 + a4 * b4 + a5 * b7,
        a3 * b2 + a4 * b5 + a5 * b8,
        a6 * b0 + a7 * b3 + a8 * b6,
        a6 * b1 + a7 * b4 + a8 * b7,
        a6 * b2 + a7 * b5 + a8 * b8,
    )


def rows_transposed(a: Rows) -> Rows:
    """The transpose of a 3 x 3 matrix given as rows."""
    return (a[0], a[3], a[6], a[1], a[4], a[7], a[2], a[5], a[8])


def rows_apply(a: Rows, v: Sequence[float]) -> tuple[float, float, float]:
    """``a @ v`` for a 3 x 3 matrix given as rows and a 3-vector."""
    x, y, z = v
    return (a[0] * x + a[1] * y + a[2] * z, a[3] * x + a[4] * y + a[5] * z, a[6] * x + a[7] * y + a[8] * z)


def as_rows(R: ArrayLike) -> Rows:
    """A (3, 3) matrix as nine Python floats, row by row (not checked: see :func:`rows_to_quaternion`)."""
    (a, b, c), (d, e, f), (g, h, i) = np.asarray(R, dtype=np.float64).tolist()
    return (a, b, c, d, e, f, g, h, i)


def rows_to_quaternion(m: Rows, field: str = "rotation") -> tuple[float, float, float, float]:
    """:func:`matrix_to_quaternion` of a matrix given as rows, as Python floats.

    Raises:
        InvalidTargetError: not a finite proper rotation (orthonormal, det +1).
    """
    _require_rotation(m, field)
    return _shepperd(m)


def matrix_to_quaternion(R: ArrayLike) -> FloatArray:
    """Quaternion ``(x, y, z, w)`` with ``w >= 0`` of a rotation matrix (3, 3).

    Raises:
        InvalidTargetError: not a finite proper rotation (orthonormal, det +1).
    """
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = _checked_rotation(R)[1]
    return np.array(_shepperd((m00, m01, m02, m10, m11, m12, m20, m21, m22)))


def _shepperd(m: Rows) -> tuple[float, float, float, float]:
    """The unit quaternion with ``w >= 0`` of a proper rotation given as rows."""
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = m
    trace = m00 + m11 + m22
    # Shepperd's method: pick the largest diagonal term for numerical stability.
    if trace > 0:
        s = 2.0 * math.sqrt(trace + 1.0)
        x, y, z, w = (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s, 0.25 * s
    elif m00 > m11 and m00 > m22:
        s = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        x, y, z, w = 0.25 * s, (m01 + m10) / s, (m02 + m20) / s, (m21 - m12) / s
    elif m11 > m22:
        s = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        x, y, z, w = (m01 + m10) / s, 0.25 * s, (m12 + m21) / s, (m02 - m20) / s
    else:
        s = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
        x, y, z, w = (m02 + m20) / s, (m12 + m21) / s, 0.25 * s, (m10 - m01) / s
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if w < 0:
        norm = -norm
    return x / norm, y / norm, z / norm, w / norm


def _as_rotation_matrix(R: ArrayLike, field: str = "rotation") -> FloatArray:
    return _checked_rotation(R, field)[0]


def _checked_rotation(R: ArrayLike, field: str = "rotation") -> tuple[FloatArray, list[list[float]]]:
    """A finite proper rotation matrix (3, 3), and its rows as Python floats.

    Raises:
        InvalidTargetError: not numeric, wrong shape, non-finite, not orthonormal or det -1.
    """
    try:
        m = np.asarray(R, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidTargetError(field, f"not numeric ({exc})") from None
    if m.shape != (3, 3):
        raise InvalidTargetError(field, f"expected shape (3, 3), got {m.shape}")
    rows: list[list[float]] = m.tolist()
    (a, b, c), (d, e, f), (g, h, i) = rows
    _require_rotation((a, b, c, d, e, f, g, h, i), field)
    return m, rows


def _require_rotation(m: Rows, field: str) -> None:
    """Raises InvalidTargetError unless ``m`` (rows) is a finite proper rotation."""
    a, b, c, d, e, f, g, h, i = m
    if not all(math.isfinite(v) for v in m):
        raise InvalidTargetError(field, "contains NaN or inf")
    # Orthonormal (|R^T R - I| <= 1e-6 entrywise) with det +1, written out on
    # floats: np.allclose / np.linalg.det cost tens of us per call, and this
    # runs several times per retargeted sample.
    gram = (
        a * a + d * d + g * g - 1.0,
        b * b + e * e + h * h - 1.0,
        c * c + f * f + i * i - 1.0,
        a * b + d * e + g * h,
        a * c + d * f + g * i,
        b * c + e * f + h * i,
    )
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    if max(abs(v) for v in gram) > 1e-6 or det < 0:
        raise InvalidTargetError(field, "not a proper rotation matrix")


def quaternion_multiply(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """Hamilton product ``a * b`` (apply ``b`` first, then ``a``), both ``(x, y, z, w)``."""
    ax, ay, az, aw = as_vector(a, 4, "a")
    bx, by, bz, bw = as_vector(b, 4, "b")
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def quaternion_conjugate(q: ArrayLike) -> FloatArray:
    """Inverse of a unit quaternion ``(x, y, z, w)``."""
    x, y, z, w = as_vector(q, 4, "q")
    return np.array([-x, -y, -z, w])


def quaternion_angle(a: ArrayLike, b: ArrayLike) -> float:
    """Angle [rad] of the rotation between two unit quaternions, in ``[0, pi]``."""
    qa = normalize_quaternion(a, "a")
    qb = normalize_quaternion(b, "b")
    dot = min(1.0, abs(float(np.dot(qa, qb))))
    return 2.0 * math.acos(dot)


def quaternion_slerp(a: ArrayLike, b: ArrayLike, t: float) -> FloatArray:
    """Spherical interpolation from ``a`` (t = 0) to ``b`` (t = 1) along the short arc."""
    qa = normalize_quaternion(a, "a")
    qb = normalize_quaternion(b, "b")
    dot = float(np.dot(qa, qb))
    if dot < 0.0:
        qb, dot = -qb, -dot
    if dot > 0.9995:  # nearly parallel: lerp is exact enough and avoids 0/0
        q = qa + t * (qb - qa)
    else:
        theta = math.acos(dot)
        q = (math.sin((1 - t) * theta) * qa + math.sin(t * theta) * qb) / math.sin(theta)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def axis_angle_to_quaternion(axis: ArrayLike, angle: float) -> FloatArray:
    """Quaternion ``(x, y, z, w)`` of a rotation by ``angle`` [rad] about ``axis``."""
    a = as_vector(axis, 3, "axis")
    n = float(np.linalg.norm(a))
    if n < 1e-12:
        raise InvalidTargetError("axis", "zero-length axis")
    if not math.isfinite(angle):
        raise InvalidTargetError("angle", "not finite")
    s = math.sin(angle / 2.0) / n
    q = np.array([a[0] * s, a[1] * s, a[2] * s, math.cos(angle / 2.0)])
    return -q if q[3] < 0 else q


def rpy_to_matrix(roll: float, pitch: float, yaw: float) -> FloatArray:
    """URDF fixed-axis roll-pitch-yaw [rad] to a matrix: ``Rz(yaw) @ Ry(pitch) @ Rx(roll)``."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def matrix_to_rotation_6d(R: ArrayLike) -> FloatArray:
    """6D representation (6,) of a rotation matrix: its first two columns."""
    m = _as_rotation_matrix(R)
    return np.concatenate([m[:, 0], m[:, 1]])


def rotation_6d_to_matrix(r6: ArrayLike) -> FloatArray:
    """Rotation matrix (3, 3) from a 6D representation, by Gram-Schmidt.

    Any two non-parallel 3-vectors give a valid rotation, which is why a
    network can regress the 6D form freely.

    Raises:
        InvalidTargetError: non-finite input or (nearly) parallel columns.
    """
    v = as_vector(r6, 6, "rotation_6d")
    a, b = v[:3], v[3:]
    na = float(np.linalg.norm(a))
    if na < 1e-9:
        raise InvalidTargetError("rotation_6d", "first column is zero")
    x = a / na
    b = b - float(np.dot(x, b)) * x
    nb = float(np.linalg.norm(b))
    if nb < 1e-9:
        raise InvalidTargetError("rotation_6d", "columns are parallel")
    y = b / nb
    return np.column_stack([x, y, np.cross(x, y)])


def quaternion_to_rotation_6d(q: ArrayLike) -> FloatArray:
    """6D representation (6,) of a quaternion ``(x, y, z, w)``."""
    return matrix_to_rotation_6d(quaternion_to_matrix(q))


def rotation_6d_to_quaternion(r6: ArrayLike) -> FloatArray:
    """Quaternion ``(x, y, z, w)`` of a 6D representation."""
    return matrix_to_quaternion(rotation_6d_to_matrix(r6))


def pose_to_matrix(position: ArrayLike, quaternion: ArrayLike) -> FloatArray:
    """Homogeneous transform (4, 4) from a position [m] and a quaternion ``(x, y, z, w)``."""
    x, y, z, w = _unit_quaternion(quaternion, "quaternion")
    px, py, pz = as_vector(position, 3, "position").tolist()
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w), px],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w), py],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y), pz],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def unity_position_to_robot(p_unity: ArrayLike) -> FloatArray:
    """A Unity position or direction (x right, y up, z forward) in robot axes (x fwd, y left, z up)."""
    return UNITY_TO_ROBOT @ as_vector(p_unity, 3, "unity_position")


def unity_quaternion_to_robot(q_unity: ArrayLike) -> FloatArray:
    """A Unity (left-handed) rotation quaternion ``(x, y, z, w)`` expressed in robot axes.

    The result ``q`` satisfies ``R(q) = M @ R(q_unity) @ M.T`` with ``M`` =
    :data:`UNITY_TO_ROBOT`. Because ``M`` is a reflection, the rotation axis maps
    to ``M @ v`` and the angle changes sign: ``q = (-M @ v, w)``.
    """
    q = normalize_quaternion(q_unity, "unity_rotation")
    v = UNITY_TO_ROBOT @ q[:3]
    out = np.array([-v[0], -v[1], -v[2], q[3]])
    return -out if out[3] < 0 else out


def robot_position_to_unity(p_robot: ArrayLike) -> FloatArray:
    """Inverse of :func:`unity_position_to_robot`."""
    return UNITY_TO_ROBOT.T @ as_vector(p_robot, 3, "robot_position")


def robot_quaternion_to_unity(q_robot: ArrayLike) -> FloatArray:
    """Inverse of :func:`unity_quaternion_to_robot`: ``R(q_unity) = M.T @ R(q_robot) @ M``."""
    q = normalize_quaternion(q_robot, "robot_rotation")
    v = UNITY_TO_ROBOT.T @ q[:3]
    out = np.array([-v[0], -v[1], -v[2], q[3]])
    return -out if out[3] < 0 else out


# WebXR reference spaces are right-handed, x right, y up, z toward the viewer
# (the viewer looks along -z); Unity (the v1 wire frame) is the same with z
# forward. Mirroring z is conjugation by a half turn about z for rotations, so
# it maps products to products. The JS twin is teleop_rt/webxr/static/js/convert.js.


def webxr_position_to_unity(p_webxr: ArrayLike) -> FloatArray:
    """A WebXR position (x right, y up, z backward) in the v1 wire's Unity axes (z forward)."""
    p = as_vector(p_webxr, 3, "webxr_position")
    return np.array([p[0], p[1], -p[2]])


def webxr_quaternion_to_unity(q_webxr: ArrayLike) -> FloatArray:
    """A WebXR orientation ``(x, y, z, w)`` in Unity axes: ``R_unity = S R_webxr S`` with ``S = diag(1, 1, -1)``.

    Component-wise ``(-x, -y, z, w)``. Normalised; the sign is kept as given so
    a client's quaternion stream stays continuous.
    """
    q = as_vector(q_webxr, 4, "webxr_rotation")
    n = float(np.linalg.norm(q))
    if abs(n - 1.0) > _QUAT_NORM_TOLERANCE:
        raise InvalidTargetError("webxr_rotation", f"norm {n:.3f} is not close to 1")
    return np.array([-q[0], -q[1], q[2], q[3]]) / n
