"""``teleop-rt measure ik``: whole-body IK and smoothing cost, beside a DLS baseline.

One synthetic teleoperation target stream (smooth hand, head and ear motion
at the loop rate, like a 1.5x-scaled operator) is fed to: the whole-body
Placo IK with self-collision, the same without self-collision, the Ruckig
smoother, and the two-arm damped-least-squares baseline. Times are per call;
tracking error is the hand position error after each step.

Each solver is timed twice: back-to-back (one call straight after the other:
caches hot, the solver's best case) and paced (``*_paced``: one call per
1/120 s period, waiting between calls as the control loop's timer does,
:mod:`teleop_rt.measure.paced`), which is what the loop's tick pays.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from kinematics.baseline_dls import DampedLeastSquaresIK
from kinematics.description import RobotDescription
from kinematics.fk import ForwardKinematics
from kinematics.ik import IKConfig, WholeBodyIK
from kinematics.rotations import axis_angle_to_quaternion, matrix_to_quaternion, quaternion_multiply
from kinematics.smoothing import JointSmoother, SmootherConfig
from kinematics.targets import BodyTargets, Pose
from teleop_rt.measure.paced import MAX_PACED_TICKS, WHY, PacedConfig, PacedRun, thread_scheduling, time_paced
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
    paced_ticks: int = 1200  # calls per solver paced at 1/dt (10 s each at 120 Hz); 0: back-to-back only
    realtime: bool = True  # the paced runs with the loop thread's realtime settings where permitted

    def __post_init__(self) -> None:
        for name in ("ticks", "paced_ticks"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int):
                raise ValueError(f"{name} must be an int, got {value!r}")
        if self.ticks < 1:
            raise ValueError(f"ticks must be >= 1, got {self.ticks}")
        if not 0 <= self.paced_ticks <= MAX_PACED_TICKS:
            raise ValueError(f"paced_ticks must be in [0, {MAX_PACED_TICKS}], got {self.paced_ticks}")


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
    """Measure IK (with/without self-collision), the smoother and the DLS baseline on one stream, back-to-back then paced.

    ``samples``, when given, receives the raw samples of every figure and baseline (by name, in the figure's unit).
    """
    cfg = config or IKBenchConfig()
    raw: dict[str, list[float]] = samples if samples is not None else {}
    full = synthetic_targets(description, replace(cfg, ticks=max(cfg.ticks, cfg.paced_ticks)))  # same seed: same waves
    stream = full[: cfg.ticks]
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
    targets_q = [ik.solve(target).q for target in full]
    times = []
    for k, q in enumerate(targets_q[: cfg.ticks]):
        t0 = time.perf_counter_ns()
        smoother.update(q)
        t1 = time.perf_counter_ns()
        if k >= n_warm:
            times.append((t1 - t0) / 1e3)
    report.figures["smoother_update"] = Figure.of(times, "us")
    raw["smoother_update"] = times

    dls = DampedLeastSquaresIK(description, dt=cfg.dt)
    hands = [(left.as_matrix(), right.as_matrix()) for left, right in map(_hands, full)]
    times, errors = [], []
    for k, target in enumerate(stream):
        T_l, T_r = hands[k]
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
    if cfg.paced_ticks > 0:
        _add_paced(report, raw, description, cfg, full, targets_q, hands)
    if cfg.floor_s > 0:  # what the machine itself did, beside the solver's tail
        from teleop_rt.measure.floor import add_floor_to, measure_floor

        add_floor_to(report, measure_floor(cfg.floor_s))
    return report


def _add_paced(
    report: StageReport,
    raw: dict[str, list[float]],
    description: RobotDescription,
    cfg: IKBenchConfig,
    stream: list[BodyTargets],
    targets_q: list[NDArray[np.float64]],
    hands: list[tuple[NDArray[np.float64], NDArray[np.float64]]],
) -> None:
    """The same solvers on the same stream paced at 1/dt (fresh solvers), their ratios to back-to-back, the note."""
    paced = PacedConfig(ticks=cfg.paced_ticks, rate_hz=1.0 / cfg.dt, realtime=cfg.realtime)
    ik = WholeBodyIK(description, IKConfig(dt=cfg.dt, self_collision=True))
    smoother = JointSmoother(description, SmootherConfig(dt=cfg.dt))
    dls = DampedLeastSquaresIK(description, dt=cfg.dt)
    runs: dict[str, PacedRun] = {
        "ik_self_collision": time_paced(lambda k: ik.solve(stream[k]), paced),
        "smoother_update": time_paced(lambda k: smoother.update(targets_q[k]), paced),
        "dls_two_arms": time_paced(lambda k: dls.solve(*hands[k]), paced),
    }
    parts = []
    for name, run in runs.items():
        group = report.baselines if name in report.baselines else report.figures
        hot = group[name]
        group[f"{name}_paced"] = fig = Figure.of(run.times_us, "us")
        raw[f"{name}_paced"] = run.times_us
        report.ratios[f"{name}_paced/{name}"] = fig.median / hot.median
        parts.append(
            f"{name} median {fig.median:.0f} us / p99 {fig.p99:.0f} us = {fig.median / hot.median:.2f} x / "
            f"{fig.p99 / hot.p99:.2f} x back-to-back"
        )
    report.add_ratio("ik_self_collision_paced", "dls_two_arms_paced", "median")
    ik_p99 = report.figures["ik_self_collision_paced"].p99
    verdict = "holds" if ik_p99 < IK_P99_BUDGET_US else "missed"
    report.notes.append(
        f"{WHY}. Paced ({runs['ik_self_collision'].describe()} each; back-to-back ran on the calling thread, "
        f"{thread_scheduling()}): "
        + "; ".join(parts)
        + f". The IK budget (p99 < {IK_P99_BUDGET_US:g} us) paced: {ik_p99:.0f} us, {verdict}"
    )


def ik_alone_paced(description: RobotDescription, ticks: int, realtime: bool = True, seed: int = 0) -> PacedRun:
    """The whole-body IK (self-collision on, as the loop builds it) alone, paced at 120 Hz on the synthetic stream.

    ``measure loop`` runs it beside the loop, so the tick has its "IK-alone" figure from the same machine state.

    Raises:
        ValueError: ``ticks`` out of range.
    """
    paced = PacedConfig(ticks=ticks, realtime=realtime)
    cfg = IKBenchConfig(ticks=ticks, seed=seed, dt=1.0 / paced.rate_hz)
    stream = synthetic_targets(description, cfg)
    ik = WholeBodyIK(description, IKConfig(dt=cfg.dt))
    return time_paced(lambda k: ik.solve(stream[k]), paced)
