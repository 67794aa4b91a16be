"""``teleop-rt measure ik``: whole-body IK and smoothing cost, beside a DLS baseline.

One synthetic teleoperation target stream (smooth hand, head and ear motion
at the loop rate, like a 1.5x-scaled operator) is fed to: the whole-body
Placo IK with self-collision, the same without self-collision, the Ruckig
smoother, and the two-arm damped-least-squares baseline. Times are per call;
tracking error is the hand position error after each step.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from kinematics.baseline_dls import DampedLeastSquaresIK
from kinematics.description import RobotDescription
from kinematics.fk import ForwardKinematics
from kinematics.ik import IKConfig, WholeBodyIK
from kinematics.rotations import axis_angle_to_quaternion, matrix_to_quaternion, quaternion_multiply
from kinematics.smoothing import JointSmoother, SmootherConfig
from kinematics.targets import BodyTargets, Pose
from teleop_rt.measure.report import Figure, StageReport

IK_P99_BUDGET_US = 300.0  # DESIGN.md: whole-body IK solve (20 DoF, self-collision on) p99 < 0.3 ms


@dataclass(frozen=True)
class IKBenchConfig:
    """How long and what to measure."""

    ticks: int = 3000  # 25 s of targets at 120 Hz
    warmup: int = 60  # ticks discarded per solver (allocation, caches)
    dt: float = 1.0 / 120.0
    seed: int = 0
    hand_amplitude: float = 0.12  # [m] per axis, around the rest hand pose
    rotation_amplitude: float = 0.35  # [rad]
    floor_s: float = 1.0  # [s] each machine-floor probe after the solvers (teleop_rt.measure.floor); 0: none


def synthetic_targets(description: RobotDescription, config: IKBenchConfig) -> list[BodyTargets]:
    """A smooth operator-like target stream: sums of random sinusoids (0.05-0.6 Hz)."""
    rng = np.random.default_rng(config.seed)
    fk = ForwardKinematics(description)
    fk.update(description.rest)
    rest = {side: fk.transform(getattr(description.frames, f"{side}_end_effector")) for side in ("left", "right")}
    t = np.arange(config.ticks) * config.dt

    def wave(n: int, amplitude: float) -> NDArray[np.float64]:
        freqs = rng.uniform(0.05, 0.6, size=(n, 3))
        phases = rng.uniform(0, 2 * math.pi, size=(n, 3))
        return amplitude / 3 * np.sin(2 * math.pi * freqs[None] * t[:, None, None] + phases[None]).sum(axis=2)

    hands = {side: wave(3, config.hand_amplitude) for side in ("left", "right")}
    hand_rot = {side: wave(3, config.rotation_amplitude) for side in ("left", "right")}
    head = wave(2, 0.5)
    ears = wave(2, 1.0)
    stream = []
    for k in range(config.ticks):
        poses = {}
        for side in ("left", "right"):
            T = rest[side]
            rv = hand_rot[side][k]
            dq = axis_angle_to_quaternion(rv, float(np.linalg.norm(rv))) if np.linalg.norm(rv) > 1e-9 else np.array([0, 0, 0, 1.0])
            q = quaternion_multiply(dq, matrix_to_quaternion(T[:3, :3]))
            poses[side] = Pose.make(T[:3, 3] + hands[side][k], q / np.linalg.norm(q))
        yaw = axis_angle_to_quaternion([0, 0, 1], float(head[k, 0]))
        pitch = axis_angle_to_quaternion([0, 1, 0], float(head[k, 1]) * 0.5)
        stream.append(
            BodyTargets(
                head_orientation=quaternion_multiply(yaw, pitch),
                left_hand=poses["left"],
                right_hand=poses["right"],
                ears=(float(np.clip(ears[k, 0], -1.5, 1.5)), float(np.clip(ears[k, 1], -1.5, 1.5))),
            )
        )
    return stream


def _hands(target: BodyTargets) -> tuple[Pose, Pose]:
    if target.left_hand is None or target.right_hand is None:
        raise ValueError("the benchmark stream must set both hands")
    return target.left_hand, target.right_hand


def _hand_errors(fk: ForwardKinematics, q: NDArray[np.float64], target: BodyTargets) -> float:
    """Worse of the two hands' position errors [m]."""
    left, right = _hands(target)
    fk.update(q)
    f = fk.description.frames
    e_l = np.linalg.norm(fk.transform(f.left_end_effector)[:3, 3] - left.position)
    e_r = np.linalg.norm(fk.transform(f.right_end_effector)[:3, 3] - right.position)
    return float(max(e_l, e_r))


def run_ik_stage(
    description: RobotDescription, config: IKBenchConfig | None = None, samples: dict[str, list[float]] | None = None
) -> StageReport:
    """Measure IK (with/without self-collision), the smoother and the DLS baseline on one stream.

    ``samples``, when given, receives the raw samples of every figure and baseline (by name, in the figure's unit).
    """
    cfg = config or IKBenchConfig()
    raw: dict[str, list[float]] = samples if samples is not None else {}
    stream = synthetic_targets(description, cfg)
    fk = ForwardKinematics(description)
    report = StageReport(stage="ik")
    n_warm = min(cfg.warmup, len(stream) // 2)

    for name, self_collision in (("ik_self_collision", True), ("ik_no_self_collision", False)):
        ik = WholeBodyIK(description, IKConfig(dt=cfg.dt, self_collision=self_collision))
        times, errors, failures = [], [], 0
        for k, target in enumerate(stream):
            t0 = time.perf_counter_ns()
            result = ik.solve(target)
            t1 = time.perf_counter_ns()
            failures += not result.ok
            if k >= n_warm:
                times.append((t1 - t0) / 1e3)
                errors.append(_hand_errors(fk, result.q, target) * 1e3)
        report.figures[name] = Figure.of(times, "us")
        report.figures[f"{name}_hand_error"] = Figure.of(errors, "mm")
        raw[name], raw[f"{name}_hand_error"] = times, errors
        if failures:
            report.notes.append(f"{name}: {failures} ticks held the last solution")

    smoother = JointSmoother(description, SmootherConfig(dt=cfg.dt))
    ik = WholeBodyIK(description, IKConfig(dt=cfg.dt))
    targets_q = [ik.solve(target).q for target in stream]
    times = []
    for k, q in enumerate(targets_q):
        t0 = time.perf_counter_ns()
        smoother.update(q)
        t1 = time.perf_counter_ns()
        if k >= n_warm:
            times.append((t1 - t0) / 1e3)
    report.figures["smoother_update"] = Figure.of(times, "us")
    raw["smoother_update"] = times

    dls = DampedLeastSquaresIK(description, dt=cfg.dt)
    times, errors = [], []
    for k, target in enumerate(stream):
        left, right = _hands(target)
        T_l, T_r = left.as_matrix(), right.as_matrix()
        t0 = time.perf_counter_ns()
        q = dls.solve(T_l, T_r)
        t1 = time.perf_counter_ns()
        if k >= n_warm:
            times.append((t1 - t0) / 1e3)
            errors.append(_hand_errors(fk, q, target) * 1e3)
    report.baselines["dls_two_arms"] = Figure.of(times, "us")
    report.baselines["dls_two_arms_hand_error"] = Figure.of(errors, "mm")
    raw["dls_two_arms"], raw["dls_two_arms_hand_error"] = times, errors

    report.add_ratio("ik_self_collision", "dls_two_arms", "median")
    report.add_ratio("ik_no_self_collision", "dls_two_arms", "median")
    report.add_ratio("ik_self_collision_hand_error", "dls_two_arms_hand_error", "median")
    report.add_budget("ik_self_collision", "p99", IK_P99_BUDGET_US)
    if cfg.floor_s > 0:  # what the machine itself did, beside the solver's tail
        from teleop_rt.measure.floor import add_floor_to, measure_floor

        add_floor_to(report, measure_floor(cfg.floor_s))
    return report
