"""The MuJoCo stand-in as its own process behind Zenoh, for benchmarks: ``python -m drivers sim`` plus a connected backend.

Used by ``measure loop --backend zenoh`` and ``measure chain --backend
zenoh``: the stand-in steps and renders in its own process, so the
runtime's process holds only the loop, the link and the video stream.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

from kinematics.robot_interface import RobotBackend

if TYPE_CHECKING:
    from drivers.backend import ZenohBackend
    from drivers.testing import DriverProcess

#: (driver port) -> a context giving the port the runtime connects to (e.g. a netem proxy in front)
PortProxy = Callable[[int], AbstractContextManager[int]]


@contextmanager
def standin_process(
    seed: int = 0,
    robot: Path | None = None,
    render: bool = True,
    camera_fps: float = 30.0,
    proxy: PortProxy | None = None,
    cameras: tuple[str, ...] = ("head",),
) -> Iterator[tuple[DriverProcess, ZenohBackend]]:
    """Start ``python -m drivers sim`` on a free loopback port and yield (the process, a ZenohBackend for it, not connected).

    ``cameras``: what the stand-in renders and streams when ``render`` (the demo adds ``overview``); the backend's
    ``config.connect[0]`` is the endpoint other processes (the demo's composer) connect to.

    Stops the process (SIGTERM, then SIGKILL) on exit.

    Raises:
        RuntimeError: the driver did not get ready.
    """
    from teleop_rt.standin import StandInProcess

    standin = StandInProcess(seed, robot, cameras if render else (), camera_fps)
    standin.start()
    try:
        if proxy is None:
            yield standin.process, standin.backend
        else:
            with proxy(standin.port) as connect_port:
                yield standin.process, standin.backend_via(connect_port)
    finally:
        standin.stop()


def wait_alive(backend: RobotBackend, timeout_s: float, failed: Callable[[], object] = lambda: None) -> None:
    """Block until ``backend`` has a joint state and every component is alive.

    A built-in operator asks to engage with its first samples only: they must find the robot alive.

    Raises:
        RuntimeError: not within ``timeout_s``, or ``failed()`` returned something (e.g. the loop's error).
    """
    deadline = time.monotonic() + timeout_s
    while backend.read_state() is None or not all(h.alive for h in backend.health()):
        error = failed()
        if error is not None or time.monotonic() > deadline:
            raise RuntimeError(f"the robot backend never came alive: {error or backend.health()}")
        time.sleep(0.02)
