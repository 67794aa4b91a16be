"""Exception hierarchy of the kinematics package: one root, subclasses carry evidence."""

from __future__ import annotations


class KinematicsError(Exception):
    """Root of every error raised by :mod:`kinematics`."""


class DescriptionError(KinematicsError):
    """The robot description (URDF + TOML) is inconsistent or incomplete."""


class InvalidTargetError(KinematicsError, ValueError):
    """A target (pose, quaternion, joint vector) is malformed, non-finite or out of range.

    Attributes:
        field: dotted name of the offending field, e.g. ``"left_hand.position"``.
    """

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
