"""Exception hierarchy of :mod:`sim_backend`: one root, itself a :class:`BackendError`.

The root derives from the backend contract's ``BackendError`` so the control
loop, which only knows the contract, catches every failure of the stand-in
the same way it catches a Zenoh driver's.
"""

from __future__ import annotations

from kinematics.robot_interface import BackendError


class SimBackendError(BackendError):
    """Root of every error raised by :mod:`sim_backend`."""


class SimConfigError(SimBackendError, ValueError):
    """A configuration value is out of range or inconsistent.

    Attributes:
        field: name of the offending field, e.g. ``"mouse.max_speed"``.
    """

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field


class SceneError(SimBackendError):
    """The MuJoCo scene cannot be built from the robot description."""


class InvalidCommandError(SimBackendError, ValueError):
    """A command or expression is malformed (wrong type, shape, or non-finite); nothing was changed.

    Attributes:
        field: the offending field, e.g. ``"command.position"``.
    """

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field


class NotConnectedError(SimBackendError):
    """The call needs a connected backend (or the other stepping mode)."""


class RenderError(SimBackendError):
    """Offscreen rendering failed (no OpenGL context, wrong thread, unknown camera)."""
