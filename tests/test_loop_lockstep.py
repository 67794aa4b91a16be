"""The control loop on the stand-in in lock-step with a synthetic clock: deterministic, tick by tick."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kinematics.description import RobotDescription
from kinematics.ik import WholeBodyIK, hand_pose_of
from kinematics.rotations import axis_angle_to_quaternion
from kinematics.targets import BodyTargets
from sim_backend import SimBackend
from teleop_rt.loop import ControlLoop, LoopConfig
from teleop_rt.loop_factory import build_loop
from teleop_rt.sources import ReplaySource
from teleop_rt.supervisor import Decision, Mode
from teleop_rt.timing import SyntheticClock

RATE = 120.0
PERIOD_NS = round(1e9 / RATE)
START_NS = 5_000_000_000


@dataclass
class Tick:
    now_ns: int
    decision: Decision
    command_velocity: np.ndarray
    measured_position: np.ndarray


def run_ticks(loop: ControlLoop, backend: SimBackend, clock: SyntheticClock, ticks: int) -> list[Tick]:
    out = []
    for _ in range(ticks):
        now = clock.t_ns
        decision = loop.tick(now)
        state = backend.step(1.0 / RATE)
        assert loop.last_command is not None
        out.append(Tick(now, decision, loop.last_command.velocity.copy(), state.position.copy()))
        clock.t_ns += PERIOD_NS
    return out


def head_sweep(description: RobotDescription, yaws: np.ndarray, spacing_ns: int) -> list[BodyTargets]:
    ik = WholeBodyIK(description)
    left, right = hand_pose_of(ik, "left"), hand_pose_of(ik, "right")
    return [
        BodyTargets(
            head_orientation=axis_angle_to_quaternion([0, 0, 1], float(y)), left_hand=left, right_hand=right, stamp_ns=k * spacing_ns
        )
        for k, y in enumerate(yaws)
    ]


def test_stale_source_holds_after_the_threshold_and_brakes_within_the_limits(description: RobotDescription, backend: SimBackend) -> None:
    clock = SyntheticClock(start_ns=START_NS, read_ns=1)  # clock reads (stage timing) cost ~nothing
    # 1 s of 60 Hz targets sweeping the head fast, then silence.
    source = ReplaySource(head_sweep(description, np.linspace(0.0, 1.3, 60), 2 * PERIOD_NS), start_ns=START_NS)
    loop = build_loop(description, backend, source, LoopConfig(rate_hz=RATE), clock=clock)
    ticks = run_ticks(loop, backend, clock, 360)
    assert ticks[0].decision.mode is Mode.ACTIVE and ticks[0].decision.engaged_now
    last_sample_tick = 2 * 59  # the 60th target plays on tick 118
    i = description.index("neck_yaw")
    assert ticks[last_sample_tick].command_velocity[i] > 0.5  # mid-swing when the source falls silent

    hold_tick = next(k for k, t in enumerate(ticks) if t.decision.mode is Mode.HOLD)
    # Stale = no sample for more than 100 ms: the first tick past that holds, not earlier, not later.
    sample_ns = ticks[last_sample_tick].now_ns
    assert ticks[hold_tick].now_ns - sample_ns > 100_000_000
    assert ticks[hold_tick - 1].now_ns - sample_ns <= 100_000_000
    # From the hold, the command comes to rest within a jerk-limited stop of the neck's limits.
    v, a, j = description.velocity[i], description.acceleration[i], description.jerk[i]
    bound_ticks = (v / a + 2 * a / j) * RATE + 2
    rest_tick = next(k for k in range(hold_tick, len(ticks)) if np.max(np.abs(ticks[k].command_velocity)) < 1e-9)
    assert rest_tick - hold_tick <= bound_ticks
    # And it holds there: nothing moves for the rest of the run.
    assert all(t.decision.mode is Mode.HOLD for t in ticks[hold_tick:])
    settled = ticks[rest_tick + 60].measured_position
    assert np.allclose(ticks[-1].measured_position, settled, atol=1e-4)
    assert loop.supervisor.holds == 1 and loop.counters.engagements == 1


def test_backend_commands_stay_within_limits_for_wild_targets(description: RobotDescription, backend: SimBackend) -> None:
    clock = SyntheticClock(start_ns=START_NS, read_ns=1)  # clock reads (stage timing) cost ~nothing
    rng = np.random.default_rng(4)
    targets = [
        BodyTargets(
            head_orientation=axis_angle_to_quaternion(rng.normal(size=3), rng.uniform(-3, 3)),
            ears=tuple(rng.uniform(-3, 3, 2)),
            stamp_ns=k * PERIOD_NS,
        )
        for k in range(240)
    ]
    loop = build_loop(description, backend, ReplaySource(targets, start_ns=START_NS), LoopConfig(rate_hz=RATE), clock=clock)
    for t in run_ticks(loop, backend, clock, 240):
        assert np.all(np.abs(t.command_velocity) <= description.velocity + 1e-9)
        assert loop.last_command is not None and description.within_limits(loop.last_command.position)
    assert loop.counters.ik_failures == 0


def test_irregular_ticks_never_command_faster_than_the_limits(description: RobotDescription, backend: SimBackend) -> None:
    """Late ticks (3 periods) and bunched ones (a tenth of a period) on a fast head sweep: every command's step over
    the time since the one before stays within the velocity limits, and so does the stand-in."""
    clock = SyntheticClock(start_ns=START_NS, read_ns=1)
    yaws = np.clip(np.cumsum(np.full(360, 0.05)), -1.3, 1.3) * np.where(np.arange(360) < 180, 1, -1)  # 6 rad/s asked
    loop = build_loop(
        description,
        backend,
        ReplaySource(head_sweep(description, yaws, PERIOD_NS), start_ns=START_NS),
        LoopConfig(rate_hz=RATE),
        clock=clock,
    )
    rng = np.random.default_rng(7)
    last: tuple[int, np.ndarray] | None = None
    worst_ratio, worst_measured = 0.0, 0.0
    for _ in range(300):
        gap_ns = int(PERIOD_NS * rng.choice([1.0, 3.0, 0.1], p=[0.8, 0.1, 0.1]))
        now = clock.t_ns
        loop.tick(now)
        command = loop.last_command
        assert command is not None and command.effective_ns == now + PERIOD_NS
        if last is not None:
            speed = np.abs(command.position - last[1]) / ((command.effective_ns - last[0]) * 1e-9)
            worst_ratio = max(worst_ratio, float(np.max(speed / description.velocity)))
        last = (command.effective_ns, command.position.copy())
        state = backend.step(gap_ns * 1e-9)
        worst_measured = max(worst_measured, float(np.max(np.abs(state.velocity) / description.velocity)))
        clock.t_ns += gap_ns
    assert worst_ratio <= 1.0 + 1e-6
    assert worst_measured <= 1.0
    assert worst_ratio > 0.5  # the sweep did drive the neck near its limit
