"""LatencyTelemetry on synthetic stamps: known delays in, the same delays out."""

from __future__ import annotations

import pytest

from kinematics.support.clock import WireClock
from teleop_rt.telemetry import HOPS, LatencyTelemetry

MS = 1_000_000


def test_each_sample_counts_once_at_the_first_tick_that_used_it() -> None:
    tel = LatencyTelemetry(wire_clock=WireClock(offset_ns=1_000 * MS))
    receive = 100 * MS
    # three ticks see the same sample: only the first one measures it
    for k in range(3):
        tick = receive + 3 * MS + k * 8 * MS
        tel.on_command(tick, tick + MS // 2, receive, sample_seq=7, sample_sent_ns=1_099 * MS)
    s = tel.summary("arrival_to_command")
    assert s is not None and s.n == 1 and s.median_ms == pytest.approx(3.5)
    assert tel.summary("link_to_tick").median_ms == pytest.approx(3.0)  # type: ignore[union-attr]
    assert tel.summary("tick_to_command").median_ms == pytest.approx(0.5)  # type: ignore[union-attr]
    fields = tel.status_fields()
    assert fields["last_sample"] == {
        "seq": 7,
        "sent_ns": 1_099 * MS,
        "received_ns": 1_100 * MS,
        "used_ns": 1_103 * MS,
        "commanded_ns": 1_103 * MS + MS // 2,
    }
    assert set(fields["latency"]) == {"link_to_tick", "tick_to_command", "arrival_to_command"}  # type: ignore[arg-type]


def test_ticks_without_a_sample_measure_nothing() -> None:
    tel = LatencyTelemetry()
    tel.on_command(10 * MS, 11 * MS, None)
    assert all(tel.summary(h) is None for h in HOPS)
    assert tel.status_fields() == {"latency": {}, "last_sample": None}
    assert tel.latest().arrival_to_command_ns is None


def test_acknowledged_commands_give_the_command_to_state_hop() -> None:
    """As the loop calls it: each tick sends command k at 8k ms, then reports the backend's ack so far."""
    tel = LatencyTelemetry()
    acks = {1: (0, 0), 2: (1, 13 * MS), 3: (1, 13 * MS), 4: (3, 30 * MS), 5: (4, 35 * MS)}
    for seq in range(1, 6):
        tel.on_command(seq * 8 * MS - MS, seq * 8 * MS, None, command_seq=seq)
        tel.on_ack(*acks[seq])
    s = tel.summary("command_to_state")
    assert s is not None and s.total == 4  # command 5 still waits for its ack
    # 1: 13 - 8, 2: 30 - 16, 3: 30 - 24, 4: 35 - 32 [ms]
    assert s.median_ms == pytest.approx(5.5) and s.max_ms == pytest.approx(14.0)
    assert tel.latest().command_to_state_ns == 3 * MS
    tel.on_ack(4, 36 * MS)  # the same ack again: nothing new
    assert tel.summary("command_to_state").total == 4  # type: ignore[union-attr]


def test_window_must_be_positive() -> None:
    with pytest.raises(ValueError, match="window"):
        LatencyTelemetry(window=0)
