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

Hold causes (``hold_cause``, counted in ``hold_causes``): a stale hold is not
always the operator's doing. When the hold begins, a tick that came more than
half the staleness bound after the previous one means the runtime itself was
late (``loop late``). When input resumes, the operator's own send stamps
(v1 ``sent_ns``) tell the rest: the link reports the largest gap between
the stamps of consecutive samples (``send_gap_ns``); if no gap among the
samples that arrived during the hold (the first after it reaching back to
the last before) exceeds the bound, the operator kept sending and the
samples arrived late or bunched (``samples late``: the network, or this
process starved; ``loop late`` when the tick was late too). A gap over the
bound (an operator that paused, even if its client then sends a burst), or
no stamps (the authors' app; a late tick then stays ``loop late``), is
``operator silent``. A hold the runtime caused and shorter than
``auto_resume_max_s`` resumes on the first fresh sample by itself
(``Decision.resumed``: the mapping continues as it was, no re-anchoring, no
re-centre); ``operator silent`` still needs the operator's consent.

Pure: it is given times and facts, it keeps no clock.
"""

from __future__ import annotations

import enum
from collections import Counter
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
    auto_resume_max_s: float = 2.0  # a hold the runtime caused resumes by itself if it lasted less than this

    def __post_init__(self) -> None:
        if not self.stale_after_s > 0:
            raise ValueError("stale_after_s must be > 0")
        if not self.auto_resume_max_s >= 0:
            raise ValueError("auto_resume_max_s must be >= 0")


#: Why the robot holds (``SafetySupervisor.hold_cause``; documented in docs/operator_link.md).
LOOP_LATE = "loop late"  # the runtime's own tick came late
SAMPLES_LATE = "samples late"  # the operator's stamps show it kept sending; the samples arrived late / bunched
OPERATOR_SILENT = "operator silent"  # the operator sent nothing for longer than the bound (or we cannot tell: no stamps)
BACKEND_FAULT = "backend fault"
NO_INPUT = "no fresh input"  # the hold has begun; why is known when input resumes


@dataclass(frozen=True)
class Decision:
    """The supervisor's verdict for one tick."""

    mode: Mode
    engaged_now: bool  # True on the tick the source (re-)engages: re-anchor the mapping
    reason: str  # why this mode (for status and logs)
    resumed: bool = False  # True on the tick a hold the runtime caused ends by itself: continue, no re-anchoring


class SafetySupervisor:
    """Tracks source freshness and backend health; one per loop."""

    def __init__(self, config: SupervisorConfig | None = None) -> None:
        self.config = config or SupervisorConfig()
        self.mode = Mode.WAITING
        self.reason = "waiting for the operator"
        self.holds = 0  # times the robot was held for stale input
        self.faults = 0  # times a backend fault held the robot
        self.hold_cause: str | None = None  # why the robot holds now (None: it does not hold for stale input)
        self.hold_causes: Counter[str] = Counter()  # settled causes of every stale hold so far
        self.auto_resumes = 0  # holds the runtime caused that resumed without the operator
        self._last_tick_ns: int | None = None
        self._hold_start_ns = 0
        self._last_sample_ns: int | None = None  # newest sample seen while following
        self._hold_gap_ns: int | None = None  # largest send-stamp gap of the samples that arrived during this hold
        self._counted = True  # the current hold's cause is counted (no hold: nothing to count)

    def update(
        self,
        now_ns: int,
        sample_ns: int | None,
        engage_requested: bool,
        backend_ok: bool,
        fault_detail: str = "",
        stale_after_s: float | None = None,
        send_gap_ns: int | None = None,
    ) -> Decision:
        """Advance the state machine by one tick.

        Args:
            now_ns: the tick's time.
            sample_ns: receive time of the newest sample (None if none yet).
            engage_requested: the source asked to (re-)engage since the last tick.
            backend_ok: every backend component is alive.
            fault_detail: what is dead, when not ``backend_ok``.
            stale_after_s: the source's own staleness bound, overriding the configured one.
            send_gap_ns: the largest gap between the sender's stamps of consecutive
                samples that arrived since the last tick (None: none arrived, or no stamps).
        """
        stale_s = self.config.stale_after_s if stale_after_s is None else stale_after_s
        stale_ns = int(stale_s * 1e9)
        fresh = sample_ns is not None and now_ns - sample_ns <= stale_ns
        tick_gap_ns = None if self._last_tick_ns is None else now_ns - self._last_tick_ns
        self._last_tick_ns = now_ns
        if self.mode is not Mode.ACTIVE and send_gap_ns is not None:
            self._hold_gap_ns = send_gap_ns if self._hold_gap_ns is None else max(self._hold_gap_ns, send_gap_ns)
        if not backend_ok:
            if self.mode is not Mode.FAULT:
                self.faults += 1
                self._begin_hold(now_ns, BACKEND_FAULT)
                self._settle(BACKEND_FAULT)
            return self._set(Mode.FAULT, False, f"backend fault: {fault_detail or 'component lost'}")
        if self.mode is Mode.ACTIVE:
            if fresh:
                self._last_sample_ns = sample_ns
                return self._set(Mode.ACTIVE, False, "following the source")
            self.holds += 1
            late_ns = tick_gap_ns if tick_gap_ns is not None and tick_gap_ns > stale_ns // 2 else None
            self._begin_hold(now_ns, LOOP_LATE if late_ns is not None else NO_INPUT)
            why = (
                f"this loop's tick came {late_ns / 1e6:.0f} ms after the previous one"
                if late_ns is not None
                else f"no fresh input for {stale_s * 1e3:.0f} ms"
            )
            return self._set(Mode.HOLD, False, f"{why}: holding")
        if self.mode is Mode.HOLD and not self._counted and fresh and sample_ns != self._last_sample_ns:
            cause = self._cause_at_resume(stale_ns)
            self._settle(cause)
            if cause in (LOOP_LATE, SAMPLES_LATE) and now_ns - self._hold_start_ns <= int(self.config.auto_resume_max_s * 1e9):
                self.auto_resumes += 1
                self.hold_cause = None
                self._last_sample_ns = sample_ns
                self.mode, self.reason = Mode.ACTIVE, f"resumed: the hold was the runtime's ({cause}), not the operator's"
                return Decision(mode=Mode.ACTIVE, engaged_now=False, reason=self.reason, resumed=True)
            self.reason = f"{cause}: waiting for the operator to re-engage"
        # WAITING, HOLD or recovering from FAULT: engage only on fresh input plus consent.
        if fresh and engage_requested:
            if self.hold_cause is not None and not self._counted:
                self._settle(OPERATOR_SILENT if self.hold_cause == NO_INPUT else self.hold_cause)
            self.hold_cause = None
            self._last_sample_ns = sample_ns
            return self._set(Mode.ACTIVE, True, "engaged")
        if self.mode is Mode.FAULT:
            return self._set(Mode.HOLD, False, "backend recovered: waiting for the operator to re-engage")
        return self._set(self.mode, False, self.reason)

    def _begin_hold(self, now_ns: int, cause: str) -> None:
        self._hold_start_ns = now_ns
        self.hold_cause = cause
        self._counted = False
        self._hold_gap_ns = None

    def _settle(self, cause: str) -> None:
        """The current hold's cause is known: count it (once per hold)."""
        self.hold_cause = cause
        if not self._counted:
            self.hold_causes[cause] += 1
            self._counted = True

    def _cause_at_resume(self, stale_ns: int) -> str:
        """Why the hold that ends now happened (see the module docstring).

        The largest gap between the sender's stamps of the samples that
        arrived during the hold (including the first after it, whose gap
        reaches back to the last one before) decides: within the bound, the
        operator kept sending; longer, it was silent. Without stamps a late
        tick stays the runtime's; anything else counts as the operator's.
        """
        if self._hold_gap_ns is None:
            return LOOP_LATE if self.hold_cause == LOOP_LATE else OPERATOR_SILENT
        if self._hold_gap_ns > stale_ns:
            return OPERATOR_SILENT
        return LOOP_LATE if self.hold_cause == LOOP_LATE else SAMPLES_LATE

    def _set(self, mode: Mode, engaged: bool, reason: str) -> Decision:
        self.mode = mode
        self.reason = reason
        return Decision(mode=mode, engaged_now=engaged, reason=reason)
