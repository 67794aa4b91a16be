"""Observers of the control loop's tick: the one place telemetry and the benchmarks' probes hear about ticks.

The loop calls every observer's :meth:`TickObserver.on_tick` once per tick,
on the loop thread, after the command went to the backend (inside the tick's
``backend_io`` time, so what observers cost is measured with the tick). It
hands them one :class:`TickRecord` that it allocates once and rewrites every
tick (STYLE.md: allocate once, update in place in the hot loop): an observer
copies what it keeps during the call. The loop has an 8.33 ms period and
sub-millisecond budgets: an observer does a few stores, never I/O, never a
wait on a lock held by slow work.

Every observer also contributes to the loop's status message (a few times a
second, off the hot path) with :meth:`TickObserver.status_fields`; one with
nothing to show returns an empty dict.
"""

from __future__ import annotations

from typing import Protocol

from kinematics.robot_interface import CommandAck
from teleop_rt.sources import SourceUpdate
from teleop_rt.supervisor import Decision, Mode

_NO_UPDATE = SourceUpdate(targets=None, sample_ns=None, engage_requested=False)


class TickRecord:
    """What one tick did, as its observers see it (rewritten every tick: read it during the call).

    Attributes:
        tick_ns: the tick's start as handed to :meth:`ControlLoop.tick` (the timer's wake-up; monotonic).
        update: what the source's poll returned this tick.
        decision: the supervisor's decision this tick.
        tracking: the source's targets drove this tick's command (mode active and targets present);
            False: the robot braked or held.
        command_ns: when ``send_command`` returned (the loop's clock); None: it raised ``BackendError``.
        ack: the backend's :meth:`~kinematics.robot_interface.RobotBackend.command_ack` read right after the
            command; None: the backend has nothing to acknowledge, or the command failed.
    """

    __slots__ = ("tick_ns", "update", "decision", "tracking", "command_ns", "ack")

    def __init__(self) -> None:
        self.tick_ns = 0
        self.update: SourceUpdate = _NO_UPDATE
        self.decision: Decision | None = None
        self.tracking = False
        self.command_ns: int | None = None
        self.ack: CommandAck | None = None

    @property
    def active(self) -> bool:
        """The supervisor's mode this tick is active (engaged and following)."""
        return self.decision is not None and self.decision.mode is Mode.ACTIVE


class TickObserver(Protocol):
    """Hears every tick of a control loop (telemetry, a benchmark's probe)."""

    def on_tick(self, tick: TickRecord) -> None:
        """One tick ended its backend I/O; on the loop thread, must not block (a few stores)."""

    def status_fields(self) -> dict[str, object]:
        """Fields this observer adds to the loop's status message ({} for none); any thread, a few times a second."""
