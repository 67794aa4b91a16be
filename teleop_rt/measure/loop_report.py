"""The report of ``measure loop``: its figures beside the naive loop's, the budgets (DESIGN.md), the notes."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from kinematics.support.samples import percentile
from teleop_rt.measure.floor import MachineFloor, add_floor_to
from teleop_rt.measure.loop_phases import RATE_HZ, PhaseResult
from teleop_rt.measure.report import Budget, Figure, StageReport

if TYPE_CHECKING:
    from kinematics.description import RobotDescription
    from teleop_rt.measure.loop_stage import LoopBenchConfig
    from teleop_rt.measure.paced import PacedRun

WAKE_P99_BUDGET_US = 250.0  # DESIGN.md: loop wake-up error p99 < 0.25 ms
TICK_P99_BUDGET_US = 1000.0  # DESIGN.md: one tick's compute (retarget + IK + smoothing + backend I/O) p99 < 1 ms
OVERRUN_BUDGET_PERCENT = 0.1  # DESIGN.md: < 0.1 % overruns
# DESIGN.md: "no drift over 10 min". Read here as: over the whole run the schedule
# moves by less than the wake-up budget (with absolute deadlines it moves by
# the difference of two wake-up errors; a skipped period moves it by T).
DRIFT_BUDGET_US = WAKE_P99_BUDGET_US
ARRIVAL_EXTRA_BUDGET_US = 1000.0  # DESIGN.md: operator sample arrival -> command on the wire p99 < one tick + 1 ms
STAGE_NAMES = ("retarget", "ik", "smoothing", "backend_io", "tick")  # teleop_rt.loop.STAGES, in print order
# Issue 13's goals against the machine's own floor, beside the absolute budgets:
WAKE_FLOOR_GOAL = 1.5  # the loop's wake-up error p99 within 1.5 x the bare SCHED_FIFO sleep loop's
WAKE_FLOOR_KEY = "wake_error.p99_vs_floor"  # budget: limit 1.5 x the bare loop's p99
TICK_FLOOR_KEY = "tick_compute.p99_vs_ik_alone_plus_floor"  # budget: limit IK-alone paced p99 + floor_steal_1ms p99


def wake_floor_goal(wake_p99_us: float, bare_p99_us: float) -> Budget:
    """Issue 13's wake-up goal: the loop's wake-up p99 within :data:`WAKE_FLOOR_GOAL` x the bare sleep loop's."""
    return Budget(limit=WAKE_FLOOR_GOAL * bare_p99_us, value=wake_p99_us)


def tick_floor_goal(tick_p99_us: float, ik_alone_p99_us: float, steal_p99_us: float) -> Budget:
    """Issue 13's tick goal: the tick's p99 within the IK alone (paced) p99 plus what the host took from a 1 ms compute."""
    return Budget(limit=ik_alone_p99_us + steal_p99_us, value=tick_p99_us)


def add_floor(report: StageReport, floor: MachineFloor) -> None:
    """Put the machine floor beside the loop's figures, with the wake-up ratio to it and the wake-up goal."""
    add_floor_to(report, floor)
    f, b = report.figures, report.baselines
    if "wake_error" in f and b["floor_sleep_wake_error"].p99 > 0:
        ratio = report.add_ratio("wake_error", "floor_sleep_wake_error", "p99")
        goal = report.budgets[WAKE_FLOOR_KEY] = wake_floor_goal(f["wake_error"].p99, b["floor_sleep_wake_error"].p99)
        report.notes.append(
            f"wake-up error p99 / the bare sleep loop's: {ratio:.2f} (goal < {WAKE_FLOOR_GOAL:g}: {'holds' if goal.holds else 'missed'})"
        )


def add_ik_alone(report: StageReport, ik_alone: PacedRun) -> None:
    """The whole-body IK alone paced at 120 Hz (a baseline), the loop's IK stage against it, and the tick goal.

    The goal (issue 13): the tick's p99 within the IK-alone time plus the machine's floor. The IK-alone time is
    the paced figure (what a solve costs when it starts after the thread idled a period, caches cold), not the
    back-to-back one, which no paced loop reaches. The floor added to it is ``floor_steal_1ms``'s p99: what the
    host took from a 1 ms compute (the tick budget's length) started at a moment the spin probe ran, in its worst
    1 % (a gap's length alone, ``floor_spin_gap``, says nothing of how often one falls in a tick; the bare sleep
    loop's wake-up error is what the wake-up goal is checked against). Needs :func:`add_floor` first; without a floor the tick goal is left out, with a note.
    """
    f, b = report.figures, report.baselines
    alone = b["ik_alone_paced"] = Figure.of(ik_alone.times_us, "us")
    text = (
        f"IK alone paced at {RATE_HZ:g} Hz ({ik_alone.describe()}, before the phases): median {alone.median:.0f} / p99 {alone.p99:.0f} us"
    )
    if "stage_ik" in f:
        ratio = report.add_ratio("stage_ik", "ik_alone_paced", "median")
        text += f"; the loop's IK stage median {f['stage_ik'].median:.0f} us = {ratio:.2f} x it"
    report.notes.append(text)
    steal = b.get("floor_steal_1ms")
    if steal is None or "tick_compute" not in f:
        report.notes.append("tick goal (p99 within IK-alone paced + the floor) not checked: no machine floor in this run")
        return
    goal = report.budgets[TICK_FLOOR_KEY] = tick_floor_goal(f["tick_compute"].p99, alone.p99, steal.p99)
    allowance, tick = goal.limit, goal.value
    ratio = tick / allowance
    report.ratios["tick_compute/ik_alone_paced+floor_steal_1ms"] = ratio
    absolute = "holds" if tick < TICK_P99_BUDGET_US else "missed"
    report.notes.append(
        f"tick compute p99 {tick:.0f} us / (IK alone paced p99 {alone.p99:.0f} us + what the host took from a 1 ms compute, p99 {steal.p99:.0f} us "
        f"= {allowance:.0f} us): {ratio:.2f} (goal < 1: {'holds' if goal.holds else 'missed'}); "
        f"absolute budget p99 < {TICK_P99_BUDGET_US:g} us: {absolute}"
    )


def add_peak_speeds(
    report: StageReport, description: RobotDescription, ours: NDArray[np.float64] | None, naive: NDArray[np.float64] | None
) -> None:
    """The highest joint speed measured at the robot, as a multiple of that joint's limit (budget: <= 1)."""
    if ours is None:
        return
    ratio = ours / description.velocity
    report.figures["peak_joint_speed"] = Figure.of([float(ratio.max())], "x limit")
    report.add_budget("peak_joint_speed", "max", 1.0)
    worst = int(np.argmax(ratio))
    text = (
        f"peak joint speed measured at the robot: {description.joint_names[worst]} {ours[worst]:.3f} rad/s = {ratio[worst]:.3f} x its limit"
    )
    if naive is not None:
        n_ratio = naive / description.velocity
        report.baselines["naive_peak_joint_speed"] = Figure.of([float(n_ratio.max())], "x limit")
        text += f"; naive loop: {description.joint_names[int(np.argmax(n_ratio))]} {n_ratio.max():.3f} x"
    report.notes.append(text)


def us(samples_ns: NDArray[Any]) -> NDArray[np.float64]:
    """ns -> us, as float."""
    return np.asarray(samples_ns, dtype=np.float64) / 1e3


def build_report(ours: PhaseResult, naive: PhaseResult, cfg: LoopBenchConfig, counts: dict[str, object], scheduling: str) -> StageReport:
    """The figures of ours, the naive loop's beside them as baselines, their ratios, DESIGN.md's budgets and the notes.

    Raises:
        ValueError: ``ours`` has no wake-up errors or ``naive`` no sleep overshoots (phases swapped).
    """
    period_us = 1e6 / RATE_HZ
    report = StageReport(stage="loop")
    f, b = report.figures, report.baselines
    if ours.wake_errors_ns is None or naive.sleep_overshoot_ns is None:
        raise ValueError("build_report needs ours' wake-up errors (LoopTimer) and the naive loop's sleep overshoots")
    overrun_percent = 100.0 * ours.overruns / max(1, ours.timer_ticks)

    f["wake_error"] = Figure.of(us(ours.wake_errors_ns), "us")
    f["period_error"] = Figure.of(us(ours.schedule.period_error_ns), "us")
    f["tick_compute"] = Figure.of(us(ours.stages_ns["tick"]), "us")
    for stage in ("retarget", "ik", "smoothing", "backend_io"):
        f[f"stage_{stage}"] = Figure.of(us(ours.stages_ns[stage]), "us")
    if ours.arrival_to_command_ns.size:
        f["arrival_to_command"] = Figure.of(us(ours.arrival_to_command_ns), "us")
    f["overrun_percent"] = Figure.of([overrun_percent], "%")
    f["drift"] = Figure.of([abs(ours.phase_drift_ns) / 1e3], "us")
    f["achieved_rate"] = Figure.of([ours.achieved_rate_hz], "Hz")
    if cfg.netem is not None:  # what the operator experiences on a degraded link
        holds = counts.get("holds")
        f["stale_input_holds"] = Figure.of([float(holds) if isinstance(holds, (int, float)) else 0.0], "count")

    b["naive_wake_error_vs_grid"] = Figure.of(us(naive.schedule.grid_error_ns), "us")
    b["naive_period_error"] = Figure.of(us(naive.schedule.period_error_ns), "us")
    b["naive_sleep_overshoot"] = Figure.of(us(naive.sleep_overshoot_ns), "us")
    b["naive_tick_compute"] = Figure.of(us(naive.stages_ns["tick"]), "us")
    if naive.arrival_to_command_ns.size:
        b["naive_arrival_to_command"] = Figure.of(us(naive.arrival_to_command_ns), "us")
    b["naive_drift"] = Figure.of([abs(naive.schedule.drift_ns) / 1e3], "us")
    b["naive_achieved_rate"] = Figure.of([naive.achieved_rate_hz], "Hz")

    for figure, baseline, stat in (
        ("wake_error", "naive_wake_error_vs_grid", "p99"),
        ("wake_error", "naive_sleep_overshoot", "p99"),
        ("period_error", "naive_period_error", "p99"),
        ("drift", "naive_drift", "max"),
        ("tick_compute", "naive_tick_compute", "median"),
        ("arrival_to_command", "naive_arrival_to_command", "p99"),
    ):
        if figure in f and baseline in b:
            if b[baseline].stat(stat) > 0:
                report.add_ratio(figure, baseline, stat)
            else:
                report.notes.append(f"ratio {figure}/{baseline} left out: the baseline's {stat} is 0")

    report.add_budget("wake_error", "p99", WAKE_P99_BUDGET_US)
    report.add_budget("tick_compute", "p99", TICK_P99_BUDGET_US)
    report.add_budget("overrun_percent", "max", OVERRUN_BUDGET_PERCENT)
    report.add_budget("drift", "max", DRIFT_BUDGET_US)
    if "arrival_to_command" in f:
        report.add_budget("arrival_to_command", "p99", period_us + ARRIVAL_EXTRA_BUDGET_US)

    n = report.notes
    where = "in this process (the in-process stand-in)" if cfg.backend == "sim" else "in the stand-in's own process, over Zenoh"
    n.append(
        f"phases: ours (LoopTimer) then naive (tick + time.sleep(1/{RATE_HZ:g})), {cfg.duration_s:g} s each, one after the other on "
        f"one thread, same runtime, operator (v1, {cfg.operator_rate_hz:g} Hz) and rendering "
        f"({'head camera 30 fps' if cfg.render else 'off'}) "
        f"{where}; "
        f"loop thread scheduling: {scheduling}{'' if cfg.realtime else ' (--no-realtime)'}"
    )
    p999 = {"wake_error": ours.wake_errors_ns, "period_error": ours.schedule.period_error_ns, "tick_compute": ours.stages_ns["tick"]}
    p999 |= {"naive_sleep_overshoot": naive.sleep_overshoot_ns, "naive_period_error": naive.schedule.period_error_ns}
    p999 |= {"naive_wake_error_vs_grid": naive.schedule.grid_error_ns, "naive_tick_compute": naive.stages_ns["tick"]}
    n.append("p99.9 [us]: " + ", ".join(f"{k} {percentile(v, 99.9) / 1e3:.1f}" for k, v in p999.items()))
    n.append(
        f"ours: {ours.starts_ns.size} ticks, {ours.achieved_rate_hz:.3f} Hz, overruns {ours.overruns} of {ours.timer_ticks} "
        f"({overrun_percent:.3f} %), periods skipped {ours.skipped}, drift {ours.phase_drift_ns / 1e3:+.1f} us over "
        f"{(ours.starts_ns[-1] - ours.starts_ns[0]) / 1e9:.1f} s (raw, skipped periods included: {ours.schedule.drift_ns / 1e3:+.1f} us)"
    )
    naive_span_s = (naive.starts_ns[-1] - naive.starts_ns[0]) / 1e9
    n.append(
        f"naive: {naive.starts_ns.size} ticks, {naive.achieved_rate_hz:.3f} Hz, drift {naive.schedule.drift_ns / 1e3:+.1f} us over "
        f"{naive_span_s:.1f} s ({naive.schedule.drift_ns / 1e3 / max(naive_span_s, 1e-9):+.0f} us/s: it never catches up)"
    )
    medians = [f"{s} {np.median(us(ours.stages_ns[s])):.1f} / {np.median(us(naive.stages_ns[s])):.1f}" for s in STAGE_NAMES]
    n.append("stage medians [us], ours / naive: " + ", ".join(medians))
    n.append("run: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    if not counts.get("engagements"):
        n.append("WARNING: the loop never engaged: IK did not run, tick_compute is not the real cost")
    n.append(
        "drift budget read as |drift| < the wake-up budget over the run; the 10-minute check is --duration 600"
        if cfg.duration_s < 600
        else f"drift over {cfg.duration_s / 60:.0f} min: |drift| < the wake-up budget"
    )
    return report
