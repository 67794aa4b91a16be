"""Forward kinematics on Pinocchio, stateless from the caller's view.

Used wherever a frame pose is needed for a joint vector that is not the
IK's own state: the head-camera orientation at a frame's capture time, the
observation rows of a recording, the benchmark's tracking error.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinematics.description import RobotDescription
from kinematics.errors import DescriptionError, InvalidTargetError

FloatArray = NDArray[np.float64]


class ForwardKinematics:
    """Frame poses of the robot for given joint positions (description order)."""

    def __init__(self, description: RobotDescription) -> None:
        """Build the Pinocchio model of ``description``'s URDF.

        Raises:
            DescriptionError: the URDF cannot be parsed.
        """
        import pinocchio as pin

        self._pin = pin
        self.description = description
        try:
            self.model = pin.buildModelFromUrdf(str(description.urdf_path))
        except (RuntimeError, ValueError) as exc:
            raise DescriptionError(f"cannot parse {description.urdf_path}: {exc}") from None
        self.data = self.model.createData()
        self.q_index = np.array([self.model.joints[self.model.getJointId(n)].idx_q for n in description.joint_names], dtype=np.intp)
        self._q = pin.neutral(self.model)
        self._frame_ids: dict[str, int] = {}

    def frame_id(self, frame: str) -> int:
        """Pinocchio frame index of ``frame``.

        Raises:
            DescriptionError: unknown frame.
        """
        fid = self._frame_ids.get(frame)
        if fid is None:
            if not self.model.existFrame(frame):
                raise DescriptionError(f"unknown frame {frame!r}")
            fid = self.model.getFrameId(frame)
            self._frame_ids[frame] = fid
        return fid

    def update(self, q: ArrayLike) -> None:
        """Compute every frame placement for ``q`` (n_joints,) [rad].

        Raises:
            InvalidTargetError: wrong shape or non-finite.
        """
        arr = np.asarray(q, dtype=np.float64)
        if arr.shape != (self.description.n_joints,) or not np.isfinite(arr).all():
            raise InvalidTargetError("q", f"expected {self.description.n_joints} finite joint positions")
        self._q[self.q_index] = arr
        self._pin.framesForwardKinematics(self.model, self.data, self._q)

    def transform(self, frame: str) -> FloatArray:
        """``T_base_frame`` (4, 4) at the configuration of the last :meth:`update`."""
        return np.array(self.data.oMf[self.frame_id(frame)].homogeneous)

    def frame_transform(self, q: ArrayLike, frame: str) -> FloatArray:
        """``T_base_frame`` (4, 4) of ``frame`` at joint positions ``q``."""
        self.update(q)
        return self.transform(frame)
