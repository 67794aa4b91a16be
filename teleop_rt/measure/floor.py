"""The machine's own floor, measured beside every timing figure: what no layout of ours can beat.

These machines are virtual; their host takes the CPU away at times. Two
probes run in a child process with no project code (a plain ``python -c``),
one after the other:

* **spin gaps**: a thread that does nothing but read the monotonic clock
  records every gap between two reads longer than ``gap_threshold_us``:
  how often and for how long the CPU was taken away.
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

from kinematics.support.samples import summarise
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
if mode == "spin":
    end = now() + int(seconds * 1e9)
    last = now()
    while last < end:
        t = now()
        if t - last > threshold_ns:
            out.append(t - last)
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
print(json.dumps({"scheduling": fifo, "samples": out, "overshoot": overshoot}))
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

    @property
    def stolen_fraction(self) -> float:
        """The share of the spin probe's time the CPU was away in gaps over the threshold."""
        return float(self.spin_gaps_us.sum() / 1e6 / self.spin_seconds) if self.spin_seconds > 0 else 0.0

    def figures(self) -> dict[str, Figure]:
        """``floor_spin_gap`` and ``floor_sleep_wake_error``, for a report's baselines."""
        gaps = self.spin_gaps_us if self.spin_gaps_us.size else np.zeros(1)
        over = self.sleep_overshoot_us if self.sleep_overshoot_us.size else np.zeros(1)
        return {
            "floor_spin_gap": Figure.of(gaps, "us"),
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
            f"{(g.max() if g.size else 0) / 1e3:.2f} ms); bare 120 Hz sleep loop ({self.scheduling}) wake-up error median "
            f"{wake.median if wake else math.nan:.1f} us, p99 {wake.p99 if wake else math.nan:.1f} us; its sleeps "
            f"returned {over.median if over else 0:.0f} us late at the median, "
            f"{over.p99 if over else 0:.0f} us at p99"
        )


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
    )


def add_floor_to(report: StageReport, floor: MachineFloor) -> None:
    """The floor's figures among a report's baselines, and its note."""
    report.baselines.update(floor.figures())
    report.notes.append(floor.note())
