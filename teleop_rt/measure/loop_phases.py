"""What one phase of ``measure loop`` measures: the tick probe (a tick observer), the phase's samples, schedule errors.

Pure helpers and the probe only; the run is :mod:`teleop_rt.measure.loop_stage`,
the report :mod:`teleop_rt.measure.loop_report`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from teleop_rt.measure.report import StageReport
from teleop_rt.observers import TickRecord

if TYPE_CHECKING:
    from teleop_rt.measure.loop_stage import LoopBenchConfig
    from teleop_rt.measure.paced import PacedRun

RATE_HZ = 120.0  # the loop's rate (LoopConfig default, the paper's)


@dataclass(frozen=True)
class ScheduleErrors:
    """Timing errors of a sequence of tick starts against a fixed period [ns]."""

    period_error_ns: NDArray[np.int64]  # (n-1,) |t_k - t_(k-1) - T|
    grid_error_ns: NDArray[np.int64]  # (n,) t_k - (t_0 + k T): lateness against the ideal grid
    drift_ns: int  # (t_last - t_first) - (n - 1) T, the last grid error


def schedule_errors(starts_ns: NDArray[np.int64] | list[int], period_ns: int) -> ScheduleErrors:
    """Period error, error against the ideal grid and drift of tick starts ``starts_ns`` (in order).

    Raises:
        ValueError: fewer than two starts, a non-positive period, or starts out of order.
    """
    t = np.asarray(starts_ns, dtype=np.int64)
    if t.ndim != 1 or t.size < 2:
        raise ValueError(f"need at least two tick starts, got {t.size}")
    if period_ns <= 0:
        raise ValueError(f"period must be > 0, got {period_ns}")
    dt = np.diff(t)
    if np.any(dt < 0):
        raise ValueError("tick starts must be in time order")
    k = np.arange(t.size, dtype=np.int64)
    grid = t - (t[0] + k * int(period_ns))
    return ScheduleErrors(period_error_ns=np.abs(dt - int(period_ns)), grid_error_ns=grid, drift_ns=int(grid[-1]))


class PhaseProbe:
    """The benchmark's tick observer: per phase, each tick's start and arrival -> command of each sample's first tick.

    A sample counts once, in the first tick that sees it, when that tick was
    active and its command went out; the last sample seen is kept across
    phases, so the naive phase does not count the one ours ended with.
    """

    def __init__(self) -> None:
        self._last_sample: int | None = None
        self.begin()

    def begin(self) -> None:
        """Start a phase: clear the notes (samples received before now are not counted)."""
        self.phase_start_ns = time.monotonic_ns()
        self.starts: list[int] = []
        self.arrival_to_command_ns: list[int] = []

    def on_tick(self, tick: TickRecord) -> None:
        self.starts.append(tick.tick_ns)
        sample_ns = tick.update.sample_ns
        fresh = sample_ns is not None and sample_ns != self._last_sample and sample_ns >= self.phase_start_ns
        self._last_sample = sample_ns
        if fresh and sample_ns is not None and tick.command_ns is not None and tick.active:
            self.arrival_to_command_ns.append(tick.command_ns - sample_ns)

    def status_fields(self) -> dict[str, object]:
        return {}


@dataclass
class PhaseResult:
    """What one phase measured (times in ns)."""

    name: str
    starts_ns: NDArray[np.int64]
    stages_ns: dict[str, NDArray[np.int64]]
    arrival_to_command_ns: NDArray[np.int64]
    wall_s: float
    wake_errors_ns: NDArray[np.int64] | None = None  # ours: the LoopTimer's own record
    overruns: int = 0
    skipped: int = 0
    timer_ticks: int = 0
    sleep_overshoot_ns: NDArray[np.int64] | None = None  # naive: time.sleep's oversleep
    schedule: ScheduleErrors = field(init=False)

    def __post_init__(self) -> None:
        self.schedule = schedule_errors(self.starts_ns, round(1e9 / RATE_HZ))

    @property
    def phase_drift_ns(self) -> int:
        """Drift less the whole periods the timer skipped (0 for the naive loop, which skips none)."""
        return self.schedule.drift_ns - self.skipped * round(1e9 / RATE_HZ)

    @property
    def achieved_rate_hz(self) -> float:
        """Ticks per second between the first and the last tick start."""
        span = int(self.starts_ns[-1] - self.starts_ns[0])
        return (self.starts_ns.size - 1) / (span / 1e9) if span > 0 else 0.0


@dataclass
class LoopBenchResult:
    """The report plus the raw samples (for the histogram)."""

    report: StageReport
    ours: PhaseResult
    naive: PhaseResult
    config: LoopBenchConfig
    ik_alone: PacedRun | None = None  # the whole-body IK alone, paced at 120 Hz in the same run (LoopBenchConfig.ik_probe_ticks)
