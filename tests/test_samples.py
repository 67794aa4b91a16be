"""kinematics.support.samples: the project's one percentile, one summary and one sample ring, on known arrays."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kinematics.support.samples import STATISTICS, SampleRing, SampleRings, percentile, percentiles, summarise
from teleop_rt.measure.report import Figure

# -- statistics on known arrays ----------------------------------------------------------------


def test_percentiles_of_a_known_ramp() -> None:
    ramp = np.arange(1, 1001, dtype=float)  # 1..1000: percentile q (linear) = 1 + q/100 * 999
    s = summarise(ramp)
    assert s.median == pytest.approx(500.5)
    assert s.p90 == pytest.approx(1 + 0.9 * 999)
    assert s.p99 == pytest.approx(1 + 0.99 * 999)
    assert s.p999 == pytest.approx(1 + 0.999 * 999)
    assert s.max == 1000.0 and s.n == 1000
    assert s.as_dict() == {"median": s.median, "p90": s.p90, "p99": s.p99, "p99.9": s.p999, "max": 1000.0, "n": 1000.0}
    assert [s.stat(name) for name in STATISTICS] == [s.median, s.p90, s.p99, s.p999, s.max]
    assert percentile([5.0], 99.9) == 5.0
    assert percentile(ramp, 0) == 1.0 and percentile(ramp, 100) == 1000.0
    assert summarise(x for x in (3.0, 1.0, 2.0)).median == 2.0  # any iterable, not only arrays


def test_percentiles_are_numpys_linear_percentiles_exactly() -> None:
    # The project's one percentile skips numpy.percentile's Python layers (the loop's status computes several);
    # it must still be the same number, bit for bit, on floats, integers and repeated values, small and large.
    rng = np.random.default_rng(3)
    ranks = (0.0, 1.0, 25.0, 33.3, 50.0, 90.0, 99.0, 99.9, 100.0)
    for n in (*range(1, 40), 1023, 1024, 4099):
        for values in (rng.normal(size=n) * 1e3, rng.integers(0, 10**9, size=n), rng.integers(0, 3, size=n)):
            assert percentiles(values, ranks) == tuple(float(np.percentile(values, q)) for q in ranks)


@pytest.mark.parametrize("q", [-1.0, 100.5, math.nan, math.inf])
def test_percentile_refuses_a_rank_outside_0_100(q: float) -> None:
    with pytest.raises(ValueError, match="percentile"):
        percentile([1.0, 2.0], q)
    with pytest.raises(ValueError, match="percentile"):
        percentiles([1.0, 2.0], (50.0, q))


def test_no_samples_and_unknown_statistics_are_refused() -> None:
    with pytest.raises(ValueError, match="no samples"):
        summarise([])
    with pytest.raises(ValueError, match="no samples"):
        percentile(np.array([]), 50)
    with pytest.raises(ValueError, match="unknown statistic"):
        summarise([1.0]).stat("p95")


def test_figure_is_the_summary() -> None:
    rng = np.random.default_rng(0)
    x = rng.exponential(100.0, 5000)
    f, s = Figure.of(x, "us"), summarise(x)
    assert (f.median, f.p99, f.max, f.n) == (s.median, s.p99, s.max, s.n)
    assert s.p99 == float(np.percentile(x, 99)) and s.median == float(np.median(x))


def test_tail_of_a_trace_with_known_outliers() -> None:
    # 10000 samples of 1.0 with exactly 5 of 100.0: 5 of 10000 is 0.05 % < 1 %, so p99 is 1; max is 100.
    x = np.ones(10000)
    x[[10, 2000, 4000, 6000, 8000]] = 100.0
    s = summarise(x)
    assert s.median == 1.0 and s.p90 == 1.0 and s.p99 == 1.0
    assert s.max == 100.0
    assert s.p999 == pytest.approx(float(np.percentile(x, 99.9)))


# -- the ring ----------------------------------------------------------------------------------


def test_ring_keeps_the_newest_samples_and_counts_all() -> None:
    ring = SampleRing(4)
    assert ring.values().size == 0 and ring.count == 0 and ring.size == 4
    for v in range(1, 4):
        ring.add(v)
    assert sorted(ring.values().tolist()) == [1, 2, 3]
    for v in range(4, 11):
        ring.add(v)
    assert sorted(ring.values().tolist()) == [7, 8, 9, 10] and ring.count == 10
    kept = ring.values()
    kept[:] = 0  # a copy: the ring is untouched
    assert sorted(ring.values().tolist()) == [7, 8, 9, 10]


def test_named_rings_are_made_on_first_use() -> None:
    rings = SampleRings(3)
    assert rings.samples("ik").size == 0 and rings.names() == ()
    for v in (5, 6, 7, 8):
        rings.add("ik", v)
    rings.add("tick", 100)
    assert sorted(rings.samples("ik").tolist()) == [6, 7, 8]
    assert rings.samples("tick").tolist() == [100] and rings.names() == ("ik", "tick")
    assert rings.samples("ik").dtype == np.int64


@pytest.mark.parametrize("size", [0, -1])
def test_a_ring_holds_at_least_one_sample(size: int) -> None:
    with pytest.raises(ValueError, match="at least 1"):
        SampleRing(size)
    with pytest.raises(ValueError, match="at least 1"):
        SampleRings(size)


def test_the_newest_samples_of_a_ring_in_order_across_its_wrap() -> None:
    ring = SampleRing(8)
    assert ring.newest(3).size == 0
    for value in range(1, 4):
        ring.add(value)
    assert ring.newest(2).tolist() == [2, 3] and ring.newest(10).tolist() == [1, 2, 3]
    for value in range(4, 12):  # 11 added: the ring keeps 4..11, its write position wrapped to 3
        ring.add(value)
    assert ring.newest(3).tolist() == [9, 10, 11]
    assert ring.newest(5).tolist() == [7, 8, 9, 10, 11]  # across the wrap
    assert ring.newest(100).tolist() == list(range(4, 12))
    with pytest.raises(ValueError, match="k >= 1"):
        ring.newest(0)
    rings = SampleRings(4)
    assert rings.newest("tick", 2).size == 0
    for value in (5, 6, 7):
        rings.add("tick", value)
    assert rings.newest("tick", 2).tolist() == [6, 7]
