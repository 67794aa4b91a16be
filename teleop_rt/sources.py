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


class TargetSource(Protocol):
    """Anything that produces :class:`BodyTargets` for the loop."""

    name: str

    def poll(self, now_ns: int) -> SourceUpdate:
        """Newest targets; must return at once."""

    def anchor(self, hands: dict[str, Pose]) -> None:
        """The loop (re-)engages with the hands at ``hands``: continue from there, no jump."""
