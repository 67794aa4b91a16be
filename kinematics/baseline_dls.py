"""Baseline for the IK benchmark: damped-least-squares IK on the two arms.

This is how many open teleoperation stacks retarget: per arm, one
Jacobian-pseudo-inverse step per tick toward the hand target, with a
damping term for singularities, then clipping to velocity and position
limits. No posture task, no self-collision, no neck or torso. It exists to
be measured beside :class:`~kinematics.ik.WholeBodyIK` on the same targets.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinematics.description import RobotDescription
from kinematics.fk import ForwardKinematics

FloatArray = NDArray[np.float64]


class DampedLeastSquaresIK:
    """Two independent 7-DoF DLS solvers (left and right arm) on Pinocchio."""

    def __init__(self, description: RobotDescription, dt: float = 1.0 / 120.0, damping: float = 0.05, gain: float = 1.0) -> None:
        """Args:
        description: the robot.
        dt: control period [s]; a step moves at most ``v_max * dt``.
        damping: DLS damping lambda (the usual 0.01-0.1 range).
        gain: fraction of the task error corrected per step.
        """
        self._fk = ForwardKinematics(description)
        self.description = description
        self.dt, self.damping, self.gain = dt, damping, gain
        frames = description.frames
        self._arms = (
            (description.group_indices("left_arm"), self._fk.frame_id(frames.left_end_effector)),
            (description.group_indices("right_arm"), self._fk.frame_id(frames.right_end_effector)),
        )
        self.q = np.array(description.rest, dtype=np.float64)

    def reset(self, q: ArrayLike) -> None:
        """Set the configuration (n_joints,) [rad]."""
        self.q = np.array(q, dtype=np.float64)

    def solve(self, T_left: FloatArray, T_right: FloatArray) -> FloatArray:
        """One step toward the two hand targets (4, 4) in the base frame; returns q (n_joints,)."""
        pin = self._fk._pin
        model, data = self._fk.model, self._fk.data
        q_full = self._fk._q
        q_full[self._fk.q_index] = self.q
        pin.computeJointJacobians(model, data, q_full)
        pin.updateFramePlacements(model, data)
        d = self.description
        for (idx, fid), T_target in zip(self._arms, (T_left, T_right)):
            oMf = data.oMf[fid]
            error = np.empty(6)
            error[:3] = T_target[:3, 3] - oMf.translation
            error[3:] = pin.log3(T_target[:3, :3] @ oMf.rotation.T)
            J = pin.getFrameJacobian(model, data, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
            J_arm = J[:, self._fk.q_index[idx] - 0]  # fixed-base model: idx_v == idx_q
            JJt = J_arm @ J_arm.T + (self.damping**2) * np.eye(6)
            dq = J_arm.T @ np.linalg.solve(JJt, self.gain * error)
            step = d.velocity[idx] * self.dt
            self.q[idx] = np.clip(self.q[idx] + np.clip(dq, -step, step), d.lower[idx], d.upper[idx])
        return self.q.copy()
