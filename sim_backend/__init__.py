"""The MuJoCo stand-in robot behind the robot backend contract (DESIGN.md).

The scene is built from the same robot description as the IK: the URDF with
its static links kept as bodies, a position servo per description joint, a
head camera at the head-camera frame, eyes on the face screen, a table and a
mouse prop that scurries over it on a seeded random path.
:class:`SimBackend` steps it in real time beside the control loop (or in
lock-step for tests), reports joint state with timestamps and the mouse
pose, renders the head camera offscreen, and implements
:class:`kinematics.robot_interface.RobotBackend`, so the loop cannot tell it
from the Zenoh drivers.

Headless rendering: ``MUJOCO_GL`` defaults to ``egl`` and ``LP_NUM_THREADS``
to ``1`` (software GL on one thread), set here with ``os.environ.setdefault``
before anything of MuJoCo is imported. Depends on ``kinematics``, MuJoCo and
numpy only: it knows nothing of Zenoh or WebSockets.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")

from sim_backend.backend import PHYSICS_COMPONENT, RENDER_COMPONENT, SimBackend, SimConfig  # noqa: E402
from sim_backend.errors import (  # noqa: E402
    InvalidCommandError,
    NotConnectedError,
    RenderError,
    SceneError,
    SimBackendError,
    SimConfigError,
)
from sim_backend.eyes import EyeGeoms, EyeLayout, GeomPlacement, eye_geoms  # noqa: E402
from sim_backend.mouse import MouseConfig, MouseState, MouseTrajectory  # noqa: E402
from sim_backend.render import HeadlessRenderer, camera_intrinsics  # noqa: E402
from sim_backend.scene import (  # noqa: E402
    CAMERAS,
    FACE_CAMERA,
    HEAD_CAMERA,
    OVERVIEW_CAMERA,
    SceneConfig,
    SceneIds,
    ServoGains,
    SimScene,
    build_model,
    build_scene,
)

__all__ = [
    "CAMERAS",
    "FACE_CAMERA",
    "HEAD_CAMERA",
    "OVERVIEW_CAMERA",
    "PHYSICS_COMPONENT",
    "RENDER_COMPONENT",
    "EyeGeoms",
    "EyeLayout",
    "GeomPlacement",
    "HeadlessRenderer",
    "InvalidCommandError",
    "MouseConfig",
    "MouseState",
    "MouseTrajectory",
    "NotConnectedError",
    "RenderError",
    "SceneConfig",
    "SceneError",
    "SceneIds",
    "ServoGains",
    "SimBackend",
    "SimBackendError",
    "SimConfig",
    "SimConfigError",
    "SimScene",
    "build_model",
    "build_scene",
    "camera_intrinsics",
    "eye_geoms",
]
