"""`teleop-rt measure loop` as a user runs it: a subprocess over the real runtime, the JSON shape, the PNG.

No timing thresholds: the figures are whatever this (shared, noisy) machine
gives; only their shape, order and consistency are checked. The drift and
period-error arithmetic is checked exactly on synthetic tick starts.
"""

from __future__ import annotations

import json
import math
import subprocess
from pathlib import Path

import numpy as np
import pytest

from teleop_rt.measure.loop_phases import schedule_errors
from teleop_rt.measure.loop_stage import LoopBenchConfig, default_png_path
from tests.helpers import run_cli

FIGURE_KEYS = {"unit", "median", "p99", "max", "n"}
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def measured(tmp_path_factory: pytest.TempPathFactory) -> tuple[subprocess.CompletedProcess[str], dict, Path]:
    out = tmp_path_factory.mktemp("measure_loop")
    proc = run_cli("measure", "loop", "--duration", "2", "--no-render", "--json", str(out / "x.json"), "--png", str(out / "x.png"))
    assert proc.returncode == 0, proc.stderr
    return proc, json.loads((out / "x.json").read_text()), out / "x.png"


def test_measure_loop_writes_the_stable_json_shape(measured: tuple[subprocess.CompletedProcess[str], dict, Path]) -> None:
    proc, data, _ = measured
    assert set(data) == {"stage", "machine", "figures", "baselines", "ratios", "budgets"}
    assert data["stage"] == "loop"
    stages = ("stage_retarget", "stage_ik", "stage_smoothing", "stage_backend_io")
    for name in ("wake_error", "period_error", "tick_compute", *stages, "overrun_percent", "drift"):
        assert name in data["figures"], name
    for name in ("naive_wake_error_vs_grid", "naive_period_error", "naive_tick_compute"):
        assert name in data["baselines"], name
    for group in ("figures", "baselines"):
        for name, fig in data[group].items():
            assert set(fig) == FIGURE_KEYS, name
            assert fig["n"] > 0, name
            assert fig["median"] <= fig["p99"] <= fig["max"], name
    # The same loop ran the same tick work in both phases: every stage was timed in both.
    assert data["figures"]["tick_compute"]["median"] > 0 and data["baselines"]["naive_tick_compute"]["median"] > 0
    assert {"wake_error/naive_wake_error_vs_grid", "period_error/naive_period_error"} <= set(data["ratios"])
    assert {"wake_error.p99", "tick_compute.p99", "overrun_percent.max"} <= set(data["budgets"])
    assert data["budgets"]["wake_error.p99"]["limit"] == 250.0
    assert data["budgets"]["tick_compute.p99"]["limit"] == 1000.0
    for name, budget in data["budgets"].items():
        assert set(budget) == {"limit", "value", "holds"}, name
        assert isinstance(budget["holds"], bool)
        assert budget["holds"] == (budget["value"] < budget["limit"]), name
    # The printed table carries p99.9 and says which budgets hold.
    assert "p99.9" in proc.stdout and "wake_error" in proc.stdout
    assert "budgets:" in proc.stdout and "hold" in proc.stdout
    # Issue 13's goals against the floor measured in the same run: ratios, budgets, a verdict line each.
    alone = data["baselines"]["ik_alone_paced"]
    assert alone["n"] == 2 * 120 - 12 and 0 < alone["median"] <= alone["p99"] < math.inf  # 2 s paced, warm-up left out
    assert "floor_steal_1ms" in data["baselines"]
    tick_goal = data["budgets"]["tick_compute.p99_vs_ik_alone_plus_floor"]
    assert tick_goal["value"] == data["figures"]["tick_compute"]["p99"]
    assert tick_goal["limit"] == pytest.approx(alone["p99"] + data["baselines"]["floor_steal_1ms"]["p99"])
    wake_goal = data["budgets"]["wake_error.p99_vs_floor"]
    assert wake_goal["limit"] == pytest.approx(1.5 * data["baselines"]["floor_sleep_wake_error"]["p99"])
    for ratio in ("tick_compute/ik_alone_paced+floor_steal_1ms", "wake_error/floor_sleep_wake_error", "stage_ik/ik_alone_paced"):
        assert 0 < data["ratios"][ratio] < math.inf, ratio
    assert "tick compute p99" in proc.stdout and "(goal < 1: " in proc.stdout
    assert "wake-up error p99 / the bare sleep loop's" in proc.stdout and "(goal < 1.5: " in proc.stdout


def test_measure_loop_writes_a_png(measured: tuple[subprocess.CompletedProcess[str], dict, Path]) -> None:
    _, _, png = measured
    assert png.read_bytes()[:8] == PNG_MAGIC


BAD_FLAGS = [["--duration", v] for v in ("-1", "nan", "abc", "inf", "1e9")] + [["--seed", "-3"]]
BAD_FLAGS += [["--ik-probe-ticks", v] for v in ("-1", "abc", "2.5", "99999999")]


@pytest.mark.parametrize("args", BAD_FLAGS)
def test_bad_flags_get_a_clear_error(args: list[str]) -> None:
    proc = run_cli("measure", "loop", *args, timeout=60)
    assert proc.returncode == 2
    assert "error" in proc.stderr.lower()
    assert "Traceback" not in proc.stderr


def test_schedule_errors_on_a_perfect_grid() -> None:
    period = 8_333_333
    starts = 5_000 + np.arange(100, dtype=np.int64) * period
    e = schedule_errors(starts, period)
    assert e.drift_ns == 0
    assert not e.grid_error_ns.any() and not e.period_error_ns.any()
    assert e.period_error_ns.size == 99 and e.grid_error_ns.size == 100


def test_schedule_errors_of_a_naive_loop_grow_without_bound() -> None:
    # Every tick starts 1 ms later than one period after the previous one (tick work + oversleep).
    period, late = 1_000_000, 100_000
    starts = np.cumsum(np.full(50, period + late, dtype=np.int64))
    e = schedule_errors(starts, period)
    assert (e.period_error_ns == late).all()
    assert e.grid_error_ns.tolist() == [k * late for k in range(50)]
    assert e.drift_ns == 49 * late


def test_schedule_errors_with_absolute_deadlines_do_not_drift() -> None:
    # Jittered wake-ups on absolute deadlines: the grid error is the jitter itself, drift the last minus the first.
    period = 1_000_000
    jitter = np.array([30, 0, 250, 10, 5, 40], dtype=np.int64)
    starts = 7 + np.arange(jitter.size, dtype=np.int64) * period + jitter
    e = schedule_errors(starts, period)
    assert e.grid_error_ns.tolist() == (jitter - jitter[0]).tolist()
    assert e.drift_ns == jitter[-1] - jitter[0] == 10
    assert e.period_error_ns.tolist() == np.abs(np.diff(jitter)).tolist()
    # A skipped period shows as one whole period of drift.
    skipped = np.append(starts, starts[-1] + 2 * period)
    assert schedule_errors(skipped, period).drift_ns == 10 + period


def test_schedule_errors_refuse_bad_input() -> None:
    with pytest.raises(ValueError):
        schedule_errors([1], 10)
    with pytest.raises(ValueError):
        schedule_errors([1, 2], 0)
    with pytest.raises(ValueError):
        schedule_errors([5, 3], 10)


def test_config_bounds() -> None:
    for bad in (0.0, -1.0, float("nan"), float("inf"), 1e9):
        with pytest.raises(ValueError):
            LoopBenchConfig(duration_s=bad)
    with pytest.raises(ValueError):
        LoopBenchConfig(seed=-1)
    for bad_ticks in (-1, 10**9, 2.5, True):
        with pytest.raises(ValueError, match="ik_probe_ticks"):
            LoopBenchConfig(ik_probe_ticks=bad_ticks)  # type: ignore[arg-type]  # wrong types on purpose
    assert default_png_path(Path("a/b.json")) == Path("a/b.png")
    assert default_png_path(None) == Path("out/measure_loop.png")


def test_phase_drift_leaves_out_skipped_periods() -> None:
    from teleop_rt.measure.loop_phases import PhaseResult

    period = round(1e9 / 120)
    starts = np.array([0, period, 2 * period + 40, 4 * period + 25], dtype=np.int64)  # one period skipped before the last tick
    empty = np.zeros(0, dtype=np.int64)
    phase = PhaseResult(name="ours", starts_ns=starts, stages_ns={}, arrival_to_command_ns=empty, wall_s=0.0, skipped=1)
    assert phase.schedule.drift_ns == period + 25
    assert phase.phase_drift_ns == 25


def test_measure_loop_with_the_stand_in_as_its_own_process() -> None:
    """``--backend zenoh``: the same loop, its commands crossing Zenoh to ``driver sim`` in another process."""
    from teleop_rt.measure.loop_stage import LoopBenchConfig, run_loop_stage

    result = run_loop_stage(LoopBenchConfig(duration_s=1.5, render=False, realtime=False, backend="zenoh"), progress=None)
    report = result.report
    assert report.figures["arrival_to_command"].n > 0  # the robot engaged and tracked
    assert report.figures["stage_backend_io"].median > 0
    assert any("own process, over Zenoh" in note for note in report.notes)
    with pytest.raises(ValueError, match="backend"):
        LoopBenchConfig(backend="ros")


def _largest_phase_gap_ms(rate_hz: float, seconds: float) -> float:
    """The widest stretch of the 120 Hz tick that no sample of a ``rate_hz`` sender lands in over ``seconds``."""
    tick_s = 1.0 / 120.0
    phases = np.sort(np.mod(np.arange(int(seconds * rate_hz)) / rate_hz, tick_s))
    return float(np.max(np.diff(np.concatenate([phases, [phases[0] + tick_s]])))) * 1e3


def test_the_built_in_operators_default_rate_sweeps_every_phase_of_the_tick() -> None:
    """arrival -> command depends on where in the tick a sample lands: the benchmarks' operator must visit all of it."""
    from teleop_rt.demo import OPERATOR_RATE_HZ
    from teleop_rt.demo.run import DemoConfig
    from teleop_rt.measure.chain_stage import ChainBenchConfig

    assert DemoConfig().operator_rate_hz == LoopBenchConfig().operator_rate_hz == OPERATOR_RATE_HZ
    assert ChainBenchConfig().operator_rate_hz == OPERATOR_RATE_HZ
    assert _largest_phase_gap_ms(OPERATOR_RATE_HZ, 10.0) < 0.05  # a 10 s run leaves no 50 us of the tick unvisited
    assert _largest_phase_gap_ms(72.0, 20.0) > 2.7  # exactly 72 Hz: three points 2.8 ms apart, whatever the length
    assert _largest_phase_gap_ms(60.0, 20.0) > 8.3  # a divisor of 120: one point
