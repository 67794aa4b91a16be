"""NTP-style clock offset: the estimator on synthetic exchanges, the drivers' clock queryable over real Zenoh.

Synthetic exchanges are built from known clocks and delays, so the expected
estimate is known exactly. The Zenoh tests run a real driver process (the
eye display: a light DriverNode) and query its ``<ns>/drivers/<name>/clock``
from this process; on one machine the offset must contain 0.
"""

from __future__ import annotations

import json
import math
import random
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from drivers.backend import ZenohBackend, ZenohBackendConfig
from drivers.clock_sync import (
    CLOCK_REPLY,
    CLOCK_REQUEST,
    ClockSyncError,
    ClockSyncEstimator,
    Exchange,
    clock_line,
    decode_clock_reply,
    decode_clock_request,
    encode_clock_reply,
    encode_clock_request,
    machine_boot_id,
    same_machine_offset_ns,
    theil_sen_slope,
)
from drivers.session import session_config
from drivers.testing import wait_for
from kinematics.description import RobotDescription
from kinematics.robot_interface import BackendError
from tests.helpers import require_steady_realtime_clock

BASE_NS = 1_750_000_000_000_000_000  # a realtime clock value of 2025


def synthetic(
    n: int,
    offset_ns: int,
    up_ns: float,
    down_ns: float,
    rng: random.Random,
    jitter_ns: float = 0.0,
    period_ns: int = 1_000_000,
    drift_ppm: float = 0.0,
    hold_ns: int = 20_000,
) -> list[tuple[int, int, int, int]]:
    """Exchanges between a client and a server ``server(t) = t + offset + drift * (t - BASE)``.

    Integer arithmetic throughout: a float64 near 1.75e18 ns only resolves 256 ns.
    """

    def server(t: int) -> int:
        return t + offset_ns + round(drift_ppm * 1e-6 * (t - BASE_NS))

    def leg(mean: float) -> int:
        return round(mean + (rng.expovariate(1 / jitter_ns) if jitter_ns else 0.0))

    out = []
    for i in range(n):
        t1 = BASE_NS + i * period_ns
        arrive = t1 + leg(up_ns)
        leave = arrive + hold_ns
        t4 = leave + leg(down_ns)
        out.append((t1, server(arrive), server(leave), t4))
    return out


# --- the estimator ----------------------------------------------------------------------------


def test_known_offset_with_symmetric_random_delays_comes_back_within_the_uncertainty() -> None:
    rng = random.Random(1)
    offset = 1_234_567_890
    ex = synthetic(64, offset, 100_000, 100_000, rng, jitter_ns=50_000)
    est = ClockSyncEstimator(window=64, filter_size=None)
    for e in ex:
        est.add(*e)
    got = est.estimate()
    delays = [(t4 - t1) - (t3 - t2) for t1, t2, t3, t4 in ex]
    assert got.n == 64
    assert got.rtt_ns == min(delays)  # the minimum-delay exchange (NTP's clock filter)
    assert got.uncertainty_ns == pytest.approx(min(delays) / 2)
    assert abs(got.offset_ns - offset) <= got.uncertainty_ns
    assert got.contains(offset) and not got.contains(0.0)
    assert got.drift_ppm is None  # 64 ms of exchanges: too short for a drift


def test_offset_comes_from_the_minimum_delay_exchange_of_the_newest_filter_size() -> None:
    est = ClockSyncEstimator(window=16, filter_size=4)
    # An old, very tight exchange (offset +5 us), then four looser ones (offset +1 us).
    est.add(0, 5_000, 5_000, 0)
    for k in range(1, 5):
        t1 = k * 1_000_000
        est.add(t1, t1 + 1_000 + 10_000 * k, t1 + 1_000 + 10_000 * k, t1 + 20_000 * k)
    got = est.estimate()
    assert got.rtt_ns == 20_000  # the best of the newest four, not the old zero-delay one
    assert got.offset_ns == pytest.approx(1_000)
    assert got.n == 5


def test_asymmetric_delay_shows_up_as_an_offset_error_inside_the_bound() -> None:
    rng = random.Random(2)
    offset, up, down = -7_000_000, 1_000_000, 100_000  # 1 ms out, 0.1 ms back
    est = ClockSyncEstimator(window=32, filter_size=None)
    for e in synthetic(32, offset, up, down, rng):
        est.add(*e)
    got = est.estimate()
    err = got.offset_ns - offset
    assert err == pytest.approx((up - down) / 2, abs=1)  # half the asymmetry, the sign of the slower leg
    assert abs(err) <= got.uncertainty_ns  # the NTP bound holds for any split
    assert got.uncertainty_ns == pytest.approx((up + down) / 2, abs=1)


@pytest.mark.parametrize("drift_ppm", [50.0, -20.0])
def test_drift_is_recovered_from_synthetic_drifting_clocks(drift_ppm: float) -> None:
    rng = random.Random(3)
    offset = 3_000_000
    # 200 exchanges over 60 s with noisy delays, and a few badly delayed (asymmetric) ones.
    ex = synthetic(200, offset, 150_000, 150_000, rng, jitter_ns=100_000, period_ns=300_000_000, drift_ppm=drift_ppm)
    for i in range(0, 200, 17):
        t1, t2, t3, t4 = ex[i]
        ex[i] = (t1, t2 + 20_000_000, t3 + 20_000_000, t4 + 20_000_000)  # 20 ms late on the way out
    est = ClockSyncEstimator(window=256, filter_size=8, drift_min_span_ns=10_000_000_000)
    for e in ex:
        est.add(*e)
    got = est.estimate()
    assert got.drift_ppm is not None and got.drift_ppm == pytest.approx(drift_ppm, abs=1.0)
    true_at = offset + drift_ppm * 1e-6 * (got.at_ns - BASE_NS)
    assert abs(got.offset_ns - true_at) <= got.uncertainty_ns + 1  # +1: rounding of the synthetic stamps
    later = got.at_ns + 10_000_000_000
    assert got.offset_at(later) == pytest.approx(offset + drift_ppm * 1e-6 * (later - BASE_NS), abs=got.uncertainty_ns + 20_000)


def test_no_drift_from_too_short_or_too_small_a_window() -> None:
    rng = random.Random(4)
    short = ClockSyncEstimator(window=64, drift_min_span_ns=1_000_000_000)
    for e in synthetic(64, 0, 1e5, 1e5, rng, jitter_ns=1e4, period_ns=10_000_000):  # 0.63 s
        short.add(*e)
    assert short.estimate().drift_ppm is None
    few = ClockSyncEstimator(window=64, drift_min_span_ns=1_000_000_000, drift_min_samples=8)
    for e in synthetic(5, 0, 1e5, 1e5, rng, period_ns=1_000_000_000):  # 4 s but 5 exchanges
        few.add(*e)
    assert few.estimate().drift_ppm is None


def test_theil_sen_ignores_a_minority_of_outliers() -> None:
    x = list(range(20))
    y = [2.0 * v + 1 for v in x]
    y[3], y[11], y[17] = 500.0, -300.0, 90.0
    assert theil_sen_slope(x, y) == pytest.approx(2.0)
    with pytest.raises(ClockSyncError):
        theil_sen_slope([1, 1], [0, 5])


@pytest.mark.parametrize(
    "stamps, words",
    [
        ((math.nan, 1, 2, 3), "finite"),
        ((0, math.inf, 2, 3), "finite"),
        ((0, 1, 2, -math.inf), "finite"),
        ((10, 1, 2, 5), "out of order"),  # t4 < t1
        ((0, 5, 4, 10), "out of order"),  # t3 < t2
        ((0, 0, 50, 10), "negative delay"),  # held 50, waited 10
        (("0", 1, 2, 3), "number"),
        ((True, 1, 2, 3), "number"),
        ((None, 1, 2, 3), "number"),
        ((2**63, 1, 2, 3), "int64"),
    ],
)
def test_bad_exchanges_are_rejected_with_a_reason_and_change_nothing(stamps: tuple, words: str) -> None:
    est = ClockSyncEstimator(window=8)
    est.add(0, 1_000, 1_500, 3_000)
    before = est.estimate()
    with pytest.raises(ValueError, match=words):
        est.add(*stamps)
    assert est.n == 1 and est.estimate() == before


def test_estimator_arguments_and_empty_window() -> None:
    with pytest.raises(ClockSyncError, match="no clock exchange"):
        ClockSyncEstimator().estimate()
    for kwargs in ({"window": 0}, {"filter_size": 0}, {"drift_min_span_ns": 0}, {"drift_min_samples": 2}):
        with pytest.raises(ValueError):
            ClockSyncEstimator(**kwargs)
    est = ClockSyncEstimator(window=3)
    for k in range(5):
        est.add(k, k, k, k)
    assert est.n == 3 and [e.t1 for e in est.exchanges] == [2, 3, 4]
    est.reset()
    assert est.n == 0
    with pytest.raises(ClockSyncError):
        est.add_exchange((0, 0, 0, 0))  # type: ignore[arg-type]


def test_exchange_quantities_and_float_stamps() -> None:
    e = Exchange(100.0, 1_150, 1_170, 240)  # type: ignore[arg-type]
    assert (e.t1, e.delay_ns, e.hold_ns, e.offset_ns, e.midpoint_ns) == (100, 120, 20, 990.0, 170)


def test_wire_layout_round_trips_and_rejects_wrong_sizes() -> None:
    assert CLOCK_REQUEST.size == 8 and CLOCK_REPLY.size == 24
    assert decode_clock_request(encode_clock_request(-5)) == -5
    assert decode_clock_reply(encode_clock_reply(1, BASE_NS, BASE_NS + 7)) == (1, BASE_NS, BASE_NS + 7)
    assert encode_clock_request(1) == b"\x01" + bytes(7)  # little-endian
    for bad in (None, b"", b"1234567", b"123456789"):
        with pytest.raises(ClockSyncError, match="8 bytes|payload"):
            decode_clock_request(bad)
    with pytest.raises(ClockSyncError, match="24 bytes"):
        decode_clock_reply(bytes(23))


# --- the clock queryable over Zenoh, the driver in its own process ---------------------------------


@pytest.fixture()
def backend(description: RobotDescription, eyes_port: int) -> Iterator[ZenohBackend]:
    b = ZenohBackend(description, ZenohBackendConfig(connect=(f"tcp/127.0.0.1:{eyes_port}",), drivers=("eyes",)))
    b.connect()
    try:
        wait_for(lambda: all(h.alive for h in b.health() if h.name == "driver.eyes"), what="the eyes driver's token")
        yield b
    finally:
        b.disconnect()


def status(session: zenoh.Session) -> dict:
    oks = [r.ok for r in session.get("robot/drivers/eyes/status", timeout=5.0) if r.ok is not None]
    assert oks, "no status reply"
    return json.loads(oks[0].payload.to_bytes())


def test_clock_queryable_answers_another_process_and_the_offset_on_one_machine_contains_zero(backend: ZenohBackend) -> None:
    require_steady_realtime_clock()  # one machine's wire clocks agree only then
    got = backend.estimate_clock_offset("eyes", exchanges=16)
    assert got.n == 16
    assert got.rtt_ns > 0 and got.uncertainty_ns == pytest.approx(got.rtt_ns / 2)
    assert got.contains(0.0), got.describe()  # same machine, same clock
    again = backend.estimate_clock_offset("driver.eyes", exchanges=4)  # the health component's name works too
    assert again.n == 4 and again.contains(0.0)


def test_a_driver_on_this_machine_says_its_start_up_offset_and_the_exchanges_find_that_difference(backend: ZenohBackend) -> None:
    """No steady realtime clock needed: whatever a host's slew did between the two start-ups, the exchanges find the
    difference of the two processes' start-up offsets (one monotonic clock underneath), and the status says it."""
    st = backend.driver_status("eyes", timeout_s=5.0)
    assert st is not None
    wire = st["wire_clock"]
    assert isinstance(wire["offset_ns"], int) and wire["boot_id"] == machine_boot_id() is not None
    same = same_machine_offset_ns(st, backend.clock.offset_ns)
    assert same == wire["offset_ns"] - backend.clock.offset_ns
    got = backend.estimate_clock_offset("eyes", exchanges=16)
    assert got.contains(same), (got.describe(), same)
    assert "same machine: the start-up offsets differ by" in clock_line("eyes", got, same) and clock_line("eyes", got).count(";") == 1


def test_the_same_machine_truth_is_only_taken_from_a_well_formed_status_of_this_boot() -> None:
    boot = machine_boot_id()
    assert boot is not None  # Linux
    assert same_machine_offset_ns({"wire_clock": {"offset_ns": 1_000_500, "boot_id": boot}}, 1_000_000) == 500
    for bad in (
        None,
        [],
        "x",
        {},
        {"wire_clock": None},
        {"wire_clock": {"offset_ns": 5, "boot_id": "another-boot"}},  # another machine: its monotonic clock is its own
        {"wire_clock": {"offset_ns": 5.0, "boot_id": boot}},
        {"wire_clock": {"offset_ns": True, "boot_id": boot}},
        {"wire_clock": {"offset_ns": "5", "boot_id": boot}},
        {"wire_clock": {"offset_ns": 5, "boot_id": None}},
        {"wire_clock": {"boot_id": boot}},
    ):
        assert same_machine_offset_ns(bad, 0) is None, bad


def test_malformed_clock_requests_get_an_error_reply_and_change_nothing(backend: ZenohBackend, eyes_port: int) -> None:
    require_steady_realtime_clock()  # one machine's wire clocks agree only then
    s = zenoh.open(session_config(connect=[f"tcp/127.0.0.1:{eyes_port}"]))
    try:
        wait_for(lambda: bool([r for r in s.liveliness().get("robot/drivers/eyes", timeout=1.0) if r.ok is not None]), what="the token")
        before = status(s)
        for payload in (None, b"123", bytes(9), bytes(1 << 20)):
            replies = list(s.get("robot/drivers/eyes/clock", payload=payload, timeout=5.0))
            assert len(replies) == 1 and replies[0].ok is None and replies[0].err is not None
            assert "8 bytes" in replies[0].err.payload.to_bytes().decode()
        after = status(s)
    finally:
        s.close()
    assert after["clock_rejected"] == before.get("clock_rejected", 0) + 4
    commands = ("received", "applied", "rejected", "rejected_malformed", "rejected_limits", "last_reject", "watchdog_trips")
    assert {k: after[k] for k in commands} == {k: before[k] for k in commands}  # not counted as bad commands, nothing else touched
    assert backend.estimate_clock_offset("eyes", exchanges=4).contains(0.0)  # and it still answers


def test_missing_driver_is_a_clear_error_not_a_hang(description: RobotDescription, backend: ZenohBackend) -> None:
    with pytest.raises(BackendError, match="nobody answers robot/drivers/nobody/clock"):
        backend.estimate_clock_offset("nobody", timeout_s=2.0)
    for bad in ("", "a/b", "x*"):
        with pytest.raises(ValueError):
            backend.estimate_clock_offset(bad)
    with pytest.raises(ValueError):
        backend.estimate_clock_offset("eyes", exchanges=0)
    with pytest.raises(BackendError, match="not connected"):
        ZenohBackend(description, ZenohBackendConfig(connect=())).estimate_clock_offset("eyes")


def test_driver_clock_cli_prints_the_offset_and_writes_json(eyes_port: int, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    require_steady_realtime_clock()  # one machine's wire clocks agree only then
    from drivers.cli import main

    out = tmp_path / "clock.json"
    rc = main(
        [
            "--log-level",
            "WARNING",
            "clock",
            "--name",
            "eyes",
            "--connect",
            f"tcp/127.0.0.1:{eyes_port}",
            "--exchanges",
            "8",
            "--json",
            str(out),
        ]
    )
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "clock offset eyes (driver - runtime)" in text and "0 within the uncertainty: yes" in text
    data = json.loads(out.read_text())
    assert data["key"] == "robot/drivers/eyes/clock" and data["n"] == 8 and data["contains_zero"] is True
    assert abs(data["offset_ns"]) <= data["uncertainty_ns"]
    rc = main(["--log-level", "WARNING", "clock", "--name", "nobody", "--connect", f"tcp/127.0.0.1:{eyes_port}", "--timeout", "0.5"])
    assert rc == 1
    assert "not present" in capsys.readouterr().err
