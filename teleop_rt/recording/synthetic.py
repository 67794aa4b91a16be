r"""Synthetic :class:`~teleop_rt.recording.recorder.TickSnapshot`\ s: every field the rows are made of, varied tick by tick.

For the writer-process tests (the same snapshots through both writers) and ``teleop-rt measure recording``.
"""

from __future__ import annotations

import math

import numpy as np

from kinematics.description import RobotDescription
from kinematics.robot_interface import Expression, JointState
from kinematics.rotations import axis_angle_to_quaternion
from kinematics.targets import BodyTargets, EyeParams, Pose
from teleop_rt.operator.sample import BLEND_SHAPES, ControllerInput, OperatorSample, TrackedPose
from teleop_rt.recording.recorder import TickSnapshot
from teleop_rt.telemetry import LatestHops


def synthetic_snapshot(description: RobotDescription, tick: int, now_ns: int) -> TickSnapshot:
    """Tick ``tick`` of 120 Hz at loop time ``now_ns``: a moving joint state, targets with one hand clutched at times, a v1 sample, the mouse, eyes."""
    t = tick / 120
    n = description.n_joints
    q = np.array(description.rest, dtype=np.float64) + 0.05 * np.sin(t + np.arange(n))
    state = JointState(now_ns - 2_000_000, q, 0.05 * np.cos(t + np.arange(n)))
    head = axis_angle_to_quaternion([0, 0, 1], 0.3 * math.sin(2 * math.pi * t / 2))
    left = None if (tick // 40) % 3 == 1 else Pose.make([0.3, 0.2 + 0.02 * math.sin(t), 1.1], [0, 0, 0, 1])
    eye = EyeParams(upper_lid=-0.2 * abs(math.sin(t)), gaze_x=0.3 * math.sin(t))
    targets = BodyTargets(
        head, left, Pose.make([0.3, -0.2, 1.1], head), (0.1, -0.1 * math.cos(t)), eye, EyeParams(), stamp_ns=now_ns - 9_000_000
    )
    pose = TrackedPose(np.array([0.3, -0.2, 1.2]), head, tracked=tick % 50 != 7)
    face = {name: 0.1 * i * abs(math.sin(t)) for i, name in enumerate(BLEND_SHAPES)}
    sample = OperatorSample(
        now_ns - 5_000_000,
        "v1",
        tick,
        1_700_000_000_000_000_000 + tick,
        TrackedPose(np.array([0.0, 0.0, 1.6]), head),
        None if tick % 30 < 5 else ControllerInput(pose, trigger=0.2, grip=0.9),
        ControllerInput(pose, trigger=0.0, grip=0.1),
        face if tick % 20 else {},
        gaze=head if tick % 2 else None,
        mood="curious" if tick % 3 else None,
        target_object=pose if tick % 4 else None,
    )
    mouse = None if tick % 25 == 3 else Pose.make([0.4, 0.0, 0.8 + 0.01 * math.sin(t)])
    latency = LatestHops(1_500_000 + tick, None if tick % 2 else 300_000)
    return TickSnapshot(now_ns, state, targets if tick % 37 else None, sample, mouse, Expression(eye, eye) if tick % 5 else None, latency)
