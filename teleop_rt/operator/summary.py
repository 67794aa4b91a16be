"""One line that says what the operator link did: ``serve`` prints it every few seconds when it changed."""

from __future__ import annotations

from collections.abc import Callable

from teleop_rt.operator.server import OperatorLinkStats

#: Seconds between two summary lines of ``serve`` (a line is printed only when a count changed).
SUMMARY_INTERVAL_S = 5.0


def link_summary(stats: OperatorLinkStats) -> str:
    """``link: 2 session(s), 1200 sample(s) accepted; rejected 5 (bad token 2, malformed json 3)``."""
    total = sum(stats.rejected.values())
    reasons = ", ".join(f"{reason} {n}" for reason, n in sorted(stats.rejected.items()) if n)
    rejected = f"rejected {total} ({reasons})" if total else "rejected 0"
    return f"link: {stats.connections} session(s), {stats.accepted} sample(s) accepted; {rejected}"


class SummaryPrinter:
    """Calls ``emit(line)`` at most every ``interval_s`` seconds, and only when the line changed."""

    def __init__(self, emit: Callable[[str], None], interval_s: float = SUMMARY_INTERVAL_S) -> None:
        self._emit = emit
        self._interval_s = interval_s
        self._last_line: str | None = None
        self._last_t: float | None = None

    def tick(self, stats: OperatorLinkStats, now_s: float) -> None:
        if self._last_t is not None and now_s - self._last_t < self._interval_s:
            return
        self._last_t = now_s
        line = link_summary(stats)
        if line != self._last_line:
            self._last_line = line
            self._emit(line)
