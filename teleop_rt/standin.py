"""The MuJoCo stand-in as a process of its own (``python -m drivers sim``) and the Zenoh backend that drives it.

The runtime's ``backend="standin"``, the demo's process layout and the
benchmarks' separate conditions use it: physics, rendering and JPEG
encoding happen in the child, so the control loop's process shares its
interpreter lock with none of them. The child never outlives its parent
(:func:`drivers.testing.exit_with_parent`).
"""

from __future__ import annotations

from pathlib import Path

from drivers.backend import ZenohBackend, ZenohBackendConfig
from drivers.realtime import RealtimeSettings
from drivers.testing import DriverProcess, free_port
from kinematics.description import load_description
from teleop_rt.process_realtime import ChildRealtime


class StandInProcess:
    """A ``python -m drivers sim`` child on a free loopback port, and a (not connected) ZenohBackend for it."""

    def __init__(
        self,
        seed: int = 0,
        robot: Path | None = None,
        cameras: tuple[str, ...] = ("head",),
        camera_fps: float = 30.0,
        realtime: RealtimeSettings | None = None,
    ) -> None:
        """``cameras``: () renders none. ``realtime``: the child's own scheduling, applied by it (None: the
        stand-in's default of teleop_rt.process_realtime)."""
        realtime = ChildRealtime().standin if realtime is None else realtime
        self.robot = robot
        self.port = free_port()
        args = ["--realtime", realtime.spec(), "sim", "--listen", f"tcp/127.0.0.1:{self.port}", "--seed", str(seed)]
        args += ["--cameras", ",".join(cameras), "--camera-fps", f"{camera_fps:g}"] if cameras else ["--cameras", "none"]
        if robot is not None:
            args += ["--robot", str(Path(robot).resolve())]  # the child runs in the repository root, not our cwd
        self.process = DriverProcess(args)
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.backend = self.backend_via(self.port)

    def backend_via(
        self, port: int, also_connect: tuple[str, ...] = (), drivers: tuple[str, ...] = ("sim",), images: bool = True
    ) -> ZenohBackend:
        """A (not connected) backend for this stand-in that connects to ``port`` (its own, or a proxy's in front of it).

        ``also_connect``: more endpoints (the video process's); ``drivers``: the liveliness tokens it requires;
        ``images``: subscribe to the camera frames (False where the video process streams them).
        """
        connect = (f"tcp/127.0.0.1:{port}", *also_connect)
        config = ZenohBackendConfig(connect=connect, drivers=drivers, velocity_feedforward=True, images=images)
        return ZenohBackend(load_description(self.robot), config)

    def start(self) -> StandInProcess:
        """Start the child and wait for its ready line.

        Raises:
            RuntimeError: it did not get ready.
        """
        self.process.start()
        return self

    def stop(self) -> None:
        """SIGTERM, then SIGKILL if it does not stop."""
        self.process.terminate()
