"""Hold causes: a hold the runtime caused (late loop, late / bunched samples) resumes by itself; an operator's silence does not.

The loop, supervisor, IK and MuJoCo stand-in are real and stepped on a
synthetic clock; the source is a scripted operator stream whose receive
times, send stamps and sequence numbers say exactly what happened.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from kinematics.description import RobotDescription
from kinematics.rotations import axis_angle_to_quaternion
from kinematics.targets import BodyTargets, Pose
from sim_backend import SimBackend, SimConfig
from teleop_rt.loop import ControlLoop, LoopConfig
from teleop_rt.loop_factory import build_loop
from teleop_rt.sources import SourceUpdate
from teleop_rt.supervisor import LOOP_LATE, OPERATOR_SILENT, SAMPLES_LATE, Mode, SafetySupervisor

RATE = 120.0
PERIOD_NS = round(1e9 / RATE)
START_NS = 5_000_000_000
SEND_NS = 1_000_000_000 // 60  # the operator sends at 60 Hz
MS = 1_000_000


class ScriptedOperator:
    """Samples sent at 60 Hz (``sent_ns``, ``seq``); ``delivered(sent_ns)`` says when each reaches the runtime (None: never)."""

    name = "scripted"

    def __init__(self, delivered, engage_at_ns: list[int]) -> None:
        self.delivered = delivered
        self.engage_at_ns = sorted(engage_at_ns)
        self.anchors = 0
        self._polled_ns = -1

    def _targets(self, sent_ns: int) -> BodyTargets:
        yaw = 0.3 * math.sin((sent_ns - START_NS) / 1e9)
        return BodyTargets(head_orientation=axis_angle_to_quaternion([0, 0, 1], yaw), stamp_ns=sent_ns)

    def poll(self, now_ns: int) -> SourceUpdate:
        newest = None
        gaps = []
        prev_sent = None
        k = 0
        while START_NS + k * SEND_NS <= now_ns:
            sent = START_NS + k * SEND_NS
            got = self.delivered(sent)
            if got is not None:  # sent ...
                if self._polled_ns < got <= now_ns and prev_sent is not None:  # ... arrived since the last poll: the link's gap
                    gaps.append(sent - prev_sent)
                if got <= now_ns:
                    newest = (k, sent, got)
                prev_sent = sent
            k += 1
        self._polled_ns = now_ns
        engage = any(t <= now_ns < t + 50 * MS for t in self.engage_at_ns)  # the operator holds the button 50 ms
        if newest is None:
            return SourceUpdate(targets=None, sample_ns=None, engage_requested=engage)
        seq, sent, got = newest
        return SourceUpdate(
            targets=self._targets(sent),
            sample_ns=got,
            engage_requested=engage,
            sample_seq=seq,
            sample_sent_ns=sent,
            send_gap_ns=max(gaps) if gaps else None,
        )

    def anchor(self, hands: dict[str, Pose]) -> None:
        self.anchors += 1


def run(
    description: RobotDescription, source: ScriptedOperator, seconds: float, skip: tuple[int, int] | None = None
) -> tuple[ControlLoop, list[tuple[int, Mode]]]:
    """Tick for ``seconds``; ``skip`` = (from, to) loop times [ns] with no tick at all (the loop thread was late)."""
    modes = []
    with SimBackend(description, SimConfig(realtime=False, stream_cameras=())) as backend:
        loop = build_loop(description, backend, source, LoopConfig(rate_hz=RATE))
        now = START_NS
        while now < START_NS + int(seconds * 1e9):
            if skip is None or not skip[0] <= now < skip[1]:
                modes.append((now, loop.tick(now).mode))
                backend.step(1.0 / RATE)
            now += PERIOD_NS
    return loop, modes


def _gap(lo_ms: int, hi_ms: int, delivered_at_ms: int | None):
    """Samples due in [lo, hi) ms after start arrive at ``delivered_at_ms`` (None: the operator never sent them)."""

    def delivered(sent: int) -> int | None:
        t = (sent - START_NS) // MS
        if lo_ms <= t < hi_ms:
            return None if delivered_at_ms is None else START_NS + delivered_at_ms * MS
        return sent + 2 * MS  # a 2 ms link

    return delivered


def _held_then(modes: list[tuple[int, Mode]], after_ms: int) -> list[Mode]:
    return [m for t, m in modes if t >= START_NS + after_ms * MS]


def test_bunched_samples_resume_without_a_recentre(description: RobotDescription) -> None:
    # The operator sends throughout; what it sent in 1.0-1.25 s arrives in one bunch at 1.25 s.
    source = ScriptedOperator(_gap(1000, 1250, 1250), engage_at_ns=[START_NS])
    loop, modes = run(description, source, 2.0)
    s = loop.supervisor
    assert s.holds == 1 and dict(s.hold_causes) == {SAMPLES_LATE: 1} and s.auto_resumes == 1
    assert Mode.HOLD in _held_then(modes, 1100)
    assert _held_then(modes, 1300) and set(_held_then(modes, 1300)) == {Mode.ACTIVE}  # following again, nobody re-engaged
    assert loop.counters.engagements == 1 and source.anchors == 1  # no re-engagement: the mapping simply continues
    status = loop.status()
    assert status["hold_cause"] is None and status["hold_causes"] == {SAMPLES_LATE: 1} and status["auto_resumes"] == 1


def test_a_late_loop_resumes_without_a_recentre(description: RobotDescription) -> None:
    # The whole process stalls 1.0-1.2 s: no tick; the link delivers what was sent meanwhile just after (1.215 s, a tick later).
    source = ScriptedOperator(_gap(1000, 1200, 1215), engage_at_ns=[START_NS])
    loop, modes = run(description, source, 2.0, skip=(START_NS + 1000 * MS, START_NS + 1200 * MS))
    s = loop.supervisor
    assert dict(s.hold_causes) == {LOOP_LATE: 1} and s.auto_resumes == 1
    assert set(_held_then(modes, 1300)) == {Mode.ACTIVE}


def test_an_operator_who_goes_silent_must_re_engage(description: RobotDescription) -> None:
    # The operator sends nothing in 1.0-1.3 s (seq and send stamps jump with the gap): that hold is the operator's.
    source = ScriptedOperator(_gap(1000, 1300, None), engage_at_ns=[START_NS, START_NS + 1600 * MS])
    loop, modes = run(description, source, 2.0)
    s = loop.supervisor
    assert dict(s.hold_causes) == {OPERATOR_SILENT: 1} and s.auto_resumes == 0
    between = [m for t, m in modes if START_NS + 1350 * MS <= t < START_NS + 1600 * MS]
    assert between and set(between) == {Mode.HOLD}  # fresh input again, but no consent: still holding
    assert set(_held_then(modes, 1650)) == {Mode.ACTIVE}
    assert loop.status()["hold_causes"] == {OPERATOR_SILENT: 1}


@pytest.mark.parametrize(
    "gaps, cause",
    [
        ([16 * MS, 17 * MS, 16 * MS], SAMPLES_LATE),  # the operator's spacing held: the samples were late
        ([250 * MS, 16 * MS, 16 * MS], OPERATOR_SILENT),  # a 250 ms hole in its stamps, then a burst: it was silent
        ([None], OPERATOR_SILENT),  # no stamps (the authors' app): cannot tell, the operator's
    ],
)
def test_the_cause_comes_from_the_operators_send_gaps(gaps: list[int | None], cause: str) -> None:
    s = SafetySupervisor()
    s.update(0, 0, True, True)
    for t in range(10 * MS, 250 * MS, 10 * MS):  # ticks on time, no new sample (stale after 100 ms)
        d = s.update(t, 0, False, True)
        assert d.mode is (Mode.HOLD if t > 100 * MS else Mode.ACTIVE)
    assert s.hold_cause == "no fresh input"
    d = s.update(260 * MS, 255 * MS, False, True, send_gap_ns=max(gaps) if None not in gaps else None)
    assert s.hold_causes == {cause: 1}
    assert d.mode is (Mode.ACTIVE if cause == SAMPLES_LATE else Mode.HOLD) and d.resumed is (cause == SAMPLES_LATE)
    assert (s.hold_cause is None) if cause == SAMPLES_LATE else (s.hold_cause == cause)


def test_a_long_hold_needs_the_operator_even_when_the_runtime_caused_it() -> None:
    s = SafetySupervisor()
    s.update(0, 0, True, True)
    for t in np.arange(10, 3000, 10) * MS:
        s.update(int(t), 0, False, True)
    d = s.update(3000 * MS, 2999 * MS, False, True, send_gap_ns=16 * MS)  # kept sending, but 3 s > 2 s
    assert d.mode is Mode.HOLD and s.hold_causes == {SAMPLES_LATE: 1} and s.auto_resumes == 0
