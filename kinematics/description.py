"""The robot description: URDF + joint groups, limits and named frames.

This is the one place that knows joint names and their order. Every other
part asks a :class:`RobotDescription` for indices instead of hard-coding
them. A lab uses its own robot by writing its own TOML file (see
``kinematics/robot/robot.toml``) that names its URDF, frames and groups.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from kinematics.errors import DescriptionError

DEFAULT_DESCRIPTION_PATH = Path(__file__).resolve().parent / "robot" / "robot.toml"

#: Groups every teleop-rt robot must have; a lab's robot may add more.
REQUIRED_GROUPS = ("torso", "left_arm", "right_arm", "neck", "ears")


@dataclass(frozen=True)
class FrameNames:
    """Names of the frames the runtime uses, as spelled in the URDF."""

    left_end_effector: str
    right_end_effector: str
    head: str  # the frame whose orientation the operator's head drives
    head_camera: str  # REP-103 axes (x forward)
    head_camera_optical: str  # optical axes (z forward, x right, y down)
    face_screen: str  # plane of the eye display


def _readonly(values: list[float]) -> NDArray[np.float64]:
    arr = np.array(values, dtype=np.float64)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class RobotDescription:
    """Joint groups, per-joint limits and frames of one robot.

    Arrays are indexed in the canonical joint order :attr:`joint_names`
    (the groups concatenated in the order the TOML lists them).
    """

    name: str
    urdf_path: Path
    collision_pairs_path: Path | None
    base_frame: str
    frames: FrameNames
    groups: Mapping[str, tuple[str, ...]]
    joint_names: tuple[str, ...]
    lower: NDArray[np.float64]  # [rad] position limits
    upper: NDArray[np.float64]  # [rad]
    velocity: NDArray[np.float64]  # [rad/s]
    acceleration: NDArray[np.float64]  # [rad/s^2]
    jerk: NDArray[np.float64]  # [rad/s^3]
    rest: NDArray[np.float64]  # [rad] comfortable posture, IK regularisation target
    _index: Mapping[str, int] = field(repr=False, compare=False, default_factory=dict)

    @property
    def n_joints(self) -> int:
        """Number of actuated joints."""
        return len(self.joint_names)

    def index(self, joint: str) -> int:
        """Position of ``joint`` in the canonical order.

        Raises:
            DescriptionError: unknown joint.
        """
        try:
            return self._index[joint]
        except KeyError:
            raise DescriptionError(f"unknown joint {joint!r}") from None

    def group_indices(self, group: str) -> NDArray[np.intp]:
        """Indices of a group's joints in the canonical order.

        Raises:
            DescriptionError: unknown group.
        """
        if group not in self.groups:
            raise DescriptionError(f"unknown joint group {group!r}; known: {sorted(self.groups)}")
        return np.array([self._index[j] for j in self.groups[group]], dtype=np.intp)

    def within_limits(self, q: NDArray[np.float64], tolerance: float = 1e-9) -> bool:
        """True where every joint of ``q`` lies within its position limits."""
        return bool((q >= self.lower - tolerance).all() and (q <= self.upper + tolerance).all())


def load_description(path: str | Path | None = None) -> RobotDescription:
    """Load a robot description TOML (default: the bundled teleop-rt robot).

    Position and velocity limits are read from the URDF and may only be
    tightened by the TOML; acceleration and jerk come from the TOML.

    Raises:
        DescriptionError: missing file, unknown joints/frames, overlapping or
            incomplete groups, non-positive limits, rest pose out of limits.
    """
    toml_path = Path(path) if path is not None else DEFAULT_DESCRIPTION_PATH
    try:
        spec = tomllib.loads(toml_path.read_text())
    except FileNotFoundError:
        raise DescriptionError(f"robot description not found: {toml_path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise DescriptionError(f"{toml_path}: invalid TOML: {exc}") from None
    root = toml_path.parent
    robot = _section(spec, "robot", toml_path)
    urdf_path = (root / _string(robot, "urdf", toml_path)).resolve()
    pairs = robot.get("collision_pairs")
    pairs_path = (root / str(pairs)).resolve() if pairs else None
    if pairs_path is not None and not pairs_path.is_file():
        raise DescriptionError(f"{toml_path}: collision pairs file not found: {pairs_path}")

    urdf_joints, urdf_frames = _read_urdf(urdf_path)
    base_frame = _string(robot, "base_frame", toml_path)
    frames_spec = _section(spec, "frames", toml_path)
    try:
        frames = FrameNames(**{k: str(v) for k, v in frames_spec.items()})
    except TypeError as exc:
        raise DescriptionError(f"{toml_path}: [frames]: {exc}") from None
    for frame in (base_frame, *vars(frames).values()):
        if frame not in urdf_frames:
            raise DescriptionError(f"{toml_path}: frame {frame!r} is not in {urdf_path.name}")

    groups_spec = _section(spec, "groups", toml_path)
    groups: dict[str, tuple[str, ...]] = {}
    joint_names: list[str] = []
    for group, joints in groups_spec.items():
        if not isinstance(joints, list) or not all(isinstance(j, str) for j in joints) or not joints:
            raise DescriptionError(f"{toml_path}: group {group!r} must be a non-empty list of joint names")
        for joint in joints:
            if joint not in urdf_joints:
                raise DescriptionError(f"{toml_path}: group {group!r}: joint {joint!r} is not a 1-DoF joint of the URDF")
            if joint in joint_names:
                raise DescriptionError(f"{toml_path}: joint {joint!r} appears in two groups")
            joint_names.append(joint)
        groups[group] = tuple(joints)
    missing_groups = [g for g in REQUIRED_GROUPS if g not in groups]
    if missing_groups:
        raise DescriptionError(f"{toml_path}: missing joint groups {missing_groups}")
    ungrouped = sorted(set(urdf_joints) - set(joint_names))
    if ungrouped:
        raise DescriptionError(f"{toml_path}: actuated URDF joints in no group: {ungrouped}")

    limits = spec.get("limits", {})
    group_limits = limits.get("groups", {})
    joint_limits = limits.get("joints", {})
    lower, upper, vel, acc, jerk = [], [], [], [], []
    for group, joints in groups.items():
        glim = group_limits.get(group, {})
        for joint in joints:
            jlim = {**glim, **joint_limits.get(joint, {})}
            lo, hi, vmax = urdf_joints[joint]
            lo = max(lo, float(jlim.get("lower", lo)))
            hi = min(hi, float(jlim.get("upper", hi)))
            vmax = min(vmax, float(jlim.get("velocity", vmax)))
            if "acceleration" not in jlim or "jerk" not in jlim:
                raise DescriptionError(f"{toml_path}: joint {joint!r} (group {group!r}) needs acceleration and jerk limits")
            a, j = float(jlim["acceleration"]), float(jlim["jerk"])
            for label, value in (("velocity", vmax), ("acceleration", a), ("jerk", j)):
                if not (math.isfinite(value) and value > 0):
                    raise DescriptionError(f"{toml_path}: joint {joint!r}: {label} limit must be > 0, got {value}")
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise DescriptionError(f"{toml_path}: joint {joint!r}: bad position limits [{lo}, {hi}]")
            lower.append(lo)
            upper.append(hi)
            vel.append(vmax)
            acc.append(a)
            jerk.append(j)

    rest_spec = spec.get("rest", {})
    unknown_rest = sorted(set(rest_spec) - set(joint_names))
    if unknown_rest:
        raise DescriptionError(f"{toml_path}: [rest] names unknown joints {unknown_rest}")
    rest = [float(rest_spec.get(j, 0.0)) for j in joint_names]
    for name, value, lo, hi in zip(joint_names, rest, lower, upper):
        if not lo <= value <= hi:
            raise DescriptionError(f"{toml_path}: rest position of {name!r} ({value}) is outside [{lo}, {hi}]")

    return RobotDescription(
        name=urdf_path.stem,
        urdf_path=urdf_path,
        collision_pairs_path=pairs_path,
        base_frame=base_frame,
        frames=frames,
        groups=MappingProxyType(groups),
        joint_names=tuple(joint_names),
        lower=_readonly(lower),
        upper=_readonly(upper),
        velocity=_readonly(vel),
        acceleration=_readonly(acc),
        jerk=_readonly(jerk),
        rest=_readonly(rest),
        _index=MappingProxyType({j: i for i, j in enumerate(joint_names)}),
    )


def _section(spec: dict[str, Any], name: str, path: Path) -> dict[str, Any]:
    value = spec.get(name)
    if not isinstance(value, dict):
        raise DescriptionError(f"{path}: missing [{name}] section")
    return value


def _string(section: dict[str, Any], key: str, path: Path) -> str:
    value = section.get(key)
    if not isinstance(value, str) or not value:
        raise DescriptionError(f"{path}: missing string {key!r}")
    return value


def _read_urdf(urdf_path: Path) -> tuple[dict[str, tuple[float, float, float]], set[str]]:
    """1-DoF joints ``name -> (lower, upper, velocity)`` and all frame names of a URDF."""
    import pinocchio as pin  # heavy import, kept local to the loader

    if not urdf_path.is_file():
        raise DescriptionError(f"URDF not found: {urdf_path}")
    try:
        model = pin.buildModelFromUrdf(str(urdf_path))
    except (RuntimeError, ValueError) as exc:
        raise DescriptionError(f"{urdf_path}: cannot parse URDF: {exc}") from None
    joints: dict[str, tuple[float, float, float]] = {}
    for jid in range(1, model.njoints):
        joint = model.joints[jid]
        name = model.names[jid]
        if joint.nq != 1 or joint.nv != 1:
            raise DescriptionError(
                f"{urdf_path}: joint {name!r} has nq={joint.nq}, nv={joint.nv}; "
                "write continuous joints as revolute with +-2*pi limits (Placo needs nq == nv)"
            )
        qi, vi = joint.idx_q, joint.idx_v
        joints[name] = (
            float(model.lowerPositionLimit[qi]),
            float(model.upperPositionLimit[qi]),
            float(model.velocityLimit[vi]),
        )
    frames = {f.name for f in model.frames}
    return joints, frames
