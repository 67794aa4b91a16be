"""The one robot backend contract (DESIGN.md, "One robot backend contract").

The control loop talks to :class:`RobotBackend`; it is implemented by the
in-process MuJoCo stand-in (``sim_backend``) and by the Zenoh-connected
drivers (``drivers``). The loop cannot tell them apart. The contract lives
here, beside the robot description, because both implementations and the
loop depend on ``kinematics`` and nothing else is below them.

All times are ``time.monotonic_ns()`` of the process that uses the backend.
Arrays are in the description's canonical joint order.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from kinematics.description import RobotDescription
from kinematics.targets import EyeParams, Pose

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class JointState:
    """Measured joint state.

    Attributes:
        stamp_ns: monotonic time of the measurement.
        position: (n,) [rad].
        velocity: (n,) [rad/s].
    """

    stamp_ns: int
    position: FloatArray
    velocity: FloatArray


@dataclass(frozen=True)
class JointCommand:
    """A position command with velocity feed-forward for every joint.

    Backends that drive joint groups separately (one ros2_control
    controller per group) split it with ``description.group_indices``.

    Attributes:
        stamp_ns: monotonic time the command was computed.
        position: (n,) [rad], inside the position limits.
        velocity: (n,) [rad/s] feed-forward, inside the velocity limits.
        effective_ns: the sender's monotonic time at which the joints should be at ``position`` (the control
            loop: its tick + one period, the time the smoother's output refers to); None: on arrival. Drivers
            follow commands by these times (:class:`kinematics.command_follower.CommandFollower`).
    """

    stamp_ns: int
    position: FloatArray
    velocity: FloatArray
    effective_ns: int | None = None


@dataclass(frozen=True)
class Expression:
    """What the eye display shows."""

    left_eye: EyeParams = field(default_factory=EyeParams)
    right_eye: EyeParams = field(default_factory=EyeParams)


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole model of a camera (no distortion), pixels."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def matrix(self) -> FloatArray:
        """K (3, 3)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class CameraFrame:
    """One image with its capture time.

    Attributes:
        stamp_ns: monotonic capture time.
        image: (height, width, 3) uint8, RGB.
        camera: camera name ("head" for the head camera).
        intrinsics: the pinhole model of the image.
        frame_id: increasing per camera; gaps are dropped frames.
    """

    stamp_ns: int
    image: NDArray[np.uint8]
    camera: str
    intrinsics: CameraIntrinsics
    frame_id: int


@dataclass(frozen=True)
class ComponentHealth:
    """Liveness of one backend component (a driver, the physics thread, a camera)."""

    name: str
    alive: bool
    detail: str = ""


class CommandAck(NamedTuple):
    """How far a backend's joint states acknowledge its commands (the Zenoh drivers echo each command's seq in their states).

    A NamedTuple, not a frozen dataclass: the loop reads one every tick, and it is built in half the time.

    Attributes:
        sent_seq: sequence number of the last command sent (the Zenoh backend numbers from the realtime clock's microseconds at connect).
        acked_seq: highest command seq acknowledged by a received joint state (0: none yet).
        acked_ns: monotonic receive time of the state that raised ``acked_seq`` (0: none yet).
        acked_sent_ns: that state's send time on its sender's wire clock (0: unknown).
    """

    sent_seq: int
    acked_seq: int
    acked_ns: int
    acked_sent_ns: int


class BackendError(Exception):
    """Root of backend failures (connection lost, component dead, refused command)."""


@runtime_checkable
class RobotBackend(Protocol):
    """The interface the control loop drives; every call returns without waiting on I/O."""

    description: RobotDescription

    def connect(self) -> None:
        """Start the backend (threads, sessions); idempotent."""

    def disconnect(self) -> None:
        """Brake, then stop everything the backend started; idempotent, bounded in time."""

    @property
    def is_connected(self) -> bool:
        """True between :meth:`connect` and :meth:`disconnect`."""

    def read_state(self) -> JointState | None:
        """The newest joint state, or None before the first one arrives."""

    def send_command(self, command: JointCommand) -> JointCommand:
        """Send a command (latest wins); returns what was really sent, after clipping to limits.

        Raises:
            BackendError: not connected, or the command is malformed.
        """

    def set_expression(self, expression: Expression) -> None:
        """Show eye parameters on the face display (latest wins)."""

    def brake(self) -> None:
        """Hold position and brake within the limits until the next command."""

    def latest_frame(self, camera: str = "head") -> CameraFrame | None:
        """The newest frame of ``camera``, or None if there is none yet."""

    def target_pose(self) -> Pose | None:
        """Pose of the salient target (the mouse) in the base frame, if the backend knows it."""

    def health(self) -> list[ComponentHealth]:
        """Liveness of every component; any ``alive=False`` is a fault."""

    def command_ack(self) -> CommandAck | None:
        """How far the joint states acknowledge the commands sent, read without waiting.

        None: this backend applies commands directly and has nothing to
        acknowledge (the in-process stand-in); there is no command -> state hop.
        """
