"""Sample statistics and a ring of the newest samples: one percentile, one summary, one ring for the whole project.

* :func:`percentile` and :func:`summarise`: the statistics every benchmark figure, every
  telemetry hop and every report uses (linear interpolation, numpy's default), so a p99 in a
  report, a status message and a plot is the same number computed the same way.
* :class:`SampleRing`: the newest ``size`` integer samples (durations in ns) with a count of
  all ever added; :class:`SampleRings` keeps one per name (the loop's per-stage times).

Pure: no I/O, no threads. The rings are not locked: one writer, and a reader that takes a
copy (:meth:`SampleRing.values`) may see a sample being replaced, which statistics tolerate.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

#: The statistics of a :class:`Summary` by name, in report column order.
STATISTICS = ("median", "p90", "p99", "p99.9", "max")


def _as_array(samples: Iterable[float] | NDArray[Any]) -> NDArray[np.float64]:
    values = samples if isinstance(samples, np.ndarray) else list(samples)
    arr = np.asarray(values, dtype=np.float64).ravel()
    if arr.size == 0:
        raise ValueError("no samples to summarise")
    return arr


def percentiles(samples: Iterable[float] | NDArray[Any], qs: Iterable[float]) -> tuple[float, ...]:
    """The ``qs``-th percentiles of ``samples``, each as :func:`numpy.percentile` computes it (linear).

    One partial sort for all of them, without numpy.percentile's layers of
    Python: the loop's status computes several a few times a second, and on a
    cold CPU those layers cost a millisecond.

    Raises:
        ValueError: no samples, or a ``q`` outside [0, 100] (or not a number).
    """
    arr = _as_array(samples)
    positions = []
    for q in qs:
        if not 0.0 <= q <= 100.0:  # also refuses NaN
            raise ValueError(f"percentile must be in [0, 100], got {q}")
        virtual = (arr.size - 1) * (q / 100.0)
        below = math.floor(virtual)
        positions.append((below, min(below + 1, arr.size - 1), virtual - below))
    part = np.partition(arr, sorted({i for below, above, _ in positions for i in (below, above)})).tolist()
    out = []
    for below, above, t in positions:
        a, b = part[below], part[above]
        # numpy's lerp: from the nearer end, so t = 1 gives b exactly
        out.append(b - (b - a) * (1.0 - t) if t >= 0.5 else a + (b - a) * t)
    return tuple(out)


def percentile(samples: Iterable[float] | NDArray[Any], q: float) -> float:
    """The ``q``-th percentile of ``samples`` with linear interpolation (numpy's default).

    Raises:
        ValueError: no samples, or ``q`` outside [0, 100] (or not a number).
    """
    return percentiles(samples, (q,))[0]


@dataclass(frozen=True)
class Summary:
    """median, p90, p99, p99.9, max and count of some samples (in their unit)."""

    median: float
    p90: float
    p99: float
    p999: float
    max: float
    n: int

    def stat(self, name: str) -> float:
        """One statistic by its report name (``median``, ``p90``, ``p99``, ``p99.9``, ``max``)."""
        if name not in STATISTICS:
            raise ValueError(f"unknown statistic {name!r}; known: {', '.join(STATISTICS)}")
        return float(getattr(self, "p999" if name == "p99.9" else name))

    def as_dict(self) -> dict[str, float]:
        """``{"median", "p90", "p99", "p99.9", "max", "n"}`` (n as a float, like the rest)."""
        return {**{name: self.stat(name) for name in STATISTICS}, "n": float(self.n)}


def summarise(samples: Iterable[float] | NDArray[Any]) -> Summary:
    """The :class:`Summary` of ``samples`` (one sort for all percentiles).

    Raises:
        ValueError: no samples.
    """
    arr = _as_array(samples)
    median, p90, p99, p999, top = percentiles(arr, (50.0, 90.0, 99.0, 99.9, 100.0))
    return Summary(median=median, p90=p90, p99=p99, p999=p999, max=top, n=int(arr.size))


class SampleRing:
    """The newest ``size`` integer samples (oldest first is not guaranteed), and how many were ever added."""

    __slots__ = ("_buf", "_n")

    def __init__(self, size: int) -> None:
        """Raises: ValueError: ``size`` < 1."""
        if size < 1:
            raise ValueError(f"a sample ring holds at least 1 sample, got size {size}")
        self._buf = np.zeros(size, dtype=np.int64)
        self._n = 0

    def add(self, value: int) -> None:
        """Keep ``value``, replacing the oldest once the ring is full."""
        self._buf[self._n % self._buf.size] = value
        self._n += 1

    def values(self) -> NDArray[np.int64]:
        """A copy of the kept samples."""
        return self._buf[: min(self._n, self._buf.size)].copy()

    def newest(self, k: int) -> NDArray[np.int64]:
        """A copy of the newest ``min(k, kept)`` samples, oldest first (a short window of a long ring, cheaply).

        Raises:
            ValueError: ``k`` < 1.
        """
        if k < 1:
            raise ValueError(f"newest needs k >= 1, got {k}")
        size = self._buf.size
        k = min(k, self._n, size)
        end = self._n % size
        if k <= end:
            return self._buf[end - k : end].copy()
        return np.concatenate([self._buf[size - (k - end) :], self._buf[:end]])

    @property
    def count(self) -> int:
        """Samples ever added (kept or replaced)."""
        return self._n

    @property
    def size(self) -> int:
        """How many samples the ring keeps."""
        return int(self._buf.size)


class SampleRings:
    """One :class:`SampleRing` of ``size`` per name (e.g. per loop stage), made on its first sample."""

    __slots__ = ("_rings", "_size")

    def __init__(self, size: int) -> None:
        """Raises: ValueError: ``size`` < 1."""
        if size < 1:
            raise ValueError(f"a sample ring holds at least 1 sample, got size {size}")
        self._size = size
        self._rings: dict[str, SampleRing] = {}

    def add(self, name: str, value: int) -> None:
        """Keep one sample of ``name``."""
        ring = self._rings.get(name)
        if ring is None:
            ring = self._rings[name] = SampleRing(self._size)
        ring.add(value)

    def samples(self, name: str) -> NDArray[np.int64]:
        """A copy of the kept samples of ``name`` (empty for a name never added)."""
        ring = self._rings.get(name)
        return ring.values() if ring is not None else np.zeros(0, dtype=np.int64)

    def newest(self, name: str, k: int) -> NDArray[np.int64]:
        """A copy of the newest ``k`` samples of ``name`` (fewer when fewer were kept; empty for a name never added)."""
        ring = self._rings.get(name)
        return ring.newest(k) if ring is not None else np.zeros(0, dtype=np.int64)

    def names(self) -> tuple[str, ...]:
        """The names with at least one sample, in the order of their first."""
        return tuple(self._rings)


__all__ = ["STATISTICS", "SampleRing", "SampleRings", "Summary", "percentile", "percentiles", "summarise"]
