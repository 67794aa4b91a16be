"""The head beyond reach: an operator who turns around, replayed through the real retargeting, loop, IK and MuJoCo stand-in.

The trace is synthesised like recorded head motion: the heading sweeps past
180 deg (where it wraps to -180) and back, while pitch and roll keep moving.
Before issue 15 the robot, sat at its yaw limit, pitched down ~30 deg and
then swung ~270 deg the other way when the target wrapped.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from kinematics.description import RobotDescription
from kinematics.fk import ForwardKinematics
from kinematics.rotations import matrix_to_quaternion
from sim_backend import SimBackend, SimConfig
from teleop_rt.loop import LoopConfig
from teleop_rt.loop_factory import build_loop
from teleop_rt.operator.sample import OperatorSample, TrackedPose
from teleop_rt.retarget import Retargeter, _zyx
from teleop_rt.sources import ReplaySource
from teleop_rt.timing import SyntheticClock

RATE = 120.0
PERIOD_NS = round(1e9 / RATE)
START_NS = 5_000_000_000
SAMPLE_HZ = 30.0


def _rot(yaw: float, pitch: float, roll: float) -> np.ndarray:
    cy, sy, cp, sp, cr, sr = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch), math.cos(roll), math.sin(roll)
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1.0]])
    Ry = np.array([[cp, 0, sp], [0, 1.0, 0], [-sp, 0, cp]])
    Rx = np.array([[1.0, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return Rz @ Ry @ Rx


def turn_around_trace(direction: float) -> list[tuple[float, float, float, float]]:
    """(t, yaw, pitch, roll): settle, turn 235 deg over 5 s (past +-180), look around 2 s, turn back over 5 s, settle."""
    out = []
    n = int(15.0 * SAMPLE_HZ)
    for k in range(n):
        t = k / SAMPLE_HZ
        if t < 1.0:
            u = 0.0
        elif t < 6.0:
            u = 0.5 - 0.5 * math.cos(math.pi * (t - 1.0) / 5.0)
        elif t < 8.0:
            u = 1.0
        elif t < 13.0:
            u = 0.5 + 0.5 * math.cos(math.pi * (t - 8.0) / 5.0)
        else:
            u = 0.0
        yaw = direction * math.radians(235.0) * u
        yaw = (yaw + math.pi) % (2 * math.pi) - math.pi  # as a headset reports it: wrapped to (-180, 180]
        pitch = math.radians(12.0) * math.sin(2 * math.pi * 0.25 * t)  # nodding, about 0.25 Hz
        roll = math.radians(6.0) * math.sin(2 * math.pi * 0.2 * t)
        out.append((t, yaw, pitch, roll))
    return out


def _sample(k: int, t: float, R: np.ndarray) -> OperatorSample:
    head = TrackedPose(position=np.array([0.0, 0.0, 1.6]), orientation=matrix_to_quaternion(R), tracked=True)
    return OperatorSample(receive_ns=int(t * 1e9), protocol="v1", seq=k, sent_ns=None, head=head, left=None, right=None, face={})


@pytest.mark.parametrize("direction", [1.0, -1.0], ids=["turning-left", "turning-right"])
def test_turning_around_holds_the_yaw_at_the_limit_and_keeps_pitch_and_roll(description: RobotDescription, direction: float) -> None:
    retargeter = Retargeter(description)
    trace = turn_around_trace(direction)
    targets, beyond = [], []
    for k, (t, yaw, pitch, roll) in enumerate(trace):
        targets.append(retargeter.retarget(_sample(k, t, _rot(yaw, pitch, roll))).targets)
        beyond.append((t, retargeter.reach.beyond, retargeter.reach.hint))
    lo, hi = retargeter.reach.yaw_range
    limit = hi if direction > 0 else lo
    side, hint = ("left", "turn back right") if direction > 0 else ("right", "turn back left")
    # The operator is told while (and only while) past the range, on the side they turned to.
    assert {(b, h) for t, b, h in beyond if 5.0 < t < 9.0} == {(side, hint)}
    assert all(b is None for t, b, _ in beyond if t < 2.0 or t > 13.5)

    clock = SyntheticClock(start_ns=START_NS, read_ns=1)
    fk = ForwardKinematics(description)
    measured = []
    with SimBackend(description, SimConfig(realtime=False, stream_cameras=())) as backend:
        loop = build_loop(description, backend, ReplaySource(targets, start_ns=START_NS), LoopConfig(rate_hz=RATE), clock=clock)
        for _ in range(int(len(trace) / SAMPLE_HZ * RATE)):
            now = clock.t_ns
            loop.tick(now)
            state = backend.step(1.0 / RATE)
            clock.t_ns += PERIOD_NS
            t = (now - START_NS) / 1e9
            measured.append((t, *_zyx(fk.frame_transform(state.position, description.frames.head)[:3, :3])))
    assert loop.counters.ik_failures == 0
    m = np.array(measured)
    t, yaw = m[:, 0], np.unwrap(m[:, 1])
    # Never swings through: the head goes out to the limit and back, no further (the path of a 270 deg swing is far longer).
    assert np.max(np.abs(yaw)) < abs(limit) + math.radians(6.0)
    path = float(np.sum(np.abs(np.diff(yaw))))
    assert path < 2 * abs(limit) + math.radians(25.0), f"head yaw travelled {math.degrees(path):.0f} deg"
    # Beyond reach it holds at the limit ...
    held = (t > 5.0) & (t < 8.5)
    assert np.all(np.abs(yaw[held] - limit) < math.radians(6.0)), np.degrees(yaw[held]).round(1)
    # ... and pitch and roll keep following the operator (no pitching down while the yaw is stuck).
    want = {round(tt, 3): (p, r) for tt, _, p, r in trace}
    k_of = np.searchsorted(np.array([tt for tt, *_ in trace]), t[held], side="right") - 1
    op = np.array([trace[k][2:] for k in k_of])
    assert want
    assert np.max(np.abs(m[held, 2] - op[:, 0])) < math.radians(6.0), "pitch does not follow while beyond reach"
    assert np.max(np.abs(m[held, 3] - op[:, 1])) < math.radians(6.0), "roll does not follow while beyond reach"
    # And it comes back to forward with the operator.
    assert abs(yaw[-1]) < math.radians(3.0)


def test_a_recentre_ends_beyond_reach(description: RobotDescription) -> None:
    retargeter = Retargeter(description)
    for k, yaw in enumerate(np.radians(np.linspace(0.0, 200.0, 60))):
        retargeter.retarget(_sample(k, k / 30.0, _rot(float(yaw), 0.0, 0.0)))
    assert retargeter.reach.beyond == "left" and retargeter.reach.operator_yaw_rad > math.pi
    s = _sample(99, 3.0, _rot(math.radians(200.0), 0.0, 0.0))
    retargeter.recentre(s)
    retargeter.retarget(s)
    assert retargeter.reach.beyond is None and abs(retargeter.reach.operator_yaw_rad) < 1e-9
