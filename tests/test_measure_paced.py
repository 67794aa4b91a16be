"""Paced timing (teleop_rt.measure.paced), the floor's loss per compute, and the loop report's floor goals.

No timing thresholds: paced runs are real (a few ticks at 120 Hz) and only their shape is checked; the floor
arithmetic and the goals are checked exactly on synthetic gaps and figures.
"""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest

from teleop_rt.measure.floor import MachineFloor
from teleop_rt.measure.loop_report import TICK_FLOOR_KEY, WAKE_FLOOR_KEY, add_floor, add_ik_alone
from teleop_rt.measure.paced import MAX_PACED_TICKS, PacedConfig, PacedRun, time_paced
from teleop_rt.measure.report import Figure, StageReport


def test_time_paced_calls_in_order_on_its_own_thread_and_times_the_kept_calls() -> None:
    seen: list[tuple[int, str]] = []
    run = time_paced(lambda k: seen.append((k, threading.current_thread().name)), PacedConfig(ticks=20, warmup=5, realtime=False))
    assert [k for k, _ in seen] == list(range(20))
    assert {name for _, name in seen} == {"paced-probe"}  # not the caller's thread: its scheduling is left alone
    assert len(run.times_us) == 15 and len(run.wake_errors_us) == 15
    assert all(0 <= t < math.inf for t in run.times_us)
    assert all(math.isfinite(w) and w >= 0 for w in run.wake_errors_us)  # the timer never starts a tick early
    assert run.overruns >= 0 and run.scheduling
    assert "15 calls" in run.describe()


def test_time_paced_keeps_at_least_half_and_reraises_in_the_caller() -> None:
    assert PacedConfig(ticks=3, warmup=12).kept == 2
    assert len(time_paced(lambda k: None, PacedConfig(ticks=1, realtime=False)).times_us) == 1

    def boom(k: int) -> None:
        if k == 2:
            raise KeyError("solver broke")

    with pytest.raises(KeyError, match="solver broke"):
        time_paced(boom, PacedConfig(ticks=5, realtime=False))


@pytest.mark.parametrize(
    "kwargs",
    [
        {"ticks": 0},
        {"ticks": -1},
        {"ticks": MAX_PACED_TICKS + 1},
        {"ticks": True},
        {"ticks": 2.0},
        {"warmup": -1},
        {"rate_hz": 0.0},
        {"rate_hz": float("nan")},
    ],
)
def test_paced_config_refuses_bad_values(kwargs: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        PacedConfig(**kwargs)  # type: ignore[arg-type]  # wrong types on purpose


def _floor(gaps_us: list[float], ends_us: list[float], seconds: float = 0.01, wake_p99: float = 2.0) -> MachineFloor:
    return MachineFloor(
        spin_seconds=seconds,
        spin_gaps_us=np.asarray(gaps_us, dtype=np.float64),
        gap_threshold_us=50.0,
        sleep_wake_errors_us=np.full(100, wake_p99),
        sleep_overshoot_us=np.full(100, 40.0),
        scheduling="SCHED_FIFO 50",
        spin_gap_end_us=np.asarray(ends_us, dtype=np.float64),
    )


def test_loss_per_compute_counts_each_gap_whole_in_the_computes_it_falls_into() -> None:
    # 10 ms probe, sampled every 10 us: a 100 us gap at 950-1050 us and a 2.5 ms gap at 3500-6000 us.
    floor = _floor([2500.0, 100.0], [6000.0, 1050.0])
    loss = floor.loss_per_compute_us(1000.0, 10.0)
    assert loss.size == 1000 - 10 - 250  # starts inside a gap are left out
    assert np.count_nonzero(loss == 100.0) == 95  # starts 0..940 us: the short gap begins within 1 ms
    assert np.count_nonzero(loss == 2500.0) == 99  # starts 2510..3490 us: the long one, paid whole
    assert np.count_nonzero(loss) == 95 + 99
    assert floor.figures()["floor_steal_1ms"].max == 2500.0
    assert "a 1 ms compute lost time in" in floor.note()
    quiet = _floor([], []).loss_per_compute_us()
    assert quiet.size == 1000 and not quiet.any()
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError):
            floor.loss_per_compute_us(bad)
        with pytest.raises(ValueError):
            floor.loss_per_compute_us(1000.0, bad)


def _loop_report(tick_us: list[float], wake_us: list[float], ik_us: list[float]) -> StageReport:
    report = StageReport("loop")
    report.figures["wake_error"] = Figure.of(wake_us, "us")
    report.figures["tick_compute"] = Figure.of(tick_us, "us")
    report.figures["stage_ik"] = Figure.of(ik_us, "us")
    return report


def test_the_floor_goals_are_ratios_and_budgets_with_a_verdict() -> None:
    report = _loop_report(tick_us=[900.0] * 100, wake_us=[2.5] * 100, ik_us=[500.0] * 100)
    add_floor(report, _floor([100.0], [1050.0], wake_p99=2.0))  # loss per 1 ms compute: p99 100 us
    add_ik_alone(report, PacedRun(times_us=[600.0] * 50, wake_errors_us=[0.1] * 50, overruns=0, scheduling="SCHED_OTHER"))
    wake = report.budgets[WAKE_FLOOR_KEY]
    assert (wake.limit, wake.value, wake.holds) == (pytest.approx(3.0), 2.5, True)
    assert report.ratios["wake_error/floor_sleep_wake_error"] == pytest.approx(1.25)
    steal = report.baselines["floor_steal_1ms"].p99
    assert steal == 100.0
    tick = report.budgets[TICK_FLOOR_KEY]
    assert (tick.limit, tick.value, tick.holds) == (pytest.approx(600.0 + steal), 900.0, False)
    assert report.ratios["tick_compute/ik_alone_paced+floor_steal_1ms"] == pytest.approx(900.0 / 700.0)
    assert report.ratios["stage_ik/ik_alone_paced"] == pytest.approx(500.0 / 600.0)
    assert report.baselines["ik_alone_paced"].n == 50
    notes = "\n".join(report.notes)
    assert "goal < 1.5: holds" in notes and "goal < 1: missed" in notes and "absolute budget p99 < 1000 us: holds" in notes


def test_without_a_floor_the_tick_goal_is_left_out_with_a_note() -> None:
    report = _loop_report(tick_us=[900.0] * 10, wake_us=[2.5] * 10, ik_us=[500.0] * 10)
    add_ik_alone(report, PacedRun(times_us=[600.0] * 5, wake_errors_us=[0.1] * 5, overruns=0, scheduling="SCHED_OTHER"))
    assert TICK_FLOOR_KEY not in report.budgets and "ik_alone_paced" in report.baselines
    assert any("not checked" in n for n in report.notes)
