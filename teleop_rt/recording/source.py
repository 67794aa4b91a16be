"""`RecordingSource`: wraps the active target source and feeds the :class:`Recorder` each tick.

The loop polls it like any :class:`~teleop_rt.sources.TargetSource`; it polls
the wrapped source, then hands the recorder this tick's targets, the
operator sample, the operator events the wrapped source consumed this tick,
and (only when a 10 Hz row is due) references to the backend's newest joint
state and mouse pose. So the Runtime records by wrapping its source, and the
loop needs no change.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

from kinematics.robot_interface import Expression, RobotBackend
from kinematics.targets import Pose
from teleop_rt.recording.recorder import Recorder, TickSnapshot
from teleop_rt.sources import SourceUpdate, TargetSource
from teleop_rt.telemetry import LatestHops

if TYPE_CHECKING:
    from teleop_rt.operator.sample import OperatorSample


class RecordingSource:
    """A :class:`TargetSource` that records what passes through it."""

    def __init__(
        self,
        inner: TargetSource,
        recorder: Recorder,
        backend: RobotBackend,
        expression: Callable[[], Expression | None] | None = None,
        latency: Callable[[], LatestHops | None] | None = None,
    ) -> None:
        """Args:
        inner: the source that drives the robot (e.g. ``TeleopSource``).
        recorder: where rows go.
        backend: read for the joint state and the mouse pose when a row is due.
        expression: the eye parameters last shown (e.g. ``lambda: loop.last_expression``).
        latency: the loop's newest per-hop latencies (e.g. ``runtime.telemetry.latest``).
        """
        self.inner = inner
        self.recorder = recorder
        self.backend = backend
        self.expression = expression
        self.latency = latency
        self.name = inner.name
        self._last_event: Any = None

    @property
    def events(self) -> Sequence[Any]:
        """The wrapped source's operator events, oldest first (a teleop source keeps them; others have none)."""
        return getattr(self.inner, "events", None) or ()

    @property
    def last_sample(self) -> OperatorSample | None:
        """The operator sample the wrapped source's newest targets came from (None: none yet, or not a teleop source)."""
        return getattr(self.inner, "last_sample", None)

    def _new_events(self) -> list[Any]:
        events = self.events
        if not events:
            return []
        if self._last_event is not None:
            for i in range(len(events) - 1, -1, -1):
                if events[i] is self._last_event:
                    new = list(events[i + 1 :])
                    break
            else:
                new = list(events)
        else:
            new = list(events)
        if new:
            self._last_event = new[-1]
        return new

    def poll(self, now_ns: int) -> SourceUpdate:
        update = self.inner.poll(now_ns)
        # The sample the targets were retargeted from (not the link's newest, which may be one later).
        sample = self.last_sample
        targets = update.targets

        def snapshot() -> TickSnapshot:
            return TickSnapshot(
                now_ns=now_ns,
                state=self.backend.read_state(),
                targets=targets,
                sample=sample,
                target_pose=self.backend.target_pose(),
                expression=self.expression() if self.expression is not None else None,
                latency=self.latency() if self.latency is not None else None,
            )

        self.recorder.observe(now_ns, snapshot, sample, self._new_events())
        return update

    def anchor(self, hands: dict[str, Pose]) -> None:
        self.inner.anchor(hands)
