"""Load beside a benchmark: busy-spinning processes (CPU contention) and the policy inferring at 10 Hz.

Both are context managers that start their load on entry and stop it,
bounded, on exit; both report what they did, so a report can say what the
figures were measured beside.
"""

from __future__ import annotations

import logging
import math
import multiprocessing
import threading
import time
from pathlib import Path
from typing import Any, Self

import numpy as np

from kinematics.support.samples import summarise

log = logging.getLogger(__name__)


def _spin(stop: Any) -> None:  # pragma: no cover - runs in a child process
    x = 0
    while not stop.is_set():
        for _ in range(100_000):
            x = (x * 1103515245 + 12345) & 0x7FFFFFFF


class BusyLoad:
    """``n`` processes spinning on the CPUs until exit (bounded: they are daemons of this process)."""

    def __init__(self, n: int) -> None:
        if isinstance(n, bool) or not isinstance(n, int) or not 0 <= n <= 256:
            raise ValueError(f"busy processes must be an int in [0, 256], got {n!r}")
        self.n = n
        ctx = multiprocessing.get_context("spawn")
        self._stop = ctx.Event()
        self._procs = [ctx.Process(target=_spin, args=(self._stop,), daemon=True, name=f"busy-{i}") for i in range(n)]

    def __enter__(self) -> Self:
        for p in self._procs:
            p.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        for p in self._procs:
            p.join(5.0)
            if p.is_alive():
                p.terminate()
                p.join(5.0)


def neutral_state_history(frames: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """A valid policy history (state, target pose): head level, hands in front, the mouse on the table."""
    from policy.dataset.features import TASK_NAMES

    state = np.zeros(len(TASK_NAMES))
    names = list(TASK_NAMES)
    for prefix in ("head", "left_ee", "right_ee"):
        qw = [i for i, n in enumerate(names) if n.startswith(prefix) and n.endswith("qw")]
        state[qw] = 1.0  # identity orientations
    target = np.array([0.6, 0.0, 0.75, 0.0, 0.0, 0.0, 1.0])
    return np.repeat(state[None], frames, axis=0), np.repeat(target[None], frames, axis=0)


class PolicyLoad:
    """A policy predicting one chunk every ``1 / rate_hz`` on a thread of this process (autonomous mode's inference).

    The chunk durations and the periods it could not keep are reported by :meth:`summary`.
    """

    def __init__(self, checkpoint: str | Path | None = None, rate_hz: float = 10.0, threads: int = 1, mood: str = "curious") -> None:
        """Args:
        checkpoint: policy checkpoint (None: the bundled one).
        rate_hz: chunks per second (the paper's 10 Hz).
        threads: torch CPU threads.
        mood: the mood asked for.

        Raises:
            ValueError: a rate outside (0, 100] Hz or threads outside [1, 64].
        """
        if not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz) and 0 < rate_hz <= 100):
            raise ValueError(f"rate_hz must be in (0, 100], got {rate_hz!r}")
        if isinstance(threads, bool) or not isinstance(threads, int) or not 1 <= threads <= 64:
            raise ValueError(f"threads must be an int in [1, 64], got {threads!r}")
        self.checkpoint, self.rate_hz, self.threads, self.mood = checkpoint, float(rate_hz), threads, mood
        self.chunk_ms: list[float] = []
        self.late = 0
        self.error: str | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def __enter__(self) -> Self:
        from policy.flow.bundle import bundled_checkpoint
        from policy.flow.inference import ChunkPolicy

        policy = ChunkPolicy.load(self.checkpoint or bundled_checkpoint(), threads=self.threads)
        state, target = neutral_state_history()
        policy.predict(self.mood, state, target, seed=0)  # warm-up, off the measured period
        self._thread = threading.Thread(target=self._run, args=(policy, state, target), name="policy-load", daemon=True)
        self._thread.start()
        return self

    def _run(self, policy: Any, state: np.ndarray, target: np.ndarray) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        k = 0
        try:
            while not self._stop.is_set():
                t0 = time.monotonic()
                policy.predict(self.mood, state, target, seed=k)
                t1 = time.monotonic()
                self.chunk_ms.append((t1 - t0) * 1e3)
                k += 1
                next_t += period
                if t1 > next_t:
                    self.late += 1
                    next_t = t1  # keep the rate from here, no burst of catch-up chunks
                self._stop.wait(max(0.0, next_t - time.monotonic()))
        except Exception as exc:  # noqa: BLE001 - reported in the summary; the benchmark goes on without the load
            self.error = f"{type(exc).__name__}: {exc}"
            log.warning("policy load stopped: %s", self.error)

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)

    def summary(self) -> str:
        """One line: chunks, their median / p99 time, the periods missed."""
        if not self.chunk_ms:
            return f"policy load: no chunk computed ({self.error or 'not started'})"
        s = summarise(self.chunk_ms)
        return (
            f"policy inferring beside the loop at {self.rate_hz:g} Hz in this process: {s.n} chunks, "
            f"{s.median:.1f} ms median, {s.p99:.1f} ms p99, {self.late} periods missed" + (f", stopped: {self.error}" if self.error else "")
        )
