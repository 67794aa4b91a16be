"""``teleop-rt measure all --out DIR``: every benchmark stage in one run, one report.

Runs each stage through its own function (``run_ik_stage``,
``run_loop_stage``, the video bench through a real operator link,
``run_zenoh_bench``, ``measure_policy``), keeps the raw samples where the
stage hands them out, and writes into ``DIR``:

- ``report.md``: per stage, a table of every figure (median, p90, p99,
  p99.9, max, n: from the raw samples where there are some, else the
  figure's median/p99/max), the naive baseline of the same run beside it and
  the ratio, the stage's DESIGN.md budgets (holds / MISSED), its notes and
  its plots; a summary of all budgets at the top;
- ``<stage>.json``: the stable ``--json`` shape of DESIGN.md;
- ``<stage>_samples.json`` and ``<stage>_samples.csv``: the raw samples;
- ``<stage>_hist.png`` (histograms, each figure beside its baseline) and
  ``<stage>_series.png`` (the samples in time order); the loop stage's own
  PNG as ``loop.png``;
- ``summary.txt``: which budgets hold.

Conditions (``--conditions``, all by default) add variants of the stages
they concern, run in the same invocation and compared side by side in the
report's "Conditions compared" section (idle against each condition):

- ``busy``: ``ik``, ``loop`` and ``chain`` again beside ``--busy N``
  busy-spinning processes (CPU contention): ``ik_busy``, ``loop_busy``,
  ``chain_busy``;
- ``netem``: ``loop`` and ``chain`` with the operator WebSocket (and, for the
  chain, the Zenoh link to the stand-in) through the ``teleop-rt netem``
  proxy (``--delay-ms`` and the other impairment flags), and ``zenoh`` with
  its round trip measured clean and through the proxy: ``loop_netem``,
  ``zenoh_netem``, ``chain_netem``; their notes count what the operator
  experiences (stale-input holds, frame drops);
- ``policy``: ``loop`` with the bundled policy inferring a chunk at 10 Hz on
  a thread of the same process: ``loop_policy``;
- ``separate``: ``loop`` and ``chain`` with the stand-in as its own process
  behind Zenoh, stepping and rendering there instead of in the runtime's
  process: ``loop_separate``, ``chain_separate`` (the idle ``chain`` already
  runs the runtime's own layout, the stand-in and the video pipeline as its
  children; ``chain_separate`` keeps the video in the runtime's process).

A stage whose extra is missing
(torch for ``policy``, eclipse-zenoh for ``zenoh``) is skipped with a note;
a stage that fails is reported as failed and the others still run. The
command exits 0 whether or not budgets hold.

This module runs the plan (each stage's runner, the conditions' loads, the
progress line) and holds the command line; what runs and in which order is
:mod:`teleop_rt.measure.suite_plan`, the files written are
:mod:`teleop_rt.measure.suite_report`.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import os
import secrets
import sys
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from teleop_rt.measure.conditions import BusyLoad, PolicyLoad
from teleop_rt.measure.suite_plan import CONDITIONS, STAGES, StageRun, SuiteConfig, describe_conditions, plan, variant_name
from teleop_rt.measure.suite_report import summary_text, write_outputs
from teleop_rt.progress import ProgressRenderer

# -- the stages ---------------------------------------------------------------------------------


def _arr(values: Any) -> np.ndarray:
    return np.asarray(values, dtype=np.float64)


def _run_ik(cfg: SuiteConfig, out: Path, say: Callable[[str], None]) -> StageRun:
    from kinematics.description import load_description
    from teleop_rt.measure.ik_stage import IKBenchConfig, run_ik_stage

    raw: dict[str, list[float]] = {}
    config = IKBenchConfig(ticks=300 if cfg.quick else 3000, seed=cfg.seed, paced_ticks=120 if cfg.quick else 1200, realtime=cfg.realtime)
    report = run_ik_stage(load_description(), config, samples=raw)
    return StageRun("ik", report, {k: _arr(v) for k, v in raw.items()})


def _loop_run(name: str, cfg: SuiteConfig, out: Path, netem: tuple[Any, Any] | None) -> StageRun:
    from teleop_rt.measure.loop_stage import LoopBenchConfig, run_loop_stage, write_histogram

    duration = 2.0 if cfg.quick else 20.0
    backend = "zenoh" if cfg.condition == "separate" else "sim"
    result = run_loop_stage(
        LoopBenchConfig(duration_s=duration, render=not cfg.quick, realtime=cfg.realtime, seed=cfg.seed, netem=netem, backend=backend),
        progress=None,
    )  # the suite's bar shows the stage
    report = result.report
    report.stage = name
    ours, naive = result.ours, result.naive

    def us(ns: Any) -> np.ndarray:
        return _arr(ns) / 1e3

    samples = {
        "wake_error": us(ours.wake_errors_ns),
        "period_error": us(ours.schedule.period_error_ns),
        "tick_compute": us(ours.stages_ns["tick"]),
        "naive_wake_error_vs_grid": us(naive.schedule.grid_error_ns),
        "naive_period_error": us(naive.schedule.period_error_ns),
        "naive_sleep_overshoot": us(naive.sleep_overshoot_ns),
        "naive_tick_compute": us(naive.stages_ns["tick"]),
    }
    for stage in ("retarget", "ik", "smoothing", "backend_io"):
        samples[f"stage_{stage}"] = us(ours.stages_ns[stage])
    if ours.arrival_to_command_ns.size:
        samples["arrival_to_command"] = us(ours.arrival_to_command_ns)
    if naive.arrival_to_command_ns.size:
        samples["naive_arrival_to_command"] = us(naive.arrival_to_command_ns)
    if result.ik_alone is not None:  # the IK alone, paced, before the phases
        samples["ik_alone_paced"] = _arr(result.ik_alone.times_us)
    png = f"{name}.png"
    write_histogram(result, out / png)
    if netem is not None:
        up, down = netem
        report.notes.append(
            f"condition: operator link through teleop-rt netem, upstream {up.describe()}, downstream {down.describe()}; "
            "stale_input_holds counts the supervisor's holds for stale input over both phases"
        )
    return StageRun(name, report, samples, [png])


def _run_loop(cfg: SuiteConfig, out: Path, say: Callable[[str], None]) -> StageRun:
    return _loop_run(variant_name("loop", cfg.condition), cfg, out, cfg.netem if cfg.condition == "netem" else None)


def _run_chain(cfg: SuiteConfig, out: Path, say: Callable[[str], None]) -> StageRun:
    from teleop_rt.measure.chain_stage import ChainBenchConfig, run_chain_stage

    netem = cfg.netem if cfg.condition == "netem" else None
    config = ChainBenchConfig(
        duration_s=4.0 if cfg.quick else 20.0,
        # the runtime's own layout (stand-in and video pipeline as its children); netem and separate: the stand-in
        # behind the Zenoh proxy / as its own process with the video in the runtime's process
        backend="zenoh" if cfg.condition in ("separate", "netem") else "standin",
        realtime=cfg.realtime,
        seed=cfg.seed,
        netem=netem,
        zenoh_netem=netem,
    )
    result = run_chain_stage(config, progress=None)
    report = result.report
    report.stage = variant_name("chain", cfg.condition)
    return StageRun(report.stage, report, dict(result.samples))


def _run_video(cfg: SuiteConfig, out: Path, say: Callable[[str], None]) -> StageRun:
    from kinematics.description import load_description
    from teleop_rt.measure.video_bench import RESOLUTIONS, VideoBenchConfig, run_video_bench
    from teleop_rt.measure.video_stage import build_report
    from teleop_rt.operator.server import OperatorLinkConfig, OperatorLinkServer

    config = VideoBenchConfig(
        duration_s=1.5 if cfg.quick else 8.0, resolutions=RESOLUTIONS[:1] if cfg.quick else RESOLUTIONS, seed=cfg.seed
    )
    token = secrets.token_urlsafe(16)
    with OperatorLinkServer(OperatorLinkConfig(host="127.0.0.1", port=0, token=token)) as link:
        result = run_video_bench(
            load_description(), config, send_binary=link.send_binary, url=f"ws://127.0.0.1:{link.port}", token=token, progress=say
        )
    report = build_report(result)
    samples: dict[str, np.ndarray] = {}
    ours = [p for p in result.phases if p.name == "ours"]
    for p in result.phases:
        tag = f"{p.width}x{p.height}"
        prefix = "" if p.name == "ours" else "naive_"
        pairs = {"capture_to_socket": p.latency_ms}
        if p.name == "ours":
            pairs |= {
                "capture_to_link": p.handoff_ms,
                "achieved_fps": p.fps_windows,
                "cpu_per_frame": p.cpu_ms,
                "jpeg_encode": p.encode_ms,
                "reproject_in_stream": p.reproject_ms,
            }
        else:
            pairs |= {"screen_residual": p.residual_deg}
        for key, values in pairs.items():
            if len(values):
                samples[f"{prefix}{key}_{tag}"] = _arr(values)
    for tag, values in result.reproject_cost_ms.items():
        samples[f"reproject_{tag}"] = _arr(values)
    if ours:
        samples["screen_residual"] = _arr(np.concatenate([p.residual_deg for p in ours]))
        samples["head_locked_error"] = _arr(np.concatenate([p.head_locked_deg for p in ours]))
        samples["screen_residual_current_head"] = _arr(np.concatenate([p.current_head_deg for p in ours]))
        drops = sum(p.dropped for p in ours)
        sent = sum(p.sent for p in ours)
        report.notes.append(f"frame drops (newest frame wins): {drops} dropped beside {sent} sent")
    return StageRun("video", report, samples)


def _run_zenoh(cfg: SuiteConfig, out: Path, say: Callable[[str], None]) -> StageRun:
    from teleop_rt.measure.zenoh_bench import ZenohBenchConfig

    config = ZenohBenchConfig(samples=200, warmup=50, idle_s=0.3, impaired_samples=30) if cfg.quick else ZenohBenchConfig()
    name = variant_name("zenoh", cfg.condition)
    samples: dict[str, Any] = {}
    if cfg.netem is not None and cfg.condition == "netem":
        # The same driver measured clean and through the netem proxy, in this stage's report.
        from teleop_rt.measure.zenoh_stage import run_zenoh_netem, zenoh_netem_report

        up, down = cfg.netem
        report = zenoh_netem_report(run_zenoh_netem(config, up, down, seed=cfg.seed), samples)
    else:
        from teleop_rt.measure.zenoh_bench import run_zenoh_bench
        from teleop_rt.measure.zenoh_stage import zenoh_report

        report = zenoh_report(run_zenoh_bench(config), samples)
    report.stage = name
    return StageRun(name, report, {n: _arr(a) for n, a in samples.items()})


def _run_policy(cfg: SuiteConfig, out: Path, say: Callable[[str], None]) -> StageRun:
    from teleop_rt.measure.policy_stage import measure_policy

    report = measure_policy(repeats=5 if cfg.quick else 50, reference_repeats=2 if cfg.quick else 5)
    return StageRun("policy", report)  # the stage hands out its figures only


RUNNERS: dict[str, Callable[[SuiteConfig, Path, Callable[[str], None]], StageRun]] = {
    "ik": _run_ik,
    "loop": _run_loop,
    "video": _run_video,
    "zenoh": _run_zenoh,
    "policy": _run_policy,
    "chain": _run_chain,
}
EXTRAS: dict[str, tuple[str, str]] = {"policy": ("torch", "the 'policy' extra (torch)"), "zenoh": ("zenoh", "eclipse-zenoh")}
CONDITION_EXTRAS: dict[str, tuple[str, str]] = {"policy": ("torch", "the 'policy' extra (torch)")}


def missing_extra(stage: str, condition: str | None = None) -> str | None:
    """Why ``stage`` (under ``condition``) cannot run here (a module it needs is not installed), or None."""
    for table, key in ((EXTRAS, stage), (CONDITION_EXTRAS, condition)):
        if key in table:
            module, what = table[key]
            if importlib.util.find_spec(module) is None:
                return f"skipped: {what} is not installed (pip install 'teleop-rt[{key}]')"
    return None


# -- running ------------------------------------------------------------------------------------


@contextlib.contextmanager
def _condition_load(cfg: SuiteConfig, condition: str | None) -> Iterator[list[str]]:
    """The load of ``condition`` while a variant runs; yields notes for its report."""
    notes: list[str] = []
    if condition == "busy":
        with BusyLoad(cfg.busy):
            notes.append(f"condition: CPU contention, {cfg.busy} busy-spinning processes on {os.cpu_count()} CPUs")
            yield notes
    elif condition == "policy":
        load = PolicyLoad()
        with load:
            yield notes
        notes.append("condition: " + load.summary())
    else:
        if condition == "separate":
            notes.append("condition: the stand-in as its own process over Zenoh, rendering there")
        yield notes


def run_suite(cfg: SuiteConfig, progress: TextIO | None = sys.stderr) -> list[StageRun]:
    """Run the selected stages and their condition variants in order (skipping those whose extra is missing) and write the report."""
    out = cfg.out_dir
    out.mkdir(parents=True, exist_ok=True)
    todo = plan(cfg)
    bar = ProgressRenderer("measure all", unit="stage", stream=progress, quiet=progress is None)
    runs: list[StageRun] = []
    conditions = describe_conditions(cfg)
    try:
        for i, (stage, condition) in enumerate(todo):
            name = variant_name(stage, condition)
            bar(i, len(todo), stage=name, condition=condition or "idle")
            reason = missing_extra(stage, condition)
            if reason is not None:
                bar.note(f"{name}: {reason}")
                runs.append(StageRun(name, skipped=reason))
                continue
            t0 = time.monotonic()
            try:

                def say(text: str, name: str = name) -> None:
                    bar.note(f"{name}: {text}")

                with _condition_load(cfg, condition) as notes:
                    run = RUNNERS[stage](replace(cfg, condition=condition), out, say)
                run.name = name
                if run.report is not None:
                    run.report.stage = name
                    run.report.notes += notes
            except Exception as exc:  # noqa: BLE001 - one broken stage must not lose the others' figures
                bar.note(f"{name}: FAILED: {exc!r}")
                run = StageRun(name, failed=f"{type(exc).__name__}: {exc}")
                (out / f"{name}_error.txt").write_text(traceback.format_exc())
            run.seconds = time.monotonic() - t0
            runs.append(run)
        bar(len(todo), len(todo), stage="writing the report")
    finally:
        bar.close()
    write_outputs(runs, out, conditions)
    return runs


# -- CLI ----------------------------------------------------------------------------------------


def _stage_list(text: str) -> tuple[str, ...]:
    names = tuple(s.strip() for s in text.split(",") if s.strip())
    bad = [s for s in names if s not in STAGES]
    if not names or bad:
        raise argparse.ArgumentTypeError(f"stages are a comma-separated subset of {','.join(STAGES)}; got {text!r}")
    return names


def _busy(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of processes, got {text!r}") from None
    if not 0 <= value <= 256:
        raise argparse.ArgumentTypeError(f"expected 0..256 busy processes, got {value}")
    return value


def _condition_list(text: str) -> tuple[str, ...]:
    if text.strip().lower() == "none":
        return ()
    names = tuple(s.strip() for s in text.split(",") if s.strip())
    bad = [s for s in names if s not in CONDITIONS]
    if not names or bad:
        raise argparse.ArgumentTypeError(f"conditions are 'none' or a comma-separated subset of {','.join(CONDITIONS)}; got {text!r}")
    return names


def _cmd_measure_all(args: argparse.Namespace) -> int:
    from teleop_rt.measure.netem import NetemError, impairments_from_args

    netem = None
    if "netem" in args.conditions:
        try:
            netem = impairments_from_args(args)
        except NetemError as exc:
            print(f"teleop-rt: error: {exc}", file=sys.stderr)
            return 2
    cfg = SuiteConfig(
        out_dir=args.out,
        stages=args.stages,
        quick=args.quick,
        seed=args.seed,
        busy=args.busy,
        netem=netem,
        realtime=args.realtime,
        conditions=args.conditions,
    )
    runs = run_suite(cfg, None if args.quiet else sys.stderr)
    text = summary_text(runs, describe_conditions(cfg))
    print(text, end="")
    print(f"wrote {args.out / 'report.md'}, {args.out / 'summary.txt'} and the stages' JSON, samples and PNGs")
    return 0


def register(measure_stages: Any) -> argparse.ArgumentParser:
    """Add ``all`` to the ``measure`` stage sub-parsers."""
    from teleop_rt.measure.netem import add_impairment_flags

    p = measure_stages.add_parser(
        "all", help="every stage in one run: report.md, per-stage JSON, raw samples, PNGs and a budget summary in --out"
    )
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--stages", type=_stage_list, default=STAGES, help=f"comma-separated subset (default {','.join(STAGES)})")
    p.add_argument(
        "--conditions",
        type=_condition_list,
        default=CONDITIONS,
        help=f"variants to run beside the idle stages: 'none' or a subset of {','.join(CONDITIONS)} (default all)",
    )
    p.add_argument("--quick", action="store_true", help="each stage briefly (a smoke run; figures are noisy)")
    p.add_argument("--seed", type=int, default=0, help="seed of the synthetic streams")
    p.add_argument(
        "--busy",
        type=_busy,
        default=max(1, os.cpu_count() or 1),
        help="busy-spinning processes of the busy condition (default: one per CPU)",
    )
    p.add_argument(
        "--realtime",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="SCHED_FIFO and locked memory for the loop where permitted (default on)",
    )
    add_impairment_flags(p)  # the netem condition's impairments
    p.set_defaults(func=_cmd_measure_all, delay_ms=40.0, jitter_ms=10.0, loss=0.01)
    return p


__all__ = ["missing_extra", "register", "run_suite"]
