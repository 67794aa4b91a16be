"""The loop is given its parts: tick observers hear every tick (lock-step stand-in), parts for another period are refused."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from kinematics.description import RobotDescription
from kinematics.ik import IKConfig, WholeBodyIK, hand_pose_of
from kinematics.robot_interface import RobotBackend
from kinematics.rotations import axis_angle_to_quaternion
from kinematics.smoothing import JointSmoother, SmootherConfig
from kinematics.targets import BodyTargets
from sim_backend import SimBackend, SimConfig
from teleop_rt.loop import ControlLoop, LoopConfig
from teleop_rt.loop_factory import build_loop
from teleop_rt.observers import TickRecord
from teleop_rt.sources import ReplaySource
from teleop_rt.supervisor import Mode
from teleop_rt.telemetry import LatencyTelemetry
from teleop_rt.timing import SyntheticClock

RATE = 120.0
PERIOD_NS = round(1e9 / RATE)
START_NS = 5_000_000_000


class Notes:
    """An observer that copies what each tick hands it."""

    def __init__(self) -> None:
        self.rows: list[tuple[int, int | None, bool, bool, object, int | None]] = []

    def on_tick(self, tick: TickRecord) -> None:
        self.rows.append((tick.tick_ns, tick.command_ns, tick.tracking, tick.active, tick.ack, tick.update.sample_ns))

    def status_fields(self) -> dict[str, object]:
        return {"notes_ticks": len(self.rows)}


@pytest.fixture()
def backend(description: RobotDescription) -> Iterator[SimBackend]:
    with SimBackend(description, SimConfig(realtime=False)) as sim:
        yield sim


def sweep(description: RobotDescription, n: int) -> list[BodyTargets]:
    ik = WholeBodyIK(description)
    left, right = hand_pose_of(ik, "left"), hand_pose_of(ik, "right")
    yaws = np.linspace(0.0, 0.5, n)
    return [
        BodyTargets(
            head_orientation=axis_angle_to_quaternion([0, 0, 1], float(y)), left_hand=left, right_hand=right, stamp_ns=k * 2 * PERIOD_NS
        )
        for k, y in enumerate(yaws)
    ]


def test_every_tick_reaches_every_observer_in_order_and_their_status_fields_join(
    description: RobotDescription, backend: SimBackend
) -> None:
    clock = SyntheticClock(start_ns=START_NS, read_ns=1)
    notes, telemetry = Notes(), LatencyTelemetry()
    order: list[str] = []

    class First:
        def on_tick(self, tick: TickRecord) -> None:
            order.append("first")

        def status_fields(self) -> dict[str, object]:
            return {}

    class Second(First):
        def on_tick(self, tick: TickRecord) -> None:
            order.append("second")

    source = ReplaySource(sweep(description, 30), start_ns=START_NS)  # 0.5 s of 60 Hz targets, then silence
    loop = build_loop(description, backend, source, LoopConfig(rate_hz=RATE), clock=clock, observers=(notes, telemetry, First(), Second()))
    n = 120
    starts = []
    for _ in range(n):
        starts.append(clock.t_ns)
        loop.tick(clock.t_ns)
        backend.step(1.0 / RATE)
        clock.t_ns += PERIOD_NS
    assert len(notes.rows) == n and order == ["first", "second"] * n
    assert [r[0] for r in notes.rows] == starts  # the start each tick was handed
    assert all(r[1] is not None and r[1] >= r[0] for r in notes.rows)  # every command went out, after the tick began
    assert all(r[4] is None for r in notes.rows)  # the in-process stand-in has nothing to acknowledge
    assert notes.rows[0][2] and notes.rows[0][3]  # engaged and tracking from the first target
    assert all(r[2] == r[3] for r in notes.rows)  # tracking exactly while active (the source always has targets)
    assert not notes.rows[-1][2]  # the source went silent: held, not tracking
    status = loop.status()
    assert status["notes_ticks"] == n
    assert status["latency"]["arrival_to_command"]["total"] == 30  # type: ignore[index]  # status is dict[str, object]; one hop per sample, fed as an observer
    assert "command_to_state" not in status["latency"]  # type: ignore[operator]  # as above; no acknowledgements, no hop


def test_a_failed_command_reaches_the_observers_as_none(description: RobotDescription) -> None:
    clock = SyntheticClock(start_ns=START_NS, read_ns=1)
    notes = Notes()
    backend = SimBackend(description, SimConfig(realtime=False))  # never connected: send_command raises BackendError
    loop = build_loop(
        description,
        backend,
        ReplaySource(sweep(description, 5), start_ns=START_NS),
        LoopConfig(rate_hz=RATE),
        clock=clock,
        observers=(notes,),
    )
    loop.tick(clock.t_ns)
    assert loop.counters.backend_errors == 1
    assert notes.rows and notes.rows[0][1] is None and notes.rows[0][4] is None
    assert loop.last_decision is not None and loop.last_decision.mode is not Mode.ACTIVE  # the dead backend is a fault: held


def test_parts_for_another_period_are_refused(description: RobotDescription, backend: SimBackend) -> None:
    source = ReplaySource(sweep(description, 2), start_ns=START_NS)
    good_ik = WholeBodyIK(description, IKConfig(dt=1.0 / RATE))
    good_smoother = JointSmoother(description, SmootherConfig(dt=1.0 / RATE))
    ControlLoop(description, backend, source, good_ik, good_smoother, LoopConfig(rate_hz=RATE))  # the right parts: accepted
    with pytest.raises(ValueError, match="ik steps"):
        ControlLoop(
            description, backend, source, WholeBodyIK(description, IKConfig(dt=1.0 / 60.0)), good_smoother, LoopConfig(rate_hz=RATE)
        )
    with pytest.raises(ValueError, match="smoother steps"):
        ControlLoop(
            description, backend, source, good_ik, JointSmoother(description, SmootherConfig(dt=1.0 / 60.0)), LoopConfig(rate_hz=RATE)
        )


def test_the_in_process_stand_in_says_it_has_nothing_to_acknowledge(backend: SimBackend) -> None:
    assert isinstance(backend, RobotBackend) and backend.command_ack() is None  # the Zenoh backend's acks: test_zenoh_hil


@pytest.mark.parametrize("freeze", [True, False])
def test_the_loop_freezes_what_lived_before_it_while_it_runs(description: RobotDescription, backend: SimBackend, freeze: bool) -> None:
    import gc

    frozen_during: list[int] = []

    class FreezeCount(Notes):
        def on_tick(self, tick: TickRecord) -> None:
            frozen_during.append(gc.get_freeze_count())

    clock = SyntheticClock(start_ns=START_NS, read_ns=1)
    source = ReplaySource(sweep(description, 4), start_ns=START_NS)
    loop = build_loop(description, backend, source, LoopConfig(rate_hz=RATE, freeze_gc=freeze), clock=clock, observers=(FreezeCount(),))
    assert gc.get_freeze_count() == 0
    loop.run(duration_s=5 / RATE)
    assert len(frozen_during) >= 3
    if freeze:  # the start-up's objects sat out of the collector's way during the ticks, and are back in it after
        assert min(frozen_during) > 1000
    else:
        assert max(frozen_during) == 0
    assert gc.get_freeze_count() == 0
