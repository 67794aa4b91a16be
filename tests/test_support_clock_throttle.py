"""kinematics/support: the one wire clock and the one rate-limited logging decision."""

from __future__ import annotations

import math
import time

import pytest

from kinematics.support.clock import WireClock, sample_realtime_offset
from kinematics.support.throttle import LogThrottle, LogVerdict, suppressed_note


def test_the_wire_clock_round_trips_and_lands_on_the_realtime_clock() -> None:
    clock = WireClock()
    assert clock.from_wire(clock.to_wire(123_456)) == 123_456
    # a hang guard on a realtime reading, not a timing measurement: the offset is realtime - monotonic
    assert abs(clock.to_wire(time.monotonic_ns()) - time.time_ns()) < 1_000_000_000
    assert abs(sample_realtime_offset() - clock.offset_ns) < 1_000_000_000


def test_a_given_offset_is_used_exactly() -> None:
    clock = WireClock(offset_ns=1_000)
    assert clock.to_wire(5) == 1_005 and clock.from_wire(1_005) == 5
    assert WireClock(0).to_wire(7) == 7


def test_the_first_line_of_each_key_goes_through_then_one_per_interval_with_the_count() -> None:
    now = [0]
    throttle = LogThrottle(5.0, clock=lambda: now[0])
    assert throttle.admit("a") == LogVerdict(True, 0)
    assert throttle.admit("b") == LogVerdict(True, 0)  # keys are independent
    for _ in range(3):
        now[0] += 1_000_000_000
        assert throttle.admit("a") == LogVerdict(False, 0)
    now[0] = 5_000_000_000  # the interval since a's last line has passed
    assert throttle.admit("a") == LogVerdict(True, 3)
    assert throttle.admit("a").log is False
    now[0] = 10_000_000_000
    assert throttle.admit("a") == LogVerdict(True, 1)
    assert throttle.admit("b") == LogVerdict(True, 0)  # nothing of b was held back


def test_interval_zero_logs_everything_and_bad_intervals_are_refused() -> None:
    throttle = LogThrottle(0.0, clock=lambda: 0)
    assert all(throttle.admit().log for _ in range(5))
    for bad in (-1.0, math.nan, math.inf, "5"):
        with pytest.raises(ValueError):
            LogThrottle(bad)  # type: ignore[arg-type]  # wrong on purpose: the refusal is the test


def test_the_suppressed_note() -> None:
    assert suppressed_note(0) == ""
    assert suppressed_note(3) == " (3 more like it suppressed)"
