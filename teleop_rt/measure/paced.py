"""A call timed the way the control loop makes it: once per period, the thread idle in between.

Back-to-back timing (one call straight after the other) keeps the CPU's caches,
TLB and branch predictors full of the solver's own code and data. The control
loop calls it once per 1/120 s and waits the rest of the period; on these
virtual machines (no cpuidle driver) an idle vCPU halts and the host runs
other work on the core, so every tick starts with those caches cold. On the
project's 2-core VM the same IK targets cost ~200 us median back-to-back and
~480 us paced at 120 Hz, with nothing else running: the paced figure is what a
tick can reach, the back-to-back one is not.

:func:`time_paced` times a call paced as ``ControlLoop.run`` paces its tick:
a :class:`~teleop_rt.timing.LoopTimer` with the loop's settings (absolute
deadlines, sleep to 0.3 ms before each, spin the rest), on a thread of its own
with the loop thread's realtime settings (``SCHED_FIFO`` 50 and locked memory
where permitted) when asked, and nothing else done between calls.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from drivers.realtime import apply_realtime, scheduling
from teleop_rt.process_realtime import loop_settings
from teleop_rt.timing import LoopTimer, LoopTimerConfig

RATE_HZ = 120.0  # the loop's rate (LoopConfig default)
MAX_PACED_TICKS = 72_000  # 10 min at 120 Hz per paced run
WHY = (
    "paced: one call per 1/120 s period, the thread sleeping then spinning to each absolute deadline as the loop's "
    "LoopTimer does, nothing else between calls; between two calls the thread waits ~8 ms (an idle vCPU halts and the "
    "host runs other work; on a busy one other processes run), so each call starts with caches, TLB and branch "
    "predictors cold: the paced figure is what the "
    "loop's tick pays, the back-to-back one is the solver's best case"
)


@dataclass(frozen=True)
class PacedConfig:
    """How a call is paced."""

    ticks: int = 1200  # calls (10 s at 120 Hz)
    warmup: int = 12  # calls discarded first (0.1 s)
    rate_hz: float = RATE_HZ
    realtime: bool = True  # the loop thread's settings (SCHED_FIFO 50, mlockall) where permitted

    def __post_init__(self) -> None:
        for name in ("ticks", "warmup"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"{name} must be a non-negative int, got {value!r}")
        if not 1 <= self.ticks <= MAX_PACED_TICKS:
            raise ValueError(f"ticks must be in [1, {MAX_PACED_TICKS}], got {self.ticks}")
        LoopTimerConfig(rate_hz=self.rate_hz)  # raises on a bad rate

    @property
    def kept(self) -> int:
        """Calls timed after the warm-up (at least one)."""
        return self.ticks - min(self.warmup, self.ticks // 2)


@dataclass(frozen=True)
class PacedRun:
    """What one paced run measured."""

    times_us: list[float]  # each kept call's wall time
    wake_errors_us: list[float]  # the timer's wake-up errors of the kept calls
    overruns: int  # calls that ended after the next deadline
    scheduling: str  # what the pacing thread ran with

    def describe(self) -> str:
        """A few words for a note."""
        return f"{len(self.times_us)} calls, {self.overruns} overruns, {self.scheduling}"


def time_paced(call: Callable[[int], object], config: PacedConfig | None = None) -> PacedRun:
    """Call ``call(k)`` for ``k`` in ``range(config.ticks)``, one per period, and time each call.

    Runs on a thread of its own (so the realtime settings stay off the caller's) and waits for it.

    Raises:
        whatever ``call`` raised, in the caller's thread.
    """
    cfg = config or PacedConfig()
    n_warm = cfg.ticks - cfg.kept
    times: list[float] = []
    failure: list[BaseException] = []
    scheduling = ["unknown"]
    timer = LoopTimer(LoopTimerConfig(rate_hz=cfg.rate_hz, history=cfg.ticks))

    def run() -> None:
        try:
            if cfg.realtime:
                apply_realtime(loop_settings())
            scheduling[0] = thread_scheduling()
            timer.start()
            for k in range(cfg.ticks):
                timer.wait()
                t0 = time.perf_counter_ns()
                call(k)
                t1 = time.perf_counter_ns()
                if k >= n_warm:
                    times.append((t1 - t0) / 1e3)
        except BaseException as exc:  # re-raised in the caller's thread
            failure.append(exc)

    worker = threading.Thread(target=run, name="paced-probe", daemon=True)
    worker.start()
    worker.join()
    if failure:
        raise failure[0]
    wake = timer.stats()
    wakes = [float(e) / 1e3 for e in wake.wake_errors_ns[n_warm:]]
    return PacedRun(times_us=times, wake_errors_us=wakes, overruns=wake.overruns, scheduling=scheduling[0])


def thread_scheduling() -> str:
    """The calling thread's scheduling in a few words (``SCHED_FIFO 50``, ``SCHED_OTHER``)."""
    s = scheduling()
    policy = str(s["policy"])
    return f"{policy} {s['priority']}" if policy in ("SCHED_FIFO", "SCHED_RR") else policy


__all__ = ["MAX_PACED_TICKS", "WHY", "PacedConfig", "PacedRun", "thread_scheduling", "time_paced"]
