"""Robot description, frame conventions, whole-body IK (Placo) and joint smoothing (Ruckig).

Pure computation: no I/O beyond reading the description, no threads, no
clock, and no import of any other teleop-rt part.
"""

from kinematics.description import FrameNames, RobotDescription, load_description
from kinematics.errors import DescriptionError, InvalidTargetError, KinematicsError
from kinematics.ik import IKConfig, IKResult, TaskResiduals, WholeBodyIK
from kinematics.smoothing import JointSmoother, SmootherConfig, SmootherOutput
from kinematics.targets import BodyTargets, EyeParams, Pose

__all__ = [
    "BodyTargets",
    "DescriptionError",
    "EyeParams",
    "FrameNames",
    "IKConfig",
    "IKResult",
    "InvalidTargetError",
    "JointSmoother",
    "KinematicsError",
    "Pose",
    "RobotDescription",
    "SmootherConfig",
    "SmootherOutput",
    "TaskResiduals",
    "WholeBodyIK",
    "load_description",
]
