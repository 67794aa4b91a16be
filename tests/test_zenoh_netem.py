"""Zenoh through the netem proxy: the driver listens on A, the proxy on P -> A, the runtime connects to P only.

Assertions are lower bounds derived from the configured delay (a delay the
proxy adds cannot be absent, whatever the machine's speed), never upper
bounds on time.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from drivers.backend import ZenohBackend, ZenohBackendConfig
from drivers.testing import wait_for
from kinematics.description import RobotDescription
from teleop_rt.measure.netem import LinkImpairment, NetemConfig, NetemProxy
from tests.helpers import require_steady_realtime_clock

DELAY_MS = 30.0
MS = 1_000_000


def connected(description: RobotDescription, port: int) -> ZenohBackend:
    b = ZenohBackend(description, ZenohBackendConfig(connect=(f"tcp/127.0.0.1:{port}",), drivers=("eyes",)))
    b.connect()
    try:
        wait_for(lambda: all(h.alive for h in b.health() if h.name == "driver.eyes"), what="the eyes driver's token")
    except BaseException:
        b.disconnect()
        raise
    return b


def test_zenoh_through_netem_shows_the_added_delay_and_the_offset_still_contains_zero(
    description: RobotDescription, eyes_port: int
) -> None:
    require_steady_realtime_clock()  # one machine's wire clocks agree only then
    link = LinkImpairment(delay_ms=DELAY_MS)
    with NetemProxy(NetemConfig(listen_port=0, target_port=eyes_port, upstream=link, downstream=link, duration_s=60)) as proxy:
        direct = connected(description, eyes_port)
        try:
            clean = direct.estimate_clock_offset("eyes", exchanges=8)
        finally:
            direct.disconnect()
        through = connected(description, proxy.port)  # the proxy's port only: every byte crosses it
        try:
            impaired = through.estimate_clock_offset("eyes", exchanges=6, timeout_s=20.0)
        finally:
            through.disconnect()
        assert proxy.upstream.chunks > 0 and proxy.downstream.chunks > 0
    # 30 ms each way: even the fastest exchange's round trip carries (most of) 60 ms more than the clean one.
    assert impaired.rtt_ns >= 50 * MS, impaired.describe()
    assert impaired.rtt_ns - clean.rtt_ns >= 50 * MS
    assert impaired.n == 6
    assert clean.contains(0.0) and impaired.contains(0.0)  # symmetric delay: no offset, a wider bound


def test_one_way_delay_shows_up_as_an_offset_inside_the_uncertainty(description: RobotDescription, eyes_port: int) -> None:
    require_steady_realtime_clock()  # one machine's wire clocks agree only then
    # Only the request leg (runtime -> driver) is delayed: the offset reads about +delay/2, and the bound still holds.
    config = NetemConfig(
        listen_port=0, target_port=eyes_port, upstream=LinkImpairment(delay_ms=2 * DELAY_MS), downstream=LinkImpairment(), duration_s=60
    )
    with NetemProxy(config) as proxy:
        through = connected(description, proxy.port)
        try:
            got = through.estimate_clock_offset("eyes", exchanges=6, timeout_s=20.0)
        finally:
            through.disconnect()
    assert got.offset_ns >= DELAY_MS / 2 * MS, got.describe()  # about +30 ms: half the 60 ms, less the (small) return leg
    assert got.contains(0.0)  # the true offset (0, one machine) is within the NTP bound


def test_measure_zenoh_takes_the_netem_flags() -> None:
    from teleop_rt.cli import build_parser
    from teleop_rt.measure.netem import impairments_from_args

    args = build_parser().parse_args(
        [
            "measure",
            "zenoh",
            "--netem",
            "--delay-ms",
            "30",
            "--jitter-ms",
            "0",
            "--loss",
            "0",
            "--direction",
            "upstream",
            "--netem-samples",
            "8",
        ]
    )
    up, down = impairments_from_args(args)
    assert args.netem and args.netem_samples == 8
    assert (up.delay_ms, up.jitter_ms, up.loss) == (30.0, 0.0, 0.0) and down.is_clean
    plain = build_parser().parse_args(["measure", "zenoh"])
    assert not plain.netem and (plain.delay_ms, plain.jitter_ms, plain.loss) == (40.0, 10.0, 0.01)  # as measure all --netem
    assert (
        plain.switch_interval == "loop"
        and build_parser().parse_args(["measure", "zenoh", "--switch-interval", "python"]).switch_interval == "python"
    )
    with pytest.raises(SystemExit):
        build_parser().parse_args(["measure", "zenoh", "--netem", "--delay-ms", "-1"])


def test_zenoh_bench_through_netem_reports_clean_and_impaired_round_trips_with_their_ratio(tmp_path: Path) -> None:
    # No steady realtime clock needed: the clock notes are checked against the driver's own start-up offset.
    from teleop_rt.measure.zenoh_bench import ZenohBenchConfig
    from teleop_rt.measure.zenoh_stage import (
        CLEAN_ROUND_TRIP,
        IMPAIRED_CLOCK_ROUND_TRIP,
        IMPAIRED_ROUND_TRIP,
        RAW_DIRECT,
        ROUND_TRIP,
        run_zenoh_netem,
        zenoh_netem_report,
    )

    link = LinkImpairment(delay_ms=DELAY_MS)
    config = ZenohBenchConfig(samples=20, warmup=5, idle_s=0.2, clock_exchanges=8, impaired_samples=8, impaired_warmup=2)
    samples: dict = {}
    before = sys.getswitchinterval()
    report = zenoh_netem_report(run_zenoh_netem(config, link, link), samples)
    assert sys.getswitchinterval() == before  # the loop's interval only while it measured (restored to itself)
    assert any("switch interval in the measuring process (the runtime's side): 0.2 ms (the control loop's" in n for n in report.notes)
    out = tmp_path / "zenoh.json"
    report.write_json(out)
    data = json.loads(out.read_text())
    assert set(data) >= {"stage", "machine", "figures", "baselines", "ratios", "budgets"} and data["stage"] == "zenoh"
    impaired, clean = data["figures"][IMPAIRED_ROUND_TRIP], data["baselines"][CLEAN_ROUND_TRIP]
    assert impaired["n"] == 8 and clean["n"] == 20
    # [us]: 30 ms added each way; the command -> state round trip crosses the proxy twice.
    assert impaired["median"] >= 50_000 and impaired["median"] - clean["median"] >= 50_000
    ratio = data["ratios"][f"{IMPAIRED_ROUND_TRIP}/{CLEAN_ROUND_TRIP}"]
    assert ratio == pytest.approx(impaired["median"] / clean["median"])
    assert "command->state round trip (tick: 5 groups -> JointState ack).p99" in data["budgets"]  # the clean budget stays
    # the floor twice: zenoh-python's default callbacks and direct ones (as the driver's), each with its ratio
    assert 0 < data["baselines"][RAW_DIRECT]["n"] <= 20 and data["baselines"][RAW_DIRECT]["median"] > 0
    assert data["ratios"][f"{ROUND_TRIP}/{RAW_DIRECT}"] == pytest.approx(
        data["figures"][ROUND_TRIP]["median"] / data["baselines"][RAW_DIRECT]["median"]
    )
    assert any(n.startswith("lost round trips: ") and "raw with direct callbacks" in n for n in report.notes)
    assert data["figures"][IMPAIRED_CLOCK_ROUND_TRIP]["median"] >= 50_000
    assert set(samples) == set(data["figures"]) | set(data["baselines"])  # raw samples for measure all, by name
    same = "same machine: the start-up offsets differ by"

    def truth_within(note: str) -> bool:  # the same-machine truth (not 0: a host may have slewed the clock) is inside
        return same in note and "within the uncertainty: yes" in note.split(same)[1]

    assert any(truth_within(n) and "through netem" in n for n in report.notes)
    assert any(truth_within(n) and n.startswith("clock offset sim (driver") for n in report.notes)
