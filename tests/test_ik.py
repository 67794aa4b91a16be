"""Whole-body IK: reaching, limits, self-collision, bad input, solver failures."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kinematics.description import RobotDescription
from kinematics.errors import InvalidTargetError
from kinematics.fk import ForwardKinematics
from kinematics.ik import IKConfig, WholeBodyIK, hand_pose_of
from kinematics.rotations import axis_angle_to_quaternion, matrix_to_quaternion, quaternion_angle
from kinematics.targets import BodyTargets, EyeParams, Pose

DT = 1.0 / 120.0
MARGIN_TOLERANCE = 5e-4  # [m] the QP keeps the margin to its solver tolerance


@pytest.fixture(scope="module")
def ik(description: RobotDescription) -> WholeBodyIK:
    return WholeBodyIK(description)


def pose_of(T: np.ndarray) -> Pose:
    return Pose.make(T[:3, 3], matrix_to_quaternion(T[:3, :3]))


def reachable_targets(description: RobotDescription, rng: np.random.Generator, spread: float) -> tuple[BodyTargets, np.ndarray]:
    """Targets made by FK of a random collision-free configuration near rest."""
    fk = ForwardKinematics(description)
    ik = WholeBodyIK(description)
    while True:
        q = np.clip(description.rest + rng.uniform(-spread, spread, description.n_joints), description.lower, description.upper)
        ik.reset(q)
        if ik.min_self_collision_distance() > 0.05:
            break
    fk.update(q)
    f = description.frames
    targets = BodyTargets(
        head_orientation=matrix_to_quaternion(fk.transform(f.head)[:3, :3]),
        left_hand=pose_of(fk.transform(f.left_end_effector)),
        right_hand=pose_of(fk.transform(f.right_end_effector)),
        ears=(float(q[description.index("left_ear")]), float(q[description.index("right_ear")])),
    )
    return targets, q


def test_reaches_reachable_targets(description: RobotDescription, ik: WholeBodyIK) -> None:
    rng = np.random.default_rng(11)
    fk = ForwardKinematics(description)
    for trial in range(5):
        targets, _ = reachable_targets(description, rng, spread=0.5)
        ik.reset()
        for _ in range(600):  # 5 s of ticks
            result = ik.solve(targets)
            assert result.ok, result.reason
        r = ik.residuals()
        assert r.left_position < 1e-3 and r.right_position < 1e-3, (trial, r)
        assert r.left_orientation < math.radians(0.5) and r.right_orientation < math.radians(0.5), (trial, r)
        assert r.head_orientation < math.radians(0.5), (trial, r)
        # The residuals are honest: recompute them with an independent FK.
        fk.update(result.q)
        assert targets.left_hand is not None
        assert np.linalg.norm(fk.transform(description.frames.left_end_effector)[:3, 3] - targets.left_hand.position) < 1e-3
        ears = result.q[description.group_indices("ears")]
        assert np.allclose(ears, targets.ears, atol=1e-3)


def random_target(rng: np.random.Generator, description: RobotDescription) -> BodyTargets:
    """Anything from comfortable to far out of reach, including through the body."""

    def hand(side: float) -> Pose:
        center = np.array([0.35, side * 0.25, 1.0])
        p = center + rng.uniform(-1.0, 1.0, 3) * rng.choice([0.1, 0.4, 1.2])
        return Pose.make(p, axis_angle_to_quaternion(rng.normal(size=3), rng.uniform(-math.pi, math.pi)))

    return BodyTargets(
        head_orientation=axis_angle_to_quaternion(rng.normal(size=3), rng.uniform(-math.pi, math.pi)),
        left_hand=hand(1.0),
        right_hand=hand(-1.0),
        ears=tuple(rng.uniform(-math.pi, math.pi, 2)),
    )


def test_random_targets_respect_limits_steps_and_margin(description: RobotDescription) -> None:
    ik = WholeBodyIK(description)
    rng = np.random.default_rng(5)
    d = description
    q_prev = ik.q
    target = random_target(rng, d)
    for tick in range(1200):
        if tick % 30 == 0:  # a new target every 0.25 s: jumps included
            target = random_target(rng, d)
        result = ik.solve(target)
        assert result.ok, result.reason
        q = result.q
        assert d.within_limits(q), tick
        assert np.all(np.abs(q - q_prev) <= d.velocity * DT * (1 + 1e-3) + 1e-9), tick
        assert ik.min_self_collision_distance() >= ik.config.self_collision_margin - MARGIN_TOLERANCE, tick
        q_prev = q


def test_hands_driven_through_each_other_and_the_torso_keep_the_margin(description: RobotDescription) -> None:
    ik = WholeBodyIK(description)
    left, right = hand_pose_of(ik, "left"), hand_pose_of(ik, "right")
    crossed = BodyTargets(
        head_orientation=[0, 0, 0, 1],
        left_hand=Pose.make(right.position + [0, -0.1, 0], left.orientation),
        right_hand=Pose.make(left.position + [0, 0.1, 0], right.orientation),
    )
    into_torso = BodyTargets(
        head_orientation=[0, 0, 0, 1],
        left_hand=Pose.make([0.0, 0.0, 1.0], left.orientation),
        right_hand=Pose.make([0.0, 0.0, 1.2], right.orientation),
    )
    for targets in (crossed, into_torso):
        ik.reset()
        closest = math.inf
        for _ in range(480):
            result = ik.solve(targets)
            assert result.ok, result.reason
            closest = min(closest, ik.min_self_collision_distance())
        assert closest >= ik.config.self_collision_margin - MARGIN_TOLERANCE
        assert ik.residuals().left_position > 0.05  # it was stopped, not allowed through


def test_unreachable_target_gives_best_effort_within_limits(description: RobotDescription, ik: WholeBodyIK) -> None:
    ik.reset()
    far = BodyTargets(head_orientation=[0, 0, 0, 1], left_hand=Pose.make([3.0, 2.0, 1.0]))
    errors = []
    for _ in range(600):
        result = ik.solve(far)
        assert result.ok and description.within_limits(result.q)
        errors.append(ik.residuals().left_position)
    assert errors[-1] < errors[0]  # it reached toward the target
    assert errors[-1] == pytest.approx(errors[-50], abs=1e-3)  # and settled there


def test_none_hands_hold_their_target(description: RobotDescription, ik: WholeBodyIK) -> None:
    ik.reset()
    start = hand_pose_of(ik, "right")
    target = BodyTargets(head_orientation=axis_angle_to_quaternion([0, 0, 1], 0.6), left_hand=None, right_hand=None)
    for _ in range(480):
        assert ik.solve(target).ok
    end = hand_pose_of(ik, "right")
    assert np.linalg.norm(end.position - start.position) < 1e-3
    assert quaternion_angle(end.orientation, start.orientation) < math.radians(0.5)
    assert ik.residuals().head_orientation < math.radians(0.5)


@pytest.mark.parametrize(
    "build",
    [
        lambda: Pose.make([float("nan"), 0, 1]),
        lambda: Pose.make([float("inf"), 0, 1]),
        lambda: Pose.make([1e9, 0, 1]),
        lambda: Pose.make([0.4, 0.2], [0, 0, 0, 1]),
        lambda: Pose.make([0.4, 0.2, 1.0], [0, 0, 0, 0]),
        lambda: BodyTargets(head_orientation=[0, 0, float("nan"), 1]),
        lambda: BodyTargets(head_orientation=[0, 0, 0, 1], ears=(0.0, 1e9)),
        lambda: BodyTargets(head_orientation=[0, 0, 0, 1], ears=(0.0,)),
        lambda: BodyTargets(head_orientation=[0, 0, 0, 1], left_hand="here"),  # type: ignore[arg-type]
        lambda: BodyTargets(head_orientation=[0, 0, 0, 1], left_eye=EyeParams(scale=float("nan"))),
        lambda: EyeParams(gaze_x=3.0),
        lambda: EyeParams(rotation="up"),  # type: ignore[arg-type]
    ],
)
def test_bad_targets_are_refused_at_construction(build: object) -> None:
    with pytest.raises(InvalidTargetError):
        build()  # type: ignore[operator]


def test_smuggled_bad_targets_leave_the_last_command(description: RobotDescription, ik: WholeBodyIK) -> None:
    ik.reset()
    good = BodyTargets(head_orientation=axis_angle_to_quaternion([0, 0, 1], 0.3))
    for _ in range(10):
        before = ik.solve(good).q
    corrupted = BodyTargets(head_orientation=[0, 0, 0, 1], left_hand=Pose.make([0.4, 0.3, 1.0]))
    object.__setattr__(corrupted.left_hand, "_matrix", np.full((4, 4), np.nan))  # bypasses validation
    for bad in (corrupted, "targets", None, 42):
        result = ik.solve(bad)  # type: ignore[arg-type]
        assert not result.ok and "invalid targets" in (result.reason or "")
        assert np.array_equal(result.q, before)
        assert np.array_equal(ik.q, before)
    assert ik.solve(good).ok  # and it carries on


def test_real_qp_failure_holds_and_recovery_escapes(description: RobotDescription) -> None:
    d = description
    rng = np.random.default_rng(0)
    probe = WholeBodyIK(d)
    while True:  # a left-arm configuration deep inside the body
        q = d.rest.copy()
        idx = d.group_indices("left_arm")
        q[idx] = rng.uniform(d.lower[idx], d.upper[idx])
        probe.reset(q)
        if probe.min_self_collision_distance() < -0.03:
            break
    hold_here = BodyTargets(head_orientation=[0, 0, 0, 1])

    strict = WholeBodyIK(d, IKConfig(self_collision_recovery=False))
    strict.reset(q)
    result = strict.solve(hold_here)
    assert not result.ok and "QPError" in (result.reason or "")
    assert np.array_equal(result.q, q)

    recovering = WholeBodyIK(d)
    recovering.reset(q)
    first = recovering.solve(hold_here)
    assert first.ok and "recovering" in (first.reason or "")
    for _ in range(240):
        result = recovering.solve(hold_here)
        assert result.ok and d.within_limits(result.q)
    assert recovering.min_self_collision_distance() >= recovering.config.self_collision_margin - MARGIN_TOLERANCE


def test_reset_refuses_bad_states(description: RobotDescription, ik: WholeBodyIK) -> None:
    ik.reset()
    before = ik.q
    for bad in (np.zeros(3), np.full(description.n_joints, np.nan), description.upper + 0.5):
        with pytest.raises(InvalidTargetError):
            ik.reset(bad)
        assert np.array_equal(ik.q, before)


def test_ears_beyond_their_limits_are_held_at_the_limit(description: RobotDescription, ik: WholeBodyIK) -> None:
    ik.reset()
    for _ in range(240):
        result = ik.solve(BodyTargets(head_orientation=[0, 0, 0, 1], ears=(3.0, -3.0)))
    ears = result.q[description.group_indices("ears")]
    assert np.allclose(ears, [description.upper[description.index("left_ear")], description.lower[description.index("right_ear")]])
