"""The loop's warm-up (``LoopConfig.warm_up``) changes nothing a tick computes: bit for bit the same outputs.

Each stage is checked on its own against a twin that is never warmed (the retargeter on random operator streams, the
smoother on random targets with brakes, the IK on moving targets), then the whole loop in lock-step with the stand-in;
and the timer calls the warm-up where it should (after a sleep, with the deadline), and the loop skips what does not fit.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from kinematics.description import RobotDescription
from kinematics.ik import WholeBodyIK, hand_pose_of
from kinematics.rotations import axis_angle_to_quaternion
from kinematics.smoothing import JointSmoother
from kinematics.targets import BodyTargets, Pose
from sim_backend import SimBackend, SimConfig
from teleop_rt.loop import WARM_UP_STAGES, LoopConfig
from teleop_rt.loop_factory import build_loop
from teleop_rt.retarget import SIDES, Retargeter
from teleop_rt.sources import ReplaySource
from teleop_rt.timing import LoopTimer, LoopTimerConfig, SyntheticClock
from tests.test_retarget_floats import random_stream
from tests.test_smoothing_floats import assert_same, random_target

RATE = 120.0
PERIOD_NS = round(1e9 / RATE)
START_NS = 5_000_000_000


def moving_targets(description: RobotDescription, n: int, seed: int) -> list[BodyTargets]:
    """Head sweeps and a left hand circling, the right hand held (None) now and then."""
    ik = WholeBodyIK(description)
    left, right = hand_pose_of(ik, "left"), hand_pose_of(ik, "right")
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        p = left.position + 0.12 * np.array([math.sin(k / 20), math.cos(k / 25) - 1.0, 0.3 * rng.standard_normal()])
        out.append(
            BodyTargets(
                head_orientation=axis_angle_to_quaternion([0.1, 0.3, 1.0], 1.2 * math.sin(k / 30)),
                left_hand=Pose.make(p, left.orientation, "left_hand"),
                right_hand=None if k % 50 < 10 else right,
                ears=(0.5 * math.sin(k / 10), -0.5 * math.sin(k / 10)),
                stamp_ns=k * PERIOD_NS,
            )
        )
    return out


@pytest.mark.parametrize("seed", [0, 1])
def test_retargeter_warm_up_changes_no_target(description: RobotDescription, seed: int) -> None:
    warm, cold = Retargeter(description), Retargeter(description)
    rng = np.random.default_rng(200 + seed)
    stream = random_stream(600, seed)
    previous = None
    for k, sample in enumerate(stream):
        if k % 200 == 100:
            warm.recentre(sample), cold.recentre(sample)
        if k % 150 == 75:
            poses = {
                side: Pose.make(0.3 * rng.standard_normal(3) + [0.3, 0.0, 1.0], axis_angle_to_quaternion(rng.standard_normal(3), 1.0))
                for side in SIDES
            }
            warm.anchor_hands(sample, poses), cold.anchor_hands(sample, poses)
        if previous is not None:
            warm.warm_up(previous)  # what the loop does: the last sample again, just before the tick
        warm.warm_up(sample)  # and even the next one (its heading, its clutch): nothing may stick
        a, b = warm.retarget(sample), cold.retarget(sample)
        ta, tb = a.targets, b.targets
        assert np.array_equal(ta.head_orientation, tb.head_orientation)
        for side in ("left_hand", "right_hand"):
            pa, pb = getattr(ta, side), getattr(tb, side)
            assert (pa is None) == (pb is None)
            if pa is not None and pb is not None:
                assert np.array_equal(pa.position, pb.position) and np.array_equal(pa.orientation, pb.orientation)
        assert (ta.ears, ta.left_eye, ta.right_eye, ta.stamp_ns) == (tb.ears, tb.left_eye, tb.right_eye, tb.stamp_ns)
        assert (a.clutched, a.clamped_blend_shapes, a.head_beyond) == (b.clutched, b.clamped_blend_shapes, b.head_beyond)
        assert warm.reach == cold.reach
        previous = sample


@pytest.mark.parametrize("seed", [0, 1])
def test_smoother_warm_up_changes_no_output(description: RobotDescription, seed: int) -> None:
    d = description
    warm, cold = JointSmoother(d), JointSmoother(d)
    rng = np.random.default_rng(seed)
    previous = d.rest.copy()
    for tick in range(900):
        if tick % 300 == 150:
            warm.brake(), cold.brake()
        elif tick % 300 == 200:
            warm.release(), cold.release()
        target = random_target(d, rng, previous)
        if isinstance(target, np.ndarray) and target.shape == previous.shape and np.isfinite(target).all():
            previous = np.clip(target.astype(np.float64), d.lower, d.upper)
        dt = float(rng.choice([1 / 120, 1 / 120, 1 / 60, 3 / 120, 1e-6, math.nan]))
        warm.warm_up()
        assert_same(warm.update(target, dt=dt), cold.update(target, dt=dt))


def test_ik_warm_up_changes_no_solution(description: RobotDescription) -> None:
    warm, cold, twice = WholeBodyIK(description), WholeBodyIK(description), WholeBodyIK(description)
    moved = 0
    for targets in moving_targets(description, 240, 0):
        warm.warm_up()
        a, b = warm.solve(targets), cold.solve(targets)
        assert a.ok and b.ok
        assert np.array_equal(a.q, b.q)
        # the check can fail: a second solve that does not put the state back gives another answer
        twice.solve(targets)
        moved += not np.array_equal(twice.solve(targets).q, b.q)
        twice.reset(b.q)
    assert moved > 100


def test_the_loop_with_and_without_its_warm_up_commands_the_same(description: RobotDescription) -> None:
    targets = moving_targets(description, 180, 1)
    commands: dict[bool, list[tuple[np.ndarray, np.ndarray]]] = {}
    warm_ups = {}
    for warm in (False, True):
        clock = SyntheticClock(start_ns=START_NS, read_ns=1)
        config = LoopConfig(rate_hz=RATE, warm_up=WARM_UP_STAGES if warm else ())
        with SimBackend(description, SimConfig(realtime=False)) as sim:
            loop = build_loop(description, sim, ReplaySource(targets, start_ns=START_NS), config, clock=clock)
            out = []
            for k in range(200):
                deadline = START_NS + k * PERIOD_NS
                clock.t_ns = deadline - 2_000_000  # the timer's sleep ends before the deadline: room to warm
                if warm:
                    loop.warm_up(deadline)
                clock.t_ns = deadline
                loop.tick(deadline)
                sim.step(1.0 / RATE)
                assert loop.last_command is not None
                out.append((loop.last_command.position.copy(), loop.last_command.velocity.copy()))
            commands[warm] = out
            warm_ups[warm] = dict(loop.warm_ups)
    assert warm_ups[False] == {}
    assert warm_ups[True]["ik"] > 150 and warm_ups[True]["smoothing"] == 200  # warmed, every tick it tracked
    assert warm_ups[True]["retarget"] == 0  # a replay source has nothing to retarget
    for (pa, va), (pb, vb) in zip(commands[False], commands[True], strict=True):
        assert np.array_equal(pa, pb) and np.array_equal(va, vb)


def test_a_stage_runs_only_when_its_last_warm_up_fits_before_the_deadline(description: RobotDescription, backend: SimBackend) -> None:
    clock = SyntheticClock(start_ns=START_NS, read_ns=1)
    targets = moving_targets(description, 10, 2)
    loop = build_loop(
        description, backend, ReplaySource(targets, start_ns=START_NS), LoopConfig(rate_hz=RATE, warm_up=("ik", "smoothing")), clock=clock
    )
    loop.tick(START_NS)
    clock.t_ns = START_NS + PERIOD_NS - 5_000_000
    loop.warm_up(START_NS + PERIOD_NS)
    assert loop.warm_ups == {"ik": 1, "smoothing": 1}
    clock.advance(1_000_000)
    # A synthetic clock's reads cost 1 ns each: the warm-ups "took" a few ns. With less room than the margin, nothing runs.
    loop.warm_up(clock.t_ns + loop.config.warm_up_margin_ns)
    assert loop.warm_ups == {"ik": 1, "smoothing": 1}
    loop.warm_up(clock.t_ns + loop.config.warm_up_margin_ns + 1_000)
    assert loop.warm_ups == {"ik": 2, "smoothing": 2}


@pytest.mark.parametrize("stages", [("ik", "ik"), ("policy",), ("retarget", "tick")])
def test_unknown_or_repeated_warm_up_stages_are_refused(
    description: RobotDescription, backend: SimBackend, stages: tuple[str, ...]
) -> None:
    source = ReplaySource(moving_targets(description, 2, 0), start_ns=START_NS)
    with pytest.raises(ValueError, match="warm_up"):
        build_loop(description, backend, source, LoopConfig(warm_up=stages))
    with pytest.raises(ValueError, match="warm_up_margin_ns"):
        build_loop(description, backend, source, LoopConfig(warm_up_margin_ns=-1))


def test_the_timer_warms_up_after_each_sleep_with_the_deadline() -> None:
    clock = SyntheticClock(start_ns=START_NS, read_ns=1_000)
    calls: list[tuple[int, int]] = []
    timer = LoopTimer(LoopTimerConfig(rate_hz=RATE, spin_ns=300_000), clock, warm_up=lambda deadline: calls.append((clock.t_ns, deadline)))
    t0 = timer.start()
    for k in range(1, 4):
        start = timer.wait()
        assert calls[-1][1] == t0 + k * PERIOD_NS  # called with this tick's deadline, before it
        assert calls[-1][0] < calls[-1][1] <= start
    assert len(calls) == 3
    clock.advance(2 * PERIOD_NS)  # a tick that overran: no sleep, no warm-up (its caches are warm)
    timer.wait()
    assert len(calls) == 3 and timer.overruns == 1
    # a warm-up that runs past the deadline is not hidden: the tick starts late and the wake-up error says so
    timer.warm_up = lambda deadline: clock.advance(500_000)
    timer.wait()
    assert timer.stats().wake_errors_ns[-1] >= 200_000
