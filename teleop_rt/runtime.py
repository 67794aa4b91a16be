"""The composition root: builds backend, operator link, source and loop from configuration.

``Runtime`` owns every thread it starts (backend threads through the
backend, the link's server thread, the loop thread) and stops them in
``finally`` order: loop (which brakes the robot), link, backend.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field
from pathlib import Path

from kinematics.description import RobotDescription, load_description
from kinematics.robot_interface import RobotBackend
from teleop_rt.loop import ControlLoop, LoopConfig
from teleop_rt.operator.server import OperatorLinkConfig, OperatorLinkServer
from teleop_rt.retarget import RetargetConfig, Retargeter
from teleop_rt.teleop_source import TeleopSource, TeleopSourceConfig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RuntimeConfig:
    """Everything ``teleop-rt serve`` needs."""

    robot: Path | None = None  # robot description TOML; None: the bundled robot
    backend: str = "sim"  # "sim": the in-process MuJoCo stand-in
    link: OperatorLinkConfig = field(default_factory=OperatorLinkConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    retarget: RetargetConfig = field(default_factory=RetargetConfig)
    teleop: TeleopSourceConfig = field(default_factory=TeleopSourceConfig)
    sim_seed: int = 0  # the mouse's path
    stream_cameras: tuple[str, ...] = ("head",)  # cameras the stand-in renders continuously


def build_backend(description: RobotDescription, config: RuntimeConfig) -> RobotBackend:
    """The robot backend named by ``config.backend``.

    Raises:
        ValueError: unknown backend name.
    """
    if config.backend == "sim":
        from dataclasses import replace

        from sim_backend import SimBackend, SimConfig

        sim = SimConfig(realtime=True, stream_cameras=config.stream_cameras)
        sim = replace(sim, mouse=replace(sim.mouse, seed=config.sim_seed))
        return SimBackend(description, sim)
    raise ValueError(f"unknown backend {config.backend!r}; available: sim (zenoh arrives with the drivers issue)")


class Runtime:
    """Backend + operator link + teleoperation source + control loop, started and stopped together."""

    def __init__(self, config: RuntimeConfig, backend: RobotBackend | None = None) -> None:
        self.config = config
        self.description = load_description(config.robot)
        self.backend = backend or build_backend(self.description, config)
        self.link = OperatorLinkServer(config.link)
        self.source = TeleopSource(self.link, Retargeter(self.description, config.retarget), config.teleop)
        self.loop = ControlLoop(self.description, self.backend, self.source, config.loop, status_sink=self.link.publish_status)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.loop_error: BaseException | None = None

    def start(self) -> Runtime:
        """Connect the backend, open the link, start the loop thread."""
        self.backend.connect()
        try:
            self.link.start()
        except OSError:
            self.backend.disconnect()
            raise
        self._thread = threading.Thread(target=self._run_loop, name="control-loop", daemon=True)
        self._thread.start()
        log.info("operator link on ws://%s:%d (legacy %s)", self.config.link.host, self.link.port, "on" if self.config.link.allow_legacy else "off")
        return self

    def _run_loop(self) -> None:
        try:
            self.loop.run(stop=self._stop)
        except BaseException as exc:  # reported by stop(); the loop has braked in its finally
            self.loop_error = exc
            log.exception("control loop died")

    def wait(self, duration_s: float | None = None) -> None:
        """Block until ``duration_s`` passes (None: until the loop stops)."""
        if self._thread is not None:
            self._thread.join(duration_s)

    def stop(self) -> None:
        """Stop the loop (it brakes), then the link, then the backend; bounded."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
        self.link.stop()
        self.backend.disconnect()

    def __enter__(self) -> Runtime:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
