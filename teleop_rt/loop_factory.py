"""Composes a :class:`~teleop_rt.loop.ControlLoop` from its parts: the IK and smoother for its period, its observers.

The loop builds none of its parts (it is given them); this is the one place
that knows which IK and smoother a loop at ``rate_hz`` takes, so the runtime,
replay, evaluation and tests build the same loop.
"""

from __future__ import annotations

from collections.abc import Sequence

from kinematics.description import RobotDescription
from kinematics.ik import IKConfig, WholeBodyIK
from kinematics.robot_interface import RobotBackend
from kinematics.smoothing import JointSmoother, SmootherConfig
from teleop_rt.loop import ControlLoop, LoopConfig, StatusSink
from teleop_rt.observers import TickObserver
from teleop_rt.sources import TargetSource
from teleop_rt.telemetry import LatencyTelemetry
from teleop_rt.timing import Clock


def build_loop(
    description: RobotDescription,
    backend: RobotBackend,
    source: TargetSource,
    config: LoopConfig | None = None,
    clock: Clock | None = None,
    status_sink: StatusSink | None = None,
    observers: Sequence[TickObserver] | None = None,
) -> ControlLoop:
    """A control loop with a fresh IK and smoother stepping one period of ``config.rate_hz``.

    Args:
        description, backend, source, config, clock, status_sink: as :class:`ControlLoop` takes them.
        observers: the loop's tick observers; None: one fresh :class:`LatencyTelemetry` (the loop's latency
            status fields), as every runtime loop carries it.

    Raises:
        ValueError: an invalid ``config`` (from the IK or smoother config it implies).
    """
    cfg = config or LoopConfig()
    dt = 1.0 / cfg.rate_hz
    ik = WholeBodyIK(description, IKConfig(dt=dt))
    smoother = JointSmoother(description, SmootherConfig(dt=dt))
    chosen: Sequence[TickObserver] = (LatencyTelemetry(),) if observers is None else observers
    return ControlLoop(description, backend, source, ik, smoother, cfg, clock=clock, status_sink=status_sink, observers=chosen)
