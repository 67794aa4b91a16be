"""Safety supervisor: decides each tick whether the robot follows its source, holds, or is faulted.

States:

* ``WAITING``: no source has engaged yet; the robot holds (braked) where it is.
* ``ACTIVE``: fresh targets drive the robot.
* ``HOLD``: the source went stale (no fresh sample within ``stale_after_s``);
  the smoother brakes and holds. The robot resumes only after the source
  re-engages: an explicit engage request (a v1 re-centre, a new legacy
  hello/start), or, for sources that cannot press anything, fresh input
  sustained for ``auto_reengage_s`` when that is configured.
* ``FAULT``: a backend component is dead (a lost driver); hold and brake
  until every component is alive again, then wait for re-engagement.

Pure: it is given times and facts, it keeps no clock.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass


class Mode(enum.Enum):
    """What the loop does with the robot this tick."""

    WAITING = "waiting"
    ACTIVE = "active"
    HOLD = "hold"
    FAULT = "fault"


@dataclass(frozen=True)
class SupervisorConfig:
    """Thresholds of the supervisor."""

    stale_after_s: float = 0.100  # DESIGN/issue default: 100 ms without a fresh sample -> hold
    # Legacy clients (the authors' app) have no button to re-engage with; after
    # this much sustained fresh input they re-engage on their own. None: explicit only.
    auto_reengage_s: float | None = 1.0

    def __post_init__(self) -> None:
        if not self.stale_after_s > 0:
            raise ValueError("stale_after_s must be > 0")
        if self.auto_reengage_s is not None and not self.auto_reengage_s >= 0:
            raise ValueError("auto_reengage_s must be >= 0 or None")


@dataclass(frozen=True)
class Decision:
    """The supervisor's verdict for one tick."""

    mode: Mode
    engaged_now: bool  # True on the tick the source (re-)engages: re-anchor the mapping
    reason: str  # why this mode (for status and logs)


class SafetySupervisor:
    """Tracks source freshness and backend health; one per loop."""

    def __init__(self, config: SupervisorConfig | None = None) -> None:
        self.config = config or SupervisorConfig()
        self.mode = Mode.WAITING
        self.reason = "waiting for the operator"
        self._fresh_since_ns: int | None = None  # tick time since which input has stayed fresh
        self.holds = 0  # times the robot was held for stale input
        self.faults = 0  # times a backend fault held the robot

    def update(self, now_ns: int, sample_ns: int | None, engage_requested: bool, backend_ok: bool, fault_detail: str = "") -> Decision:
        """Advance the state machine by one tick.

        Args:
            now_ns: the tick's time.
            sample_ns: receive time of the newest sample (None if none yet).
            engage_requested: the source asked to (re-)engage since the last tick.
            backend_ok: every backend component is alive.
            fault_detail: what is dead, when not ``backend_ok``.
        """
        stale_ns = int(self.config.stale_after_s * 1e9)
        fresh = sample_ns is not None and now_ns - sample_ns <= stale_ns
        if not fresh:
            self._fresh_since_ns = None  # the streak of fresh input is broken
        elif self._fresh_since_ns is None:
            self._fresh_since_ns = now_ns

        if not backend_ok:
            if self.mode is not Mode.FAULT:
                self.faults += 1
            return self._set(Mode.FAULT, False, f"backend fault: {fault_detail or 'component lost'}")
        if self.mode is Mode.ACTIVE:
            if fresh:
                return self._set(Mode.ACTIVE, False, "following the source")
            self.holds += 1
            return self._set(Mode.HOLD, False, f"no fresh input for {self.config.stale_after_s * 1e3:.0f} ms: holding")
        # WAITING, HOLD or recovering from FAULT: engage only on fresh input plus consent.
        if fresh and (engage_requested or self._sustained(now_ns)):
            return self._set(Mode.ACTIVE, True, "engaged")
        if self.mode is Mode.FAULT:
            return self._set(Mode.HOLD, False, "backend recovered: waiting for the operator to re-engage")
        return self._set(self.mode, False, self.reason)

    def _sustained(self, now_ns: int) -> bool:
        limit = self.config.auto_reengage_s
        if limit is None or self._fresh_since_ns is None:
            return False
        return now_ns - self._fresh_since_ns >= int(limit * 1e9)

    def _set(self, mode: Mode, engaged: bool, reason: str) -> Decision:
        self.mode = mode
        self.reason = reason
        return Decision(mode=mode, engaged_now=engaged, reason=reason)
