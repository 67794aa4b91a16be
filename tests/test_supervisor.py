"""Safety supervisor: stale input holds, re-engagement, backend faults."""

from __future__ import annotations

from teleop_rt.supervisor import Mode, SafetySupervisor, SupervisorConfig

MS = 1_000_000
TICK = 8_333_333


def drive(sup: SafetySupervisor, t0: int, ticks: int, sample_every: int | None, engage_at: int | None = None, backend_ok: bool = True):
    """Tick the supervisor; samples arrive every ``sample_every`` ticks (None: none)."""
    last_sample = None
    modes = []
    for k in range(ticks):
        now = t0 + k * TICK
        if sample_every is not None and k % sample_every == 0:
            last_sample = now
        d = sup.update(now, last_sample, engage_requested=(k == engage_at), backend_ok=backend_ok, fault_detail="arm driver")
        modes.append(d)
    return modes


def test_waits_for_explicit_engagement_then_follows() -> None:
    sup = SafetySupervisor(SupervisorConfig())
    decisions = drive(sup, 0, 50, sample_every=1, engage_at=20)
    assert all(d.mode is Mode.WAITING for d in decisions[:20])
    assert decisions[20].mode is Mode.ACTIVE and decisions[20].engaged_now
    assert all(d.mode is Mode.ACTIVE and not d.engaged_now for d in decisions[21:])


def test_stale_input_holds_within_the_threshold_and_stays_held() -> None:
    sup = SafetySupervisor(SupervisorConfig(stale_after_s=0.1))
    drive(sup, 0, 10, sample_every=1, engage_at=0)
    assert sup.mode is Mode.ACTIVE
    t_last = 9 * TICK
    # No more samples: the first tick more than 100 ms after the last sample holds.
    held_at = None
    for k in range(10, 40):
        d = sup.update(k * TICK, t_last, engage_requested=False, backend_ok=True)
        if d.mode is Mode.HOLD and held_at is None:
            held_at = k * TICK
    assert held_at is not None and 100 * MS < held_at - t_last <= 100 * MS + TICK
    assert sup.holds == 1
    # Input comes back, but without re-engagement the robot stays held.
    decisions = drive(sup, 40 * TICK, 200, sample_every=1)
    assert all(d.mode is Mode.HOLD for d in decisions)
    decisions = drive(sup, 240 * TICK, 3, sample_every=1, engage_at=1)
    assert decisions[1].mode is Mode.ACTIVE and decisions[1].engaged_now


def test_backend_fault_holds_and_needs_re_engagement_after_recovery() -> None:
    sup = SafetySupervisor(SupervisorConfig())
    drive(sup, 0, 5, sample_every=1, engage_at=0)
    d = drive(sup, 5 * TICK, 5, sample_every=1, backend_ok=False)[-1]
    assert d.mode is Mode.FAULT and "arm driver" in d.reason and sup.faults == 1
    d = drive(sup, 10 * TICK, 5, sample_every=1)[-1]
    assert d.mode is Mode.HOLD
    d = drive(sup, 15 * TICK, 2, sample_every=1, engage_at=1)[-1]
    assert d.mode is Mode.ACTIVE
