"""Target sources: what drives the robot (teleoperation now, the policy later).

The loop polls the active source once per tick and never waits on it. A
source returns the newest targets it has, the receive time of the sample
they came from (so the supervisor can tell stale input), and whether the
operator asked to (re-)engage since the last poll.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from kinematics.targets import BodyTargets, Pose


@dataclass(frozen=True)
class SourceUpdate:
    """One poll of a source."""

    targets: BodyTargets | None  # newest targets, None before the first sample
    sample_ns: int | None  # monotonic receive time of the sample behind them
    engage_requested: bool = False  # the operator asked to (re-)engage since the last poll
    stale_after_s: float | None = None  # the source's own staleness bound (e.g. a 10 Hz client); None: the loop's
    info: str = ""  # short human-readable state (for status messages)
    sample_seq: int | None = None  # the operator sample's ``seq`` (teleoperation; None otherwise)
    sample_sent_ns: int | None = None  # its ``sent_ns``, the sender's realtime clock (v1 only)
    send_gap_ns: int | None = None  # largest gap between the sender's stamps of consecutive samples since the last poll (v1; hold causes)


class TargetSource(Protocol):
    """Anything that produces :class:`BodyTargets` for the loop."""

    name: str

    def poll(self, now_ns: int) -> SourceUpdate:
        """Newest targets; must return at once."""

    def anchor(self, hands: dict[str, Pose]) -> None:
        """The loop (re-)engages with the hands at ``hands``: continue from there, no jump."""


class ReplaySource:
    """Plays a list of :class:`BodyTargets` back at their own pace (``stamp_ns`` relative to the first).

    Used to replay recorded actions through the normal loop and by the
    deterministic loop tests. Each target becomes "fresh" when the loop's
    clock reaches its time; after the last one the source goes silent (and
    the loop holds).
    """

    name = "replay"

    def __init__(self, targets: list[BodyTargets], start_ns: int, engage: bool = True) -> None:
        """Args:
        targets: in time order; their ``stamp_ns`` give the spacing.
        start_ns: loop time at which the first target plays.
        engage: ask the loop to engage with the first target.
        """
        if not targets:
            raise ValueError("ReplaySource needs at least one target")
        t0 = targets[0].stamp_ns
        self._times = [start_ns + (t.stamp_ns - t0) for t in targets]
        self._targets = targets
        self._next = 0
        self._engage = engage
        self.anchored: dict[str, Pose] | None = None

    @property
    def finished(self) -> bool:
        """True once every target has been played."""
        return self._next >= len(self._targets)

    def poll(self, now_ns: int) -> SourceUpdate:
        """The newest target whose time has come."""
        while self._next < len(self._targets) and self._times[self._next] <= now_ns:
            self._next += 1
        if self._next == 0:
            return SourceUpdate(targets=None, sample_ns=None)
        engage = self._engage
        self._engage = False
        i = self._next - 1
        return SourceUpdate(
            targets=self._targets[i], sample_ns=self._times[i], engage_requested=engage, info=f"{i + 1}/{len(self._targets)}"
        )

    def anchor(self, hands: dict[str, Pose]) -> None:
        """Replayed targets are absolute: nothing to re-anchor (recorded for inspection)."""
        self.anchored = hands
