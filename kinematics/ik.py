"""Whole-body differential IK on Placo, one solve per control tick.

Tasks (all soft, weighted) and constraints (hard):

* left/right end-effector frame tasks (position + orientation) toward
  :class:`~kinematics.targets.BodyTargets` poses;
* head-frame orientation task (the neck; translation is never asked for);
* ears joint task (the ears are set directly);
* posture task toward the description's rest pose, and a small
  regularisation, which resolve the redundancy of 7-DoF arms + torso;
* joint position limits, joint velocity limits over ``dt`` (one tick), and
  self-collision avoidance between the distal arm links, torso, head and
  base (pairs listed by the description).

The solver never raises out of :meth:`WholeBodyIK.solve`: a malformed target
or a Placo ``QPError`` keeps the last good solution and says why.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from kinematics.description import RobotDescription
from kinematics.errors import InvalidTargetError, KinematicsError
from kinematics.rotations import matrix_to_quaternion
from kinematics.targets import BodyTargets, Pose

FloatArray = NDArray[np.float64]

_LINEARISATION_ALLOWANCE = 0.003  # [m] see the self-collision constraint set-up


@dataclass(frozen=True)
class IKConfig:
    """Weights and constraints of the whole-body IK."""

    dt: float = 1.0 / 120.0  # [s] one control tick: velocity limits bound each step to v_max * dt
    hand_position_weight: float = 1.0  # [1/m]: the reference task
    hand_orientation_weight: float = 0.5  # [1/rad]: 1 mm of position trades ~2 mrad of orientation
    head_weight: float = 1.0  # the neck has its own joints, so this rarely competes
    ears_weight: float = 1.0  # ears are 1-DoF and independent: any positive weight is exact
    posture_weight: float = 1e-5  # weak pull to the rest pose: ~20 um of hand error at equilibrium
    regularization: float = 1e-5  # Tikhonov term on dq: keeps the QP well conditioned near singularities
    self_collision: bool = True
    self_collision_margin: float = 0.02  # [m] minimum distance kept between listed pairs (to ~0.5 mm)
    self_collision_trigger: float = 0.06  # [m] pairs closer than this enter the QP as constraints
    # Treat URDF collision cylinders as capsules of the same radius and axis
    # length: coal's capsule distance is closed-form (a cylinder's is GJK), which
    # cuts the self-collision cost by about a third, and a capsule covers its
    # cylinder (it only adds rounded caps), so the margin stays conservative.
    capsule_collisions: bool = True
    # Starting inside the margin (a measured state in collision, a lab robot
    # reset by hand) makes the hard constraint infeasible. With recovery on,
    # such a tick is re-solved with the constraint soft, which pushes the
    # pairs apart, instead of holding the robot stuck where it is.
    self_collision_recovery: bool = True
    self_collision_recovery_weight: float = 1e3  # soft weight while recovering: dominates every task

    def __post_init__(self) -> None:
        for name in ("dt", "hand_position_weight", "hand_orientation_weight", "head_weight", "ears_weight"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise KinematicsError(f"IKConfig.{name} must be > 0, got {value}")
        for name in ("posture_weight", "regularization", "self_collision_margin"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise KinematicsError(f"IKConfig.{name} must be >= 0, got {value}")
        if not self.self_collision_trigger > self.self_collision_margin:
            raise KinematicsError("IKConfig.self_collision_trigger must exceed self_collision_margin")


@dataclass(frozen=True)
class TaskResiduals:
    """Remaining task errors after a solve: [m] for positions, [rad] for rotations."""

    left_position: float
    left_orientation: float
    right_position: float
    right_orientation: float
    head_orientation: float


@dataclass(frozen=True)
class IKResult:
    """Outcome of one IK tick.

    Attributes:
        q: (n_joints,) joint positions [rad] in the description's order; the
            new solution, or the last good one when ``ok`` is False.
        ok: False when the tick's targets were refused or the QP failed.
        reason: when ``ok`` is False, why the last good solution is held;
            when ``ok`` is True, ``None`` or a note on how the solution was
            obtained (self-collision recovery).

    The task errors of ``q`` are :meth:`WholeBodyIK.residuals`, on request:
    three frame queries a tick that the loop does not read.
    """

    q: FloatArray
    ok: bool
    reason: str | None


@dataclass(frozen=True)
class _TaskTargets:
    """What the Placo tasks are set to for one tick."""

    left: FloatArray  # (4, 4) T_base_left_ee
    right: FloatArray  # (4, 4) T_base_right_ee
    head: FloatArray  # (3, 3) R_base_head
    ears: FloatArray  # (2,) [rad]


def _cylinders_to_capsules(collision_model: Any) -> None:  # a pinocchio.GeometryModel (untyped)
    import coal  # ships with Pinocchio (hpp-fcl's successor)

    for geometry_object in collision_model.geometryObjects:
        shape = geometry_object.geometry
        if isinstance(shape, coal.Cylinder):
            geometry_object.geometry = coal.Capsule(shape.radius, 2.0 * shape.halfLength)


def _rotation_angle(R_a: FloatArray, R_b: FloatArray) -> float:
    cos = (float(np.trace(R_a.T @ R_b)) - 1.0) / 2.0
    return math.acos(max(-1.0, min(1.0, cos)))


class WholeBodyIK:
    """Placo ``KinematicsSolver`` over the whole robot, stepped once per tick.

    The solver keeps its own configuration (the last solution) and integrates
    from it; call :meth:`reset` with the measured joint state at start-up or
    after a hold, so the IK starts where the robot is.
    """

    def __init__(self, description: RobotDescription, config: IKConfig | None = None) -> None:
        """Build the solver.

        Args:
            description: the robot; its URDF, frames, limits and rest pose.
            config: weights and constraints (defaults: :class:`IKConfig`).

        Raises:
            KinematicsError: Placo cannot load the robot.
        """
        import placo  # heavy native module: import where it is needed

        self.description = description
        self.config = config or IKConfig()
        d, cfg = description, self.config
        try:
            self._robot = placo.RobotWrapper(str(d.urdf_path))
        except RuntimeError as exc:
            raise KinematicsError(f"Placo cannot load {d.urdf_path}: {exc}") from None
        if d.collision_pairs_path is not None:
            self._robot.load_collision_pairs(str(d.collision_pairs_path))
        if cfg.self_collision and cfg.capsule_collisions:
            _cylinders_to_capsules(self._robot.collision_model)
        for i, name in enumerate(d.joint_names):
            self._robot.set_joint_limits(name, float(d.lower[i]), float(d.upper[i]))
            self._robot.set_velocity_limit(name, float(d.velocity[i]))
        # Placo's q has a 7-entry floating base first; map our joint order into it.
        self._q_index = np.array([self._robot.get_joint_offset(n) for n in d.joint_names], dtype=np.intp)

        solver = placo.KinematicsSolver(self._robot)
        solver.mask_fbase(True)
        solver.enable_joint_limits(True)
        solver.enable_velocity_limits(True)
        solver.dt = cfg.dt
        self._solver = solver
        f = d.frames
        self._left = solver.add_frame_task(f.left_end_effector, np.eye(4))
        self._left.configure("left_hand", "soft", cfg.hand_position_weight, cfg.hand_orientation_weight)
        self._right = solver.add_frame_task(f.right_end_effector, np.eye(4))
        self._right.configure("right_hand", "soft", cfg.hand_position_weight, cfg.hand_orientation_weight)
        self._head = solver.add_orientation_task(f.head, np.eye(3))
        self._head.configure("head", "soft", cfg.head_weight)
        self._ear_names = d.groups["ears"]
        self._ears = solver.add_joints_task()
        self._ears.configure("ears", "soft", cfg.ears_weight)
        # The neck is left out of the posture task: its three joints are fully
        # determined by the head orientation task, and pulling them to rest would
        # make the torso take a share of every head turn (swinging both arms).
        free = set(self._ear_names) | set(d.groups["neck"])
        self._posture = solver.add_joints_task()
        self._posture.set_joints({n: float(d.rest[i]) for i, n in enumerate(d.joint_names) if n not in free})
        self._posture.configure("posture", "soft", cfg.posture_weight)
        if cfg.regularization > 0:
            solver.add_regularization_task(cfg.regularization)
        if cfg.self_collision:
            collisions = solver.add_avoid_self_collisions_constraint()
            # Placo linearises distances over one tick; at full joint speed that
            # under-estimates the approach by up to ~2 mm, so ask for that much more.
            collisions.self_collisions_margin = cfg.self_collision_margin + _LINEARISATION_ALLOWANCE
            collisions.self_collisions_trigger = cfg.self_collision_trigger
            collisions.configure("self_collisions", "hard")
            self._collisions = collisions
        else:
            self._collisions = None

        # The last good solution and its task targets: a refused or failed tick
        # puts these back, and residuals are measured against them.
        self._good_q = np.array(d.rest, dtype=np.float64)
        self._good_tasks: _TaskTargets
        self.reset(self._good_q)

    # -- state ---------------------------------------------------------------

    @property
    def q(self) -> FloatArray:
        """Last good solution (n_joints,) [rad], a copy."""
        return self._good_q.copy()

    def reset(self, q: NDArray[np.float64] | None = None) -> None:
        """Set the solver's configuration (default: the rest pose).

        Raises:
            InvalidTargetError: ``q`` malformed, non-finite or out of limits.
        """
        d = self.description
        q_new = np.array(d.rest if q is None else q, dtype=np.float64)
        if q_new.shape != (d.n_joints,) or not np.isfinite(q_new).all():
            raise InvalidTargetError("q", f"expected {d.n_joints} finite joint positions")
        if not d.within_limits(q_new, tolerance=1e-6):
            raise InvalidTargetError("q", "joint positions outside the description's limits")
        q_new = np.clip(q_new, d.lower, d.upper)
        self._write_q(q_new)
        self._good_q = q_new
        # Re-anchor the task targets at the new configuration: a hand given as
        # ``None`` holds where the robot now is, not where it was before.
        f = d.frames
        self._good_tasks = _TaskTargets(
            left=self.frame_pose(f.left_end_effector),
            right=self.frame_pose(f.right_end_effector),
            head=self.frame_pose(f.head)[:3, :3],
            ears=q_new[d.group_indices("ears")].copy(),
        )
        self._apply(self._good_tasks)

    def _write_q(self, q: FloatArray) -> None:
        state = self._robot.state
        full = np.array(state.q)
        full[self._q_index] = q
        state.q = full
        self._robot.update_kinematics()

    def _read_q(self) -> FloatArray:
        return np.asarray(self._robot.state.q)[self._q_index].astype(np.float64)

    # -- kinematics queries --------------------------------------------------

    def frame_pose(self, frame: str) -> FloatArray:
        """``T_base_frame`` (4, 4) of a URDF frame at the last good solution."""
        return np.array(self._robot.get_T_world_frame(frame))

    def min_self_collision_distance(self) -> float:
        """Smallest distance [m] between listed collision pairs at the last good solution."""
        distances = self._robot.distances()
        return min((float(x.min_distance) for x in distances), default=math.inf)

    # -- the tick ------------------------------------------------------------

    def solve(self, targets: BodyTargets) -> IKResult:
        """One IK step toward ``targets``; never raises.

        Args:
            targets: this tick's targets. ``None`` hands keep their last target.

        Returns:
            The new solution, or the last good one with ``ok=False`` and a reason.
        """
        try:
            tasks = self._task_targets(targets)
        except (InvalidTargetError, TypeError, ValueError, AttributeError) as exc:
            return self._held(f"invalid targets: {exc}")
        self._apply(tasks)
        note: str | None = None
        try:
            self._solver.solve(True)
        except RuntimeError as exc:  # Placo reports infeasible/NaN problems as QPError
            if not self._may_recover():
                return self._held(f"IK solver failed: {exc}")
            try:
                self._solve_with_soft_collisions()
            except RuntimeError as exc2:
                return self._held(f"IK solver failed: {exc}; recovery failed: {exc2}")
            note = f"self-collision margin violated ({self.min_self_collision_distance():.3f} m); recovering with a soft constraint"
        self._robot.update_kinematics()
        q = self._read_q()
        if not np.isfinite(q).all():
            return self._held("IK produced a non-finite configuration")
        d = self.description
        # Placo's limits are inequality constraints of a QP solved to a tolerance;
        # clip the last micro-radians so the output is within limits by construction.
        q = np.clip(q, d.lower, d.upper)
        self._good_q = q
        self._good_tasks = tasks
        return IKResult(q=q.copy(), ok=True, reason=note)

    def _may_recover(self) -> bool:
        if self._collisions is None or not self.config.self_collision_recovery:
            return False
        self._write_q(self._good_q)  # Placo may have touched the state before failing
        return self.min_self_collision_distance() < self.config.self_collision_margin

    def _solve_with_soft_collisions(self) -> None:
        collisions = self._collisions
        if collisions is None:
            raise RuntimeError("self-collision constraint is disabled")
        collisions.configure("self_collisions", "soft", self.config.self_collision_recovery_weight)
        try:
            self._solver.solve(True)
        finally:
            collisions.configure("self_collisions", "hard")

    def _held(self, reason: str) -> IKResult:
        """Put back the last good configuration and task targets; report why."""
        self._write_q(self._good_q)
        self._apply(self._good_tasks)
        return IKResult(q=self._good_q.copy(), ok=False, reason=reason)

    def _task_targets(self, targets: BodyTargets) -> _TaskTargets:
        if not isinstance(targets, BodyTargets):
            raise InvalidTargetError("targets", f"expected BodyTargets, got {type(targets).__name__}")
        good = self._good_tasks
        left = self._target_matrix(targets.left_hand, good.left, "left_hand")
        right = self._target_matrix(targets.right_hand, good.right, "right_hand")
        head = targets.head_matrix
        ears = np.asarray(targets.ears, dtype=np.float64)
        if ears.shape != (2,) or not np.isfinite(ears).all() or head.shape != (3, 3) or not np.isfinite(head).all():
            raise InvalidTargetError("targets", "malformed head orientation or ears")
        return _TaskTargets(left=left, right=right, head=head, ears=ears)

    def _apply(self, tasks: _TaskTargets) -> None:
        self._left.T_world_frame = tasks.left
        self._right.T_world_frame = tasks.right
        self._head.R_world_frame = tasks.head
        self._ears.set_joint(self._ear_names[0], float(tasks.ears[0]))
        self._ears.set_joint(self._ear_names[1], float(tasks.ears[1]))

    @staticmethod
    def _target_matrix(pose: Pose | None, previous: FloatArray, name: str) -> FloatArray:
        if pose is None:  # hold: keep tracking the previous target, so the hand does not creep
            return previous
        if not isinstance(pose, Pose):
            raise InvalidTargetError(name, "expected Pose")
        T = pose.as_matrix()
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise InvalidTargetError(name, "non-finite pose")
        return T

    def residuals(self) -> TaskResiduals:
        """Task errors of the last good solution against its targets (the last solve's, or the held ones after a refusal)."""
        f = self.description.frames
        T_l = np.array(self._robot.get_T_world_frame(f.left_end_effector))
        T_r = np.array(self._robot.get_T_world_frame(f.right_end_effector))
        R_h = np.array(self._robot.get_T_world_frame(f.head))[:3, :3]
        L, R, H = self._good_tasks.left, self._good_tasks.right, self._good_tasks.head
        return TaskResiduals(
            left_position=float(np.linalg.norm(T_l[:3, 3] - L[:3, 3])),
            left_orientation=_rotation_angle(T_l[:3, :3], L[:3, :3]),
            right_position=float(np.linalg.norm(T_r[:3, 3] - R[:3, 3])),
            right_orientation=_rotation_angle(T_r[:3, :3], R[:3, :3]),
            head_orientation=_rotation_angle(R_h, H),
        )


def hand_pose_of(ik: WholeBodyIK, side: str) -> Pose:
    """Current end-effector pose of ``side`` ("left" or "right") at the IK's last good solution."""
    frame = ik.description.frames.left_end_effector if side == "left" else ik.description.frames.right_end_effector
    T = ik.frame_pose(frame)
    return Pose.make(T[:3, 3], matrix_to_quaternion(T[:3, :3]), f"{side}_hand")
