"""The machine's own floor, measured beside every timing figure: what no layout of ours can beat.

These machines are virtual; their host takes the CPU away at times. Two
probes run in a child process with no project code (a plain ``python -c``),
one after the other:

* **spin gaps**: a thread that does nothing but read the monotonic clock
  records every gap between two reads longer than ``gap_threshold_us``:
  how often and for how long the CPU was taken away; and from them
  ``floor_steal_1ms``, what the host takes from a compute of the tick
  budget's length (1 ms) started at a moment the probe ran (the gaps that
  begin within it), the floor the tick is compared with.
* **bare sleep loop**: a 120 Hz loop on absolute deadlines, ``SCHED_FIFO``
  where permitted, sleeping to 0.3 ms before each deadline and spinning the
  rest (the control loop's own pacing, without the loop): its wake-up
  errors are the floor the loop's are compared with.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import dataclass

import numpy as np

from kinematics.support.samples import percentile, summarise
from teleop_rt.measure.report import Figure, StageReport

_PROBE = r"""
import json, os, sys, time
mode, seconds, threshold_ns, period_ns, spin_ns = sys.argv[1], float(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
fifo = "not permitted"
try:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
    fifo = "SCHED_FIFO 50"
except (AttributeError, PermissionError, OSError):
    pass
out, overshoot = [], []
now = time.monotonic_ns
at = []
if mode == "spin":
    start = now()
    end = start + int(seconds * 1e9)
    last = start
    while last < end:
        t = now()
        if t - last > threshold_ns:
            out.append(t - last)
            at.append(t - start)
        last = t
else:
    deadline = now() + period_ns
    end = deadline + int(seconds * 1e9)
    while deadline < end:
        remaining = deadline - now() - spin_ns
        if remaining > 0:
            time.sleep(remaining / 1e9)
            overshoot.append(now() - (deadline - spin_ns))
        t = now()
        while t < deadline:
            t = now()
        out.append(t - deadline)
        deadline += period_ns
        while deadline < now():  # missed whole periods are skipped, as the loop's timer does
            deadline += period_ns
print(json.dumps({"scheduling": fifo, "samples": out, "overshoot": overshoot, "at": at}))
"""


@dataclass(frozen=True)
class MachineFloor:
    """What the machine itself did during the probes."""

    spin_seconds: float
    spin_gaps_us: np.ndarray  # every gap over the threshold [us]
    gap_threshold_us: float
    sleep_wake_errors_us: np.ndarray  # the bare loop's wake-up errors [us]
    sleep_overshoot_us: np.ndarray  # how late its time.sleep calls returned [us]
    scheduling: str
    spin_gap_end_us: np.ndarray | None = None  # when each gap ended, from the probe's start [us]

    def loss_per_compute_us(self, compute_us: float = 1000.0, step_us: float = 10.0) -> np.ndarray:
        """What the host takes from a compute of ``compute_us`` started at a moment the spin probe ran [us].

        One sample per ``step_us`` of the probe at which it was running (moments inside a gap are left out: no
        compute starts there): the summed length of the gaps that begin within ``compute_us`` after it. A gap is
        paid whole by the compute it falls into, however long; how often one falls into a compute of that length
        is what the gap lengths alone do not say.

        Raises:
            ValueError: a length or step that is not a positive number, or a floor without gap end times.
        """
        for name, value in (("compute_us", compute_us), ("step_us", step_us)):
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number of us, got {value!r}")
        if self.spin_gap_end_us is None:
            raise ValueError("this floor has no gap end times")
        order = np.argsort(self.spin_gap_end_us - self.spin_gaps_us)
        starts = (self.spin_gap_end_us - self.spin_gaps_us)[order]
        ends = self.spin_gap_end_us[order]
        summed = np.concatenate([[0.0], np.cumsum(self.spin_gaps_us[order])])
        t = np.arange(0.0, self.spin_seconds * 1e6, step_us)
        inside = np.searchsorted(starts, t, "right") - 1  # the last gap starting at or before t
        running = (inside < 0) | (t >= ends[np.clip(inside, 0, None)]) if starts.size else np.ones(t.size, dtype=bool)
        t = t[running]
        lo, hi = np.searchsorted(starts, t, "left"), np.searchsorted(starts, t + compute_us, "left")
        return summed[hi] - summed[lo] if t.size else np.zeros(1)

    @property
    def stolen_fraction(self) -> float:
        """The share of the spin probe's time the CPU was away in gaps over the threshold."""
        return float(self.spin_gaps_us.sum() / 1e6 / self.spin_seconds) if self.spin_seconds > 0 else 0.0

    def figures(self) -> dict[str, Figure]:
        """``floor_spin_gap``, ``floor_steal_1ms``, ``floor_sleep_wake_error`` and its overshoot, for a report's baselines."""
        gaps = self.spin_gaps_us if self.spin_gaps_us.size else np.zeros(1)
        over = self.sleep_overshoot_us if self.sleep_overshoot_us.size else np.zeros(1)
        steal = {} if self.spin_gap_end_us is None else {"floor_steal_1ms": Figure.of(self.loss_per_compute_us(1000.0), "us")}
        return {
            "floor_spin_gap": Figure.of(gaps, "us"),
            **steal,
            "floor_sleep_wake_error": Figure.of(self.sleep_wake_errors_us, "us"),
            "floor_sleep_overshoot": Figure.of(over, "us"),
        }

    def note(self) -> str:
        g = self.spin_gaps_us
        wake = summarise(self.sleep_wake_errors_us) if self.sleep_wake_errors_us.size else None
        over = summarise(self.sleep_overshoot_us) if self.sleep_overshoot_us.size else None
        return (
            f"machine floor (a child process, no project code): spin probe {self.spin_seconds:g} s saw {g.size} gaps over "
            f"{self.gap_threshold_us:g} us ({g.sum() / 1e3:.1f} ms in all, {100 * self.stolen_fraction:.2f} %, longest "
            f"{(g.max() if g.size else 0) / 1e3:.2f} ms{self._steal_note()}); bare 120 Hz sleep loop ({self.scheduling}) wake-up error median "
            f"{wake.median if wake else math.nan:.1f} us, p99 {wake.p99 if wake else math.nan:.1f} us; its sleeps "
            f"returned {over.median if over else 0:.0f} us late at the median, "
            f"{over.p99 if over else 0:.0f} us at p99"
        )

    def _steal_note(self) -> str:
        if self.spin_gap_end_us is None:
            return ""
        loss = self.loss_per_compute_us(1000.0)
        return f"; a 1 ms compute lost time in {100 * float(np.mean(loss > 0)):.1f} % of starts, p99 {percentile(loss, 99):.0f} us"


def measure_floor(seconds: float = 2.0, gap_threshold_us: float = 50.0, rate_hz: float = 120.0, spin_us: float = 300.0) -> MachineFloor:
    """Run both probes for ``seconds`` each in a child process.

    Raises:
        RuntimeError: the probe process failed.
    """

    def probe(mode: str) -> dict[str, object]:
        args = [
            sys.executable,
            "-c",
            _PROBE,
            mode,
            str(seconds),
            str(int(gap_threshold_us * 1e3)),
            str(int(round(1e9 / rate_hz))),
            str(int(spin_us * 1e3)),
        ]
        proc = subprocess.run(args, capture_output=True, text=True, timeout=seconds + 60)
        if proc.returncode != 0:
            raise RuntimeError(f"machine floor probe ({mode}) failed: {proc.stderr.strip()[-500:]}")
        result: dict[str, object] = json.loads(proc.stdout)
        return result

    spin, sleep = probe("spin"), probe("sleep")
    return MachineFloor(
        spin_seconds=seconds,
        spin_gaps_us=np.asarray(spin["samples"], dtype=np.float64) / 1e3,
        gap_threshold_us=gap_threshold_us,
        sleep_wake_errors_us=np.asarray(sleep["samples"], dtype=np.float64) / 1e3,
        sleep_overshoot_us=np.asarray(sleep["overshoot"], dtype=np.float64) / 1e3,
        scheduling=str(sleep["scheduling"]),
        spin_gap_end_us=np.asarray(spin["at"], dtype=np.float64) / 1e3,
    )


def add_floor_to(report: StageReport, floor: MachineFloor) -> None:
    """The floor's figures among a report's baselines, and its note."""
    report.baselines.update(floor.figures())
    report.notes.append(floor.note())
