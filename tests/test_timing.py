"""Loop pacing statistics on a synthetic clock: known delays in, the same delays out."""

from __future__ import annotations

import numpy as np
import pytest

from teleop_rt.timing import LoopTimer, LoopTimerConfig, SyntheticClock

PERIOD = round(1e9 / 120)


def run(timer: LoopTimer, clock: SyntheticClock, ticks: int, work_ns: int = 100_000, slow: dict[int, int] | None = None) -> list[int]:
    starts = []
    timer.start()
    for k in range(ticks):
        starts.append(timer.wait())
        clock.advance((slow or {}).get(k, work_ns))
    return starts


def test_no_drift_and_exact_rate() -> None:
    clock = SyntheticClock()
    timer = LoopTimer(LoopTimerConfig(rate_hz=120.0), clock)
    t0 = clock.t_ns
    starts = run(timer, clock, 6_000)  # 50 s
    stats = timer.stats()
    assert stats.ticks == 6_000 and stats.overruns == 0
    assert stats.achieved_rate_hz == pytest.approx(120.0, rel=1e-4)
    # Absolute deadlines: tick k starts on t0 + (k + 1) * period, whatever happened before.
    expected = t0 + (np.arange(6_000) + 1) * PERIOD
    assert np.max(np.abs(np.array(starts) - expected)) < 3_000  # a few clock reads


@pytest.mark.parametrize("oversleep_us, expected_error_us", [(0, 0), (200, 0), (500, 200), (1000, 700)])
def test_spin_absorbs_late_wakeups_up_to_the_spin_window(oversleep_us: int, expected_error_us: int) -> None:
    clock = SyntheticClock(oversleep_ns=oversleep_us * 1000)
    timer = LoopTimer(LoopTimerConfig(rate_hz=120.0, spin_ns=300_000), clock)
    run(timer, clock, 500)
    errors_us = timer.stats().wake_errors_ns / 1e3
    assert np.median(errors_us) == pytest.approx(expected_error_us, abs=2.5)  # clock reads cost 1 us
    assert np.percentile(errors_us, 99) == pytest.approx(expected_error_us, abs=2.5)


def test_overruns_are_counted_and_the_phase_is_kept() -> None:
    clock = SyntheticClock()
    timer = LoopTimer(LoopTimerConfig(rate_hz=120.0), clock)
    t0 = clock.t_ns
    # Tick 10 works 10 ms (one overrun), tick 20 works 30 ms (overrun, 2 whole periods skipped).
    starts = run(timer, clock, 40, slow={10: 10_000_000, 20: 30_000_000})
    stats = timer.stats()
    assert stats.overruns == 2
    assert stats.skipped == 2
    late = sorted(stats.wake_errors_ns)[-2:]  # the two late starts, measured from their deadlines
    assert late[0] == pytest.approx(10_000_000 - PERIOD, abs=5_000)
    assert late[1] == pytest.approx(30_000_000 - 3 * PERIOD, abs=5_000)
    # After the skips, ticks land on the original grid again.
    phase = (np.array(starts[25:]) - t0) % PERIOD
    assert np.all(phase < 3_000)


def test_config_is_validated() -> None:
    with pytest.raises(ValueError):
        LoopTimerConfig(rate_hz=0)
    with pytest.raises(ValueError):
        LoopTimerConfig(spin_ns=-1)
    with pytest.raises(RuntimeError):
        LoopTimer(LoopTimerConfig(), SyntheticClock()).wait()


class RecordingClock(SyntheticClock):
    """A synthetic clock that notes the interpreter's switch interval at each sleep."""

    def __init__(self) -> None:
        super().__init__()
        self.intervals: list[float] = []

    def sleep_ns(self, duration_ns: int) -> None:
        import sys

        self.intervals.append(sys.getswitchinterval())
        super().sleep_ns(duration_ns)


def test_the_switch_interval_is_short_while_the_loop_sleeps_and_long_while_it_holds_the_lock() -> None:
    import sys

    from teleop_rt.timing import SwitchIntervalClock

    before = sys.getswitchinterval()
    inner = RecordingClock()
    try:
        timer = LoopTimer(LoopTimerConfig(rate_hz=120.0), SwitchIntervalClock(inner, 0.0002, 0.004))
        timer.start()
        for _ in range(5):
            timer.wait()
            assert sys.getswitchinterval() == pytest.approx(0.004)  # woken: the tick holds the lock
            inner.advance(1_000_000)
        assert inner.intervals == [pytest.approx(0.0002)] * 5  # every sleep with the short one
    finally:
        sys.setswitchinterval(before)
    with pytest.raises(ValueError):
        SwitchIntervalClock(inner, 0.0002, 0.0)
    with pytest.raises(ValueError):
        SwitchIntervalClock(inner, float("nan"), 0.004)


def test_a_saved_switch_interval_restores_to_itself() -> None:
    import sys

    from teleop_rt.timing import set_switch_interval

    before = sys.getswitchinterval()
    try:
        set_switch_interval(0.0002)
        saved = sys.getswitchinterval()
        assert round(saved * 1e6) == 200  # sys.setswitchinterval(0.0002) then back its own reading gives 199 us, then 198
        for _ in range(5):
            set_switch_interval(sys.getswitchinterval())
        assert sys.getswitchinterval() == saved
    finally:
        set_switch_interval(before)
