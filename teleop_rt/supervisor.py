"""Safety supervisor: decides each tick whether the robot follows its source, holds, or is faulted.

States:

* ``WAITING``: no source has engaged yet; the robot holds (braked) where it is.
* ``ACTIVE``: fresh targets drive the robot.
* ``HOLD``: the source went stale (no fresh sample within ``stale_after_s``);
  the smoother brakes and holds. The robot resumes only after the source
  re-engages (its update says ``engage_requested``: a v1 re-centre, or for
  the authors' app, which has no button, a new session or sustained input;
  the source decides what counts).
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

    stale_after_s: float = 0.100  # the default: 100 ms without a fresh sample -> hold

    def __post_init__(self) -> None:
        if not self.stale_after_s > 0:
            raise ValueError("stale_after_s must be > 0")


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
        self.holds = 0  # times the robot was held for stale input
        self.faults = 0  # times a backend fault held the robot

    def update(
        self,
        now_ns: int,
        sample_ns: int | None,
        engage_requested: bool,
        backend_ok: bool,
        fault_detail: str = "",
        stale_after_s: float | None = None,
    ) -> Decision:
        """Advance the state machine by one tick.

        Args:
            now_ns: the tick's time.
            sample_ns: receive time of the newest sample (None if none yet).
            engage_requested: the source asked to (re-)engage since the last tick.
            backend_ok: every backend component is alive.
            fault_detail: what is dead, when not ``backend_ok``.
            stale_after_s: the source's own staleness bound, overriding the configured one.
        """
        stale_s = self.config.stale_after_s if stale_after_s is None else stale_after_s
        stale_ns = int(stale_s * 1e9)
        fresh = sample_ns is not None and now_ns - sample_ns <= stale_ns
        if not backend_ok:
            if self.mode is not Mode.FAULT:
                self.faults += 1
            return self._set(Mode.FAULT, False, f"backend fault: {fault_detail or 'component lost'}")
        if self.mode is Mode.ACTIVE:
            if fresh:
                return self._set(Mode.ACTIVE, False, "following the source")
            self.holds += 1
            return self._set(Mode.HOLD, False, f"no fresh input for {stale_s * 1e3:.0f} ms: holding")
        # WAITING, HOLD or recovering from FAULT: engage only on fresh input plus consent.
        if fresh and engage_requested:
            return self._set(Mode.ACTIVE, True, "engaged")
        if self.mode is Mode.FAULT:
            return self._set(Mode.HOLD, False, "backend recovered: waiting for the operator to re-engage")
        return self._set(self.mode, False, self.reason)

    def _set(self, mode: Mode, engaged: bool, reason: str) -> Decision:
        self.mode = mode
        self.reason = reason
        return Decision(mode=mode, engaged_now=engaged, reason=reason)
