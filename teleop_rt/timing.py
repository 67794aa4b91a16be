"""Pacing of the control loop: absolute deadlines, hybrid sleep-then-spin, overrun counting.

One :class:`LoopTimer` owns the pacing of a loop. Deadlines are absolute
(``t0 + (i + 1) * period``), so sleeping late on one tick never shifts the
next ones: the loop cannot drift. The timer sleeps until ``spin_ns`` before
the deadline, then spins on the clock, which takes the OS wake-up jitter out
of the tick start at the price of a fraction of a millisecond of one core.

The clock is injected: :class:`MonotonicClock` in production,
:class:`SyntheticClock` in tests (statistics are checked on known delays).
"""

from __future__ import annotations

import logging
import sys
import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

log = logging.getLogger(__name__)


def set_switch_interval(seconds: float) -> None:
    """``sys.setswitchinterval`` to the nearest whole microsecond.

    CPython keeps the interval in whole microseconds and truncates: ``setswitchinterval(0.0002)`` gives 199 us, and
    setting back what ``getswitchinterval()`` returned loses another microsecond each time. This sets exactly
    ``round(seconds * 1e6)`` microseconds, so a saved interval restores to itself.
    """
    sys.setswitchinterval((round(seconds * 1e6) + 0.5) / 1e6)


class Clock(Protocol):
    """Monotonic nanoseconds and a way to wait."""

    def now_ns(self) -> int:
        """Current monotonic time [ns]."""

    def sleep_ns(self, duration_ns: int) -> None:
        """Block for about ``duration_ns`` (may overshoot)."""


class MonotonicClock:
    """The process's ``time.monotonic_ns`` and ``time.sleep``."""

    def now_ns(self) -> int:
        """Current monotonic time [ns]."""
        return time.monotonic_ns()

    def sleep_ns(self, duration_ns: int) -> None:
        """Sleep (the OS may wake us late: that is what spinning is for)."""
        if duration_ns > 0:
            time.sleep(duration_ns / 1e9)


class SwitchIntervalClock:
    """A clock whose sleeps set the interpreter's switch interval: ``sleeping_s`` while asleep, ``holding_s`` after.

    ``sys.setswitchinterval`` is how long a thread waiting for the interpreter lock waits before it forces the holder
    to drop it. The loop's timer sleeps on this clock (``LoopConfig.gil_hold_interval_s``): the loop, waking, waits at
    most ``sleeping_s`` for another thread's lock, and another thread asking while the loop spins to its deadline and
    ticks waits ``holding_s`` (or until the loop sleeps again, which hands the lock over at once).
    """

    def __init__(self, clock: Clock, sleeping_s: float, holding_s: float) -> None:
        for name, value in (("sleeping_s", sleeping_s), ("holding_s", holding_s)):
            if not (isinstance(value, (int, float)) and 0 < value < 1):
                raise ValueError(f"{name} must be in (0, 1) s, got {value!r}")
        self._clock = clock
        self._sleeping_s = float(sleeping_s)
        self._holding_s = float(holding_s)

    def now_ns(self) -> int:
        """The wrapped clock's time [ns]."""
        return self._clock.now_ns()

    def sleep_ns(self, duration_ns: int) -> None:
        """Sleep on the wrapped clock with the short interval, then set the long one."""
        set_switch_interval(self._sleeping_s)
        try:
            self._clock.sleep_ns(duration_ns)
        finally:
            set_switch_interval(self._holding_s)


class SyntheticClock:
    """A clock for tests: sleeping advances time by exactly the request plus a scripted oversleep."""

    def __init__(self, start_ns: int = 1_000_000_000, oversleep_ns: int = 0, read_ns: int = 1_000) -> None:
        self.t_ns = start_ns
        self.oversleep_ns = oversleep_ns  # added to every sleep: a model of late OS wake-ups
        self.read_ns = max(1, read_ns)  # every clock read costs this much, so spinning terminates

    def now_ns(self) -> int:
        """Current synthetic time; every read advances it by ``read_ns``."""
        self.t_ns += self.read_ns
        return self.t_ns

    def sleep_ns(self, duration_ns: int) -> None:
        """Advance time by ``duration_ns + oversleep_ns``."""
        if duration_ns > 0:
            self.t_ns += duration_ns + self.oversleep_ns

    def advance(self, duration_ns: int) -> None:
        """Model work that takes ``duration_ns``."""
        self.t_ns += duration_ns


@dataclass(frozen=True)
class LoopTimerConfig:
    """How a loop is paced."""

    rate_hz: float = 120.0  # the paper's control rate
    spin_ns: int = 300_000  # spin the last 0.3 ms: Linux wakes a sleeper up to ~0.1-0.2 ms late when idle
    history: int = 1 << 17  # wake-up samples kept for statistics (~18 min at 120 Hz)

    def __post_init__(self) -> None:
        if not (0 < self.rate_hz <= 10_000):
            raise ValueError(f"rate_hz must be in (0, 10000], got {self.rate_hz}")
        if self.spin_ns < 0:
            raise ValueError("spin_ns must be >= 0")

    @property
    def period_ns(self) -> int:
        """One tick [ns]."""
        return round(1e9 / self.rate_hz)


@dataclass
class WakeStats:
    """Wake-up errors and overruns of a paced loop."""

    wake_errors_ns: NDArray[np.int64]  # (n,) actual tick start minus deadline
    overruns: int  # ticks whose work ended after the next deadline
    skipped: int  # whole periods skipped after long overruns
    ticks: int
    elapsed_ns: int

    @property
    def achieved_rate_hz(self) -> float:
        """Ticks per second over the run."""
        return self.ticks / (self.elapsed_ns / 1e9) if self.elapsed_ns > 0 else 0.0


@dataclass
class LoopTimer:
    """Absolute-deadline pacing with statistics; one per loop, owned by the loop."""

    config: LoopTimerConfig = field(default_factory=LoopTimerConfig)
    clock: Clock = field(default_factory=MonotonicClock)

    def __post_init__(self) -> None:
        self._errors = np.zeros(self.config.history, dtype=np.int64)
        self._count = 0
        self._overruns = 0
        self._skipped = 0
        self._t0_ns: int | None = None
        self._tick = 0
        self._last_ns = 0

    def start(self) -> int:
        """Start the schedule now; returns the first deadline (= now)."""
        self._t0_ns = self.clock.now_ns()
        self._tick = 0
        self._count = 0
        self._overruns = 0
        self._skipped = 0
        self._last_ns = self._t0_ns
        return self._t0_ns

    @property
    def next_deadline_ns(self) -> int:
        """Absolute time the next tick should start."""
        if self._t0_ns is None:
            raise RuntimeError("LoopTimer.start() was not called")
        return self._t0_ns + (self._tick + 1) * self.config.period_ns

    def wait(self) -> int:
        """Wait for the next deadline; returns the tick's start time [ns].

        If the work of the previous tick ran past the deadline, the tick is an
        overrun and starts at once; deadlines that were missed entirely are
        skipped (no burst of catch-up ticks).
        """
        clock, period = self.clock, self.config.period_ns
        deadline = self.next_deadline_ns
        now = clock.now_ns()
        if now > deadline:
            self._overruns += 1
            missed = int((now - deadline) // period)
            if missed:
                self._tick += missed  # skip whole periods, keep the phase of the schedule
                self._skipped += missed
                deadline = self.next_deadline_ns
        else:
            remaining = deadline - now - self.config.spin_ns
            if remaining > 0:
                clock.sleep_ns(remaining)
            now = clock.now_ns()
            while now < deadline:
                now = clock.now_ns()
        self._record(now - deadline)
        self._tick += 1
        self._last_ns = now
        return now

    def _record(self, error_ns: int) -> None:
        self._errors[self._count % self.config.history] = error_ns
        self._count += 1

    @property
    def overruns(self) -> int:
        """Ticks whose work ended after the next deadline, since :meth:`start` (no copy: the status reads it)."""
        return self._overruns

    @property
    def achieved_rate_hz(self) -> float:
        """Ticks per second since :meth:`start`, as :attr:`WakeStats.achieved_rate_hz` (without copying the errors)."""
        elapsed = (self._last_ns - self._t0_ns) if self._t0_ns is not None else 0
        return self._count / (elapsed / 1e9) if elapsed > 0 else 0.0

    def stats(self) -> WakeStats:
        """Statistics since :meth:`start`."""
        n = min(self._count, self.config.history)
        elapsed = (self._last_ns - self._t0_ns) if self._t0_ns is not None else 0
        return WakeStats(
            wake_errors_ns=self._errors[:n].copy(), overruns=self._overruns, skipped=self._skipped, ticks=self._count, elapsed_ns=elapsed
        )
