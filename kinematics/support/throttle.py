"""The decision behind a rate-limited log line: log this one now, or count it and stay quiet.

A flood of the same problem (a peer sending garbage at 1 kHz, a full disk on every row) must stay visible
without drowning the log. :class:`LogThrottle` lets one line per key through per interval and counts the
ones it held back; the caller logs with its own logger, adding :func:`suppressed_note` when it wants the
count said. Pure: it reads a monotonic clock and holds a lock for its small table; no I/O, no thread.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Hashable
from typing import NamedTuple


class LogVerdict(NamedTuple):
    """What :meth:`LogThrottle.admit` decided."""

    log: bool  # log this one now
    suppressed: int  # when ``log``: lines of this key held back since the previous one logged (else 0)


_QUIET = LogVerdict(False, 0)


def suppressed_note(suppressed: int) -> str:
    """``" (3 more like it suppressed)"``, or ``""`` for none: the tail a throttled line gets."""
    return f" ({suppressed} more like it suppressed)" if suppressed else ""


class LogThrottle:
    """At most one log line per key per ``interval_s``; the first line of a key always goes through.

    Thread-safe (callers on several threads share one). ``clock``: monotonic nanoseconds (tests pass a
    synthetic one).
    """

    def __init__(self, interval_s: float, clock: Callable[[], int] = time.monotonic_ns) -> None:
        if not (isinstance(interval_s, (int, float)) and math.isfinite(interval_s) and interval_s >= 0):
            raise ValueError(f"interval_s must be a finite number >= 0, got {interval_s!r}")
        self._interval_ns = int(interval_s * 1e9)
        self._clock = clock
        self._lock = threading.Lock()
        self._state: dict[Hashable, tuple[int, int]] = {}  # key -> (ns of the last line logged, held back since)

    def admit(self, key: Hashable = None) -> LogVerdict:
        """Whether to log a line of ``key`` now; a line refused is counted against the key's next one."""
        now = self._clock()
        with self._lock:
            state = self._state.get(key)
            if state is not None and now - state[0] < self._interval_ns:
                self._state[key] = (state[0], state[1] + 1)
                return _QUIET
            self._state[key] = (now, 0)
        return LogVerdict(True, 0 if state is None else state[1])
