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
late (``loop late``). When input resumes, the operator's own send stamps and
sequence numbers (v1 ``sent_ns``, ``seq``) tell the rest: if, between the
last sample before the hold and the first after it, the operator sent at
least one sample per staleness bound on average, it kept sending and the
samples arrived late or bunched (``samples late``: the network, or this
process starved; or ``loop late`` when the tick was late too); otherwise,
or without stamps (the authors' app; a late tick then stays ``loop late``),
it is ``operator silent``. A hold the runtime caused (``loop late``, ``samples
late``) and shorter than ``auto_resume_max_s`` resumes on the first fresh
sample by itself, without costing the operator a re-centre (the mapping is
re-anchored, the heading kept); ``operator silent`` still needs the
operator's consent.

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
        self._last_sent_ns: int | None = None  # ... and its sender's stamp
        self._last_seq: int | None = None  # ... and sequence number
        self._counted = True  # the current hold's cause is counted (no hold: nothing to count)

    def update(
        self,
        now_ns: int,
        sample_ns: int | None,
        engage_requested: bool,
        backend_ok: bool,
        fault_detail: str = "",
        stale_after_s: float | None = None,
        sample_sent_ns: int | None = None,
        sample_seq: int | None = None,
    ) -> Decision:
        """Advance the state machine by one tick.

        Args:
            now_ns: the tick's time.
            sample_ns: receive time of the newest sample (None if none yet).
            engage_requested: the source asked to (re-)engage since the last tick.
            backend_ok: every backend component is alive.
            fault_detail: what is dead, when not ``backend_ok``.
            stale_after_s: the source's own staleness bound, overriding the configured one.
            sample_sent_ns: the sender's stamp of that sample (v1 ``sent_ns``; None: unknown).
            sample_seq: the sender's sequence number of that sample (None: unknown).
        """
        stale_s = self.config.stale_after_s if stale_after_s is None else stale_after_s
        stale_ns = int(stale_s * 1e9)
        fresh = sample_ns is not None and now_ns - sample_ns <= stale_ns
        tick_gap_ns = None if self._last_tick_ns is None else now_ns - self._last_tick_ns
        self._last_tick_ns = now_ns
        if not backend_ok:
            if self.mode is not Mode.FAULT:
                self.faults += 1
                self._begin_hold(now_ns, BACKEND_FAULT)
                self._settle(BACKEND_FAULT)
            return self._set(Mode.FAULT, False, f"backend fault: {fault_detail or 'component lost'}")
        if self.mode is Mode.ACTIVE:
            if fresh:
                self._last_sample_ns, self._last_sent_ns, self._last_seq = sample_ns, sample_sent_ns, sample_seq
                return self._set(Mode.ACTIVE, False, "following the source")
            self.holds += 1
            late = tick_gap_ns is not None and tick_gap_ns > stale_ns // 2
            self._begin_hold(now_ns, LOOP_LATE if late else NO_INPUT)
            why = f"this loop's tick came {tick_gap_ns / 1e6:.0f} ms after the previous one" if late else f"no fresh input for {stale_s * 1e3:.0f} ms"  # type: ignore[operator]
            return self._set(Mode.HOLD, False, f"{why}: holding")
        if self.mode is Mode.HOLD and not self._counted and fresh and sample_ns != self._last_sample_ns:
            cause = self._cause_at_resume(sample_sent_ns, sample_seq, stale_ns)
            self._settle(cause)
            if cause in (LOOP_LATE, SAMPLES_LATE) and now_ns - self._hold_start_ns <= int(self.config.auto_resume_max_s * 1e9):
                self.auto_resumes += 1
                return self._follow(sample_ns, sample_sent_ns, sample_seq, f"resumed: the hold was the runtime's ({cause}), not the operator's")
            self.reason = f"{cause}: waiting for the operator to re-engage"
        # WAITING, HOLD or recovering from FAULT: engage only on fresh input plus consent.
        if fresh and engage_requested:
            if self.hold_cause is not None and not self._counted:
                self._settle(OPERATOR_SILENT if self.hold_cause == NO_INPUT else self.hold_cause)
            return self._follow(sample_ns, sample_sent_ns, sample_seq, "engaged")
        if self.mode is Mode.FAULT:
            return self._set(Mode.HOLD, False, "backend recovered: waiting for the operator to re-engage")
        return self._set(self.mode, False, self.reason)

    def _begin_hold(self, now_ns: int, cause: str) -> None:
        self._hold_start_ns = now_ns
        self.hold_cause = cause
        self._counted = False

    def _settle(self, cause: str) -> None:
        """The current hold's cause is known: count it (once per hold)."""
        self.hold_cause = cause
        if not self._counted:
            self.hold_causes[cause] += 1
            self._counted = True

    def _follow(self, sample_ns: int | None, sent_ns: int | None, seq: int | None, reason: str) -> Decision:
        self.hold_cause = None
        self._last_sample_ns, self._last_sent_ns, self._last_seq = sample_ns, sent_ns, seq
        return self._set(Mode.ACTIVE, True, reason)

    def _cause_at_resume(self, sent_ns: int | None, seq: int | None, stale_ns: int) -> str:
        """Why the hold that ends with this sample happened (see the module docstring).

        With send stamps and sequence numbers on both sides of the gap, the
        operator's mean send interval across it decides: within the bound,
        the operator kept sending (the runtime or the network was late);
        longer, the operator was silent.
        """
        stamps = None not in (sent_ns, seq, self._last_sent_ns, self._last_seq)
        if stamps:
            n = seq - self._last_seq  # type: ignore[operator]
            sending = n > 0 and 0 <= sent_ns - self._last_sent_ns <= n * stale_ns  # type: ignore[operator]
            if not sending:
                return OPERATOR_SILENT
            return LOOP_LATE if self.hold_cause == LOOP_LATE else SAMPLES_LATE
        return LOOP_LATE if self.hold_cause == LOOP_LATE else OPERATOR_SILENT

    def _set(self, mode: Mode, engaged: bool, reason: str) -> Decision:
        self.mode = mode
        self.reason = reason
        return Decision(mode=mode, engaged_now=engaged, reason=reason)
