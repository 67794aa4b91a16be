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
  process: ``loop_separate``, ``chain_separate``.

A stage whose extra is missing
(torch for ``policy``, eclipse-zenoh for ``zenoh``) is skipped with a note;
a stage that fails is reported as failed and the others still run. The
command exits 0 whether or not budgets hold.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import importlib.util
import json
import math
import os
import secrets
import sys
import time
import traceback
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from teleop_rt.measure.conditions import BusyLoad, PolicyLoad
from teleop_rt.measure.report import Figure, StageReport, machine_info
from teleop_rt.progress import ProgressRenderer

STAGES = ("ik", "loop", "video", "zenoh", "policy", "chain")
CONDITIONS = ("busy", "netem", "policy", "separate")
#: condition -> the stages it adds a variant of (``<stage>_<condition>``)
CONDITION_STAGES: dict[str, tuple[str, ...]] = {
    "busy": ("ik", "loop", "chain"),
    "netem": ("loop", "zenoh", "chain"),
    "policy": ("loop",),
    "separate": ("loop", "chain"),
}
STAT_COLUMNS = ("median", "p90", "p99", "p99.9", "max")

# The DESIGN.md budget table, row by row, and the stage + budget key that checks it.
DESIGN_BUDGETS: tuple[tuple[str, str, str], ...] = (
    ("whole-body IK solve (20 DoF, self-collision on): p99 < 0.3 ms", "ik", "ik_self_collision.p99"),
    ("one tick's compute (retarget + IK + smoothing + backend I/O): p99 < 1 ms", "loop", "tick_compute.p99"),
    ("loop wake-up error: p99 < 0.25 ms", "loop", "wake_error.p99"),
    ("loop: no drift", "loop", "drift.max"),
    ("loop: < 0.1 % overruns", "loop", "overrun_percent.max"),
    ("operator sample arrival -> command on the wire: p99 < one tick + 1 ms", "loop", "arrival_to_command.p99"),
    ("camera capture -> encoded frame on the socket, 640x480: p99 < 12 ms", "video", "capture_to_socket_640x480.p99"),
    ("screen compensation residual, neck lagging 300 ms: < 0.5 deg RMS", "video", "screen_residual.rms"),
    ("policy: one action chunk (Tp=32, 10 Euler steps) on CPU: < 10 ms", "policy", "chunk_tp32_steps10.p99"),
    ("Zenoh command -> state round trip on loopback: p99 < 1 ms", "zenoh", "command->state round trip (tick: 5 groups -> JointState ack).p99"),
)


# -- statistics ---------------------------------------------------------------------------------


def percentile(samples: Iterable[float] | np.ndarray, q: float) -> float:
    """The ``q``-th percentile with linear interpolation (as :class:`Figure`'s p99).

    Raises:
        ValueError: no samples, or ``q`` outside [0, 100].
    """
    arr = np.asarray(list(samples) if not isinstance(samples, np.ndarray) else samples, dtype=np.float64)
    if arr.size == 0:
        raise ValueError("no samples")
    if not 0.0 <= q <= 100.0:
        raise ValueError(f"percentile must be in [0, 100], got {q}")
    return float(np.percentile(arr, q))


def summarize(samples: Iterable[float] | np.ndarray) -> dict[str, float]:
    """median, p90, p99, p99.9, max and n of raw samples."""
    arr = np.asarray(list(samples) if not isinstance(samples, np.ndarray) else samples, dtype=np.float64)
    if arr.size == 0:
        raise ValueError("no samples")
    return {
        "median": float(np.median(arr)),
        "p90": percentile(arr, 90),
        "p99": percentile(arr, 99),
        "p99.9": percentile(arr, 99.9),
        "max": float(arr.max()),
        "n": float(arr.size),
    }


def _stats_of(figure: Figure, samples: np.ndarray | None) -> dict[str, float | None]:
    if samples is not None and samples.size == figure.n and samples.size > 0:
        return dict(summarize(samples))
    return {"median": figure.median, "p90": None, "p99": figure.p99, "p99.9": None, "max": figure.max, "n": float(figure.n)}


# -- one stage's outcome ------------------------------------------------------------------------


@dataclass
class StageRun:
    """What one stage gave: its report, the raw samples by figure name, its plots, or why it did not run."""

    name: str
    report: StageReport | None = None
    samples: dict[str, np.ndarray] = field(default_factory=dict)
    pngs: list[str] = field(default_factory=list)  # file names inside the output folder
    skipped: str | None = None  # the reason, for a stage that did not run
    failed: str | None = None  # the error, for a stage that broke
    seconds: float = 0.0


@dataclass(frozen=True)
class SuiteConfig:
    """What ``measure all`` runs."""

    out_dir: Path
    stages: tuple[str, ...] = STAGES
    quick: bool = False
    seed: int = 0
    busy: int = 2  # busy-spinning processes of the "busy" condition (CPU contention)
    netem: tuple[Any, Any] | None = None  # (upstream, downstream) LinkImpairment of the "netem" condition
    realtime: bool = True
    conditions: tuple[str, ...] = CONDITIONS  # variants to add beside the idle stages
    condition: str | None = None  # the variant a runner is running now (set by run_suite)

    def __post_init__(self) -> None:
        bad = [c for c in self.conditions if c not in CONDITIONS]
        if bad:
            raise ValueError(f"unknown condition(s) {', '.join(bad)}; available: {', '.join(CONDITIONS)}")
        if "netem" in self.conditions and self.netem is None:
            raise ValueError("the netem condition needs impairments (netem=(upstream, downstream))")


def _baseline_of(report: StageReport, figure: str) -> tuple[str, float] | None:
    """The baseline a ratio pairs with ``figure`` and the ratio (the first one recorded)."""
    for key, ratio in report.ratios.items():
        num, _, den = key.partition("/")
        if num == figure and den in report.baselines:
            return den, ratio
    return None


# -- the stages ---------------------------------------------------------------------------------


def _arr(values: Any) -> np.ndarray:
    return np.asarray(values, dtype=np.float64)


def _run_ik(cfg: SuiteConfig, out: Path, say: Callable[[str], None]) -> StageRun:
    from kinematics.description import load_description
    from teleop_rt.measure.ik_stage import IKBenchConfig, run_ik_stage

    raw: dict[str, list[float]] = {}
    report = run_ik_stage(load_description(), IKBenchConfig(ticks=300 if cfg.quick else 3000, seed=cfg.seed), samples=raw)
    return StageRun("ik", report, {k: _arr(v) for k, v in raw.items()})


def variant_name(stage: str, condition: str | None) -> str:
    """The report's name of ``stage`` under ``condition`` (``loop_busy``; the idle run keeps the stage's name)."""
    return stage if condition is None else f"{stage}_{condition}"


def _loop_run(name: str, cfg: SuiteConfig, out: Path, netem: tuple[Any, Any] | None) -> StageRun:
    from teleop_rt.measure.loop_stage import LoopBenchConfig, run_loop_stage, write_histogram

    duration = 2.0 if cfg.quick else 20.0
    backend = "zenoh" if cfg.condition == "separate" else "sim"
    result = run_loop_stage(LoopBenchConfig(duration_s=duration, render=not cfg.quick, realtime=cfg.realtime, seed=cfg.seed, netem=netem, backend=backend), progress=None)  # the suite's bar shows the stage
    report = result.report
    report.stage = name
    ours, naive = result.ours, result.naive
    us = lambda a: _arr(a) / 1e3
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
        backend="zenoh" if cfg.condition in ("separate", "netem") else "sim",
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
    from teleop_rt.operator.server import OperatorLinkConfig, OperatorLinkServer
    from video.bench import RESOLUTIONS, VideoBenchConfig, run_video_bench
    from video.cli import build_report

    config = VideoBenchConfig(
        duration_s=1.5 if cfg.quick else 8.0, resolutions=RESOLUTIONS[:1] if cfg.quick else RESOLUTIONS, seed=cfg.seed
    )
    token = secrets.token_urlsafe(16)
    with OperatorLinkServer(OperatorLinkConfig(host="127.0.0.1", port=0, token=token)) as link:
        result = run_video_bench(load_description(), config, send_binary=link.send_binary, url=f"ws://127.0.0.1:{link.port}", token=token, progress=say)
    report = build_report(result)
    samples: dict[str, np.ndarray] = {}
    ours = [p for p in result.phases if p.name == "ours"]
    for p in result.phases:
        tag = f"{p.width}x{p.height}"
        prefix = "" if p.name == "ours" else "naive_"
        pairs = {"capture_to_socket": p.latency_ms}
        if p.name == "ours":
            pairs |= {"capture_to_link": p.handoff_ms, "achieved_fps": p.fps_windows, "cpu_per_frame": p.cpu_ms, "jpeg_encode": p.encode_ms, "reproject_in_stream": p.reproject_ms}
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
    from drivers.measure import ZenohBenchConfig

    config = ZenohBenchConfig(samples=200, warmup=50, idle_s=0.3, impaired_samples=30) if cfg.quick else ZenohBenchConfig()
    name = variant_name("zenoh", cfg.condition)
    samples: dict[str, Any] = {}
    if cfg.netem is not None and cfg.condition == "netem":
        # The same driver measured clean and through the netem proxy, in this stage's report.
        from teleop_rt.measure.zenoh_netem import run_zenoh_netem, zenoh_netem_report

        up, down = cfg.netem
        report = zenoh_netem_report(run_zenoh_netem(config, up, down, seed=cfg.seed), samples)
    else:
        from drivers.cli import zenoh_report
        from drivers.measure import run_zenoh_bench

        report = zenoh_report(run_zenoh_bench(config), samples)
    report.stage = name
    return StageRun(name, report, {n: _arr(a) for n, a in samples.items()})


def _run_policy(cfg: SuiteConfig, out: Path, say: Callable[[str], None]) -> StageRun:
    from policy.flow.cli import measure_policy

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


# -- writing ------------------------------------------------------------------------------------


def _fmt(v: float | None) -> str:
    if v is None:
        return "-"
    if not math.isfinite(v):
        return str(v)
    return f"{v:.4g}"


def write_samples(run: StageRun, out: Path) -> list[str]:
    """``<stage>_samples.json`` (series -> unit, values) and ``<stage>_samples.csv`` (series, index, value, unit)."""
    if not run.samples or run.report is None:
        return []
    units = {k: f.unit for k, f in {**run.report.figures, **run.report.baselines}.items()}
    data = {k: {"unit": units.get(k, ""), "values": [float(x) for x in v]} for k, v in run.samples.items()}
    (out / f"{run.name}_samples.json").write_text(json.dumps(data) + "\n")
    with (out / f"{run.name}_samples.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["series", "index", "value", "unit"])
        for k, v in run.samples.items():
            for i, x in enumerate(v):
                w.writerow([k, i, repr(float(x)), units.get(k, "")])
    return [f"{run.name}_samples.json", f"{run.name}_samples.csv"]


def _plotted(run: StageRun, limit: int = 8) -> list[tuple[str, str | None]]:
    """(figure, its baseline or None) pairs with raw samples, pairs with a baseline first."""
    assert run.report is not None
    with_samples = [k for k in run.report.figures if k in run.samples and run.samples[k].size > 1]
    paired = [(k, b[0]) for k in with_samples if (b := _baseline_of(run.report, k)) and b[0] in run.samples]
    alone = [(k, None) for k in with_samples if k not in {p for p, _ in paired}]
    seen = {b for _, b in paired}
    alone += [(k, None) for k in run.report.baselines if k in run.samples and k not in seen and run.samples[k].size > 1]
    return (paired + alone)[:limit]


def write_plots(run: StageRun, out: Path) -> list[str]:
    """``<stage>_hist.png`` (each figure beside its baseline) and ``<stage>_series.png`` (samples in time order)."""
    if run.report is None or not run.samples:
        return []
    pairs = _plotted(run)
    if not pairs:
        return []
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    cols = min(4, len(pairs))
    rows = math.ceil(len(pairs) / cols)
    for kind in ("hist", "series"):
        fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.4 * rows), squeeze=False)
        for ax in axes.flat[len(pairs) :]:
            ax.axis("off")
        for ax, (name, base) in zip(axes.flat, pairs):
            unit = run.report.figures[name].unit if name in run.report.figures else run.report.baselines[name].unit
            series = [(name, run.samples[name], "tab:blue")] + ([(base, run.samples[base], "tab:orange")] if base else [])
            if kind == "hist":
                lo = min(float(np.min(s)) for _, s, _ in series)
                hi = max(float(np.max(s)) for _, s, _ in series)
                bins = np.linspace(lo, hi if hi > lo else lo + 1, 60)
                for label, s, color in series:
                    ax.hist(s, bins=bins, histtype="step", linewidth=1.4, color=color, label=f"{label[:40]} (p99 {np.percentile(s, 99):.3g})")
                ax.set_yscale("log")
                ax.set_xlabel(unit)
                ax.set_ylabel("samples")
            else:
                for label, s, color in series:
                    ax.plot(np.arange(s.size), s, linewidth=0.8, color=color, label=label[:40])
                ax.set_xlabel("sample (time order)")
                ax.set_ylabel(unit)
            ax.set_title(name[:48], fontsize=9)
            ax.legend(fontsize=7)
        fig.suptitle(f"teleop-rt measure {run.name}: {'histograms' if kind == 'hist' else 'samples over time'} (ours blue, baseline orange)")
        fig.tight_layout()
        name = f"{run.name}_{kind}.png"
        fig.savefig(out / name, dpi=90)
        plt.close(fig)
        written.append(name)
    return written


def budget_rows(runs: Sequence[StageRun]) -> list[tuple[str, str, str]]:
    """(DESIGN.md budget, verdict, measured) for every budget row, in DESIGN.md's order, then any other budget a stage checked."""
    by_stage = {r.name: r for r in runs}
    rows = []
    covered: set[tuple[str, str]] = set()
    for text, stage, key in DESIGN_BUDGETS:
        run = by_stage.get(stage)
        if run is None:
            rows.append((text, "not measured", f"stage {stage} not selected"))
        elif run.report is None:
            rows.append((text, "not measured", run.skipped or f"failed: {run.failed}"))
        elif key not in run.report.budgets:
            rows.append((text, "not measured", f"{stage} did not check {key}"))
        else:
            b = run.report.budgets[key]
            rows.append((text, "holds" if b.holds else "MISSED", f"{b.value:.4g} (limit {b.limit:g})"))
            covered.add((stage, key))
    for run in runs:
        if run.report is None:
            continue
        for key, b in run.report.budgets.items():
            if (run.name, key) not in covered:
                rows.append((f"{run.name}: {key} < {b.limit:g}", "holds" if b.holds else "MISSED", f"{b.value:.4g}"))
    return rows


def summary_text(runs: Sequence[StageRun], conditions: str = "") -> str:
    """``summary.txt``: one line per budget, then the stages that did not run."""
    rows = budget_rows(runs)
    held = sum(v == "holds" for _, v, _ in rows)
    missed = sum(v == "MISSED" for _, v, _ in rows)
    lines = [f"teleop-rt measure all: {held} budgets hold, {missed} missed, {len(rows) - held - missed} not measured" + (f" ({conditions})" if conditions else "")]
    lines += [f"  {verdict:>12}  {text}: {value}" for text, verdict, value in rows]
    for run in runs:
        if run.skipped or run.failed:
            lines.append(f"  stage {run.name}: {run.skipped or 'FAILED: ' + str(run.failed)}")
    return "\n".join(lines) + "\n"


def render_report(runs: Sequence[StageRun], conditions: str = "", machine: Mapping[str, object] | None = None) -> str:
    """``report.md``: summary of budgets, then a section per stage."""
    m = dict(machine if machine is not None else machine_info())
    md = ["# teleop-rt measure all", ""]
    md.append(f"Machine: {m.get('cpu_model')}, {m.get('cpus')} CPUs, {m.get('platform')}, Python {m.get('python')}.")
    md.append(f"Conditions: {conditions or 'idle machine'}.")
    md += ["", "## Budgets (DESIGN.md)", "", "| budget | verdict | measured |", "|---|---|---|"]
    md += [f"| {t} | {v} | {x} |" for t, v, x in budget_rows(runs)]
    md += _comparison_markdown(runs)
    for run in runs:
        md += ["", f"## Stage `{run.name}`", ""]
        if run.report is None:
            md.append(f"Not run: {run.skipped or 'FAILED: ' + str(run.failed)}")
            continue
        r = run.report
        md.append(f"{run.seconds:.1f} s. Statistics from the raw samples where the stage hands them out; `-`: the stage gives only median, p99 and max.")
        md += ["", "### Figures", ""]
        head = "| figure | unit | " + " | ".join(STAT_COLUMNS) + " | n | baseline | baseline median | baseline p99 | ratio |"
        md += [head, "|" + "---|" * (len(STAT_COLUMNS) + 7)]
        for name, fig in r.figures.items():
            st = _stats_of(fig, run.samples.get(name))
            pair = _baseline_of(r, name)
            if pair:
                base, ratio = pair
                bf = r.baselines[base]
                tail = f"{base} | {_fmt(bf.median)} | {_fmt(bf.p99)} | {ratio:.3g}"
            else:
                tail = "- | - | - | -"
            md.append(f"| {name} | {fig.unit} | " + " | ".join(_fmt(st[c]) for c in STAT_COLUMNS) + f" | {int(fig.n)} | {tail} |")
        md += ["", "### Baselines (naive, same run)", ""]
        md += ["| baseline | unit | " + " | ".join(STAT_COLUMNS) + " | n |", "|" + "---|" * (len(STAT_COLUMNS) + 3)]
        for name, fig in r.baselines.items():
            st = _stats_of(fig, run.samples.get(name))
            md.append(f"| {name} | {fig.unit} | " + " | ".join(_fmt(st[c]) for c in STAT_COLUMNS) + f" | {int(fig.n)} |")
        md += ["", "### Ratios", "", "| figure / baseline | ratio |", "|---|---|"]
        md += [f"| {k} | {v:.3g} |" for k, v in r.ratios.items()] or ["| (none) | |"]
        md += ["", "### Budgets", "", "| budget | limit | measured | verdict |", "|---|---|---|---|"]
        md += [f"| {k} | {b.limit:g} | {b.value:.4g} | {'holds' if b.holds else 'MISSED'} |" for k, b in r.budgets.items()] or ["| (none for this stage) | | | |"]
        md += ["", "### Notes", ""]
        md += [f"- {n}" for n in r.notes] or ["- (none)"]
        if run.pngs:
            md += ["", "### Plots", ""]
            md += [f"![{p}]({p})" for p in run.pngs]
        files = [f"{run.name}.json"] + ([f"{run.name}_samples.json", f"{run.name}_samples.csv"] if run.samples else [])
        md += ["", "Raw data: " + ", ".join(f"[{f}]({f})" for f in files)]
    return "\n".join(md) + "\n"


def write_outputs(runs: Sequence[StageRun], out: Path, conditions: str = "") -> None:
    """Every file of the report (the runs' JSON, samples and plots, report.md, summary.txt)."""
    out.mkdir(parents=True, exist_ok=True)
    for run in runs:
        if run.report is None:
            continue
        run.report.write_json(out / f"{run.name}.json")
        write_samples(run, out)
        run.pngs += [p for p in write_plots(run, out) if p not in run.pngs]
    (out / "report.md").write_text(render_report(runs, conditions))
    (out / "summary.txt").write_text(summary_text(runs, conditions))


def plan(cfg: SuiteConfig) -> list[tuple[str, str | None]]:
    """(stage, condition) in run order: the selected stages idle, then each condition's variants of them."""
    runs: list[tuple[str, str | None]] = [(stage, None) for stage in cfg.stages]
    for condition in cfg.conditions:
        runs += [(stage, condition) for stage in CONDITION_STAGES[condition] if stage in cfg.stages]
    return runs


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
    conditions = _conditions(cfg)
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
                with _condition_load(cfg, condition) as notes:
                    run = RUNNERS[stage](replace(cfg, condition=condition), out, lambda s, n=name: bar.note(f"{n}: {s}"))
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


def _conditions(cfg: SuiteConfig) -> str:
    parts = ["quick (short runs)" if cfg.quick else "full length", "stages without a suffix: idle machine"]
    if "busy" in cfg.conditions:
        parts.append(f"_busy: CPU contention, {cfg.busy} busy processes on {os.cpu_count()} CPUs")
    if "netem" in cfg.conditions and cfg.netem is not None:
        parts.append(f"_netem: links through netem ({cfg.netem[0].describe()} upstream, {cfg.netem[1].describe()} downstream)")
    if "policy" in cfg.conditions:
        parts.append("_policy: the policy inferring at 10 Hz in the loop's process")
    if "separate" in cfg.conditions:
        parts.append("_separate: the stand-in in its own process (Zenoh), rendering there")
    return "; ".join(parts)


# -- conditions compared ------------------------------------------------------------------------


def comparison_rows(runs: Sequence[StageRun]) -> dict[str, tuple[list[str], list[list[str]]]]:
    """Per stage that ran under conditions: (column names, rows of ``figure, median / p99 per variant``)."""
    by_name = {r.name: r for r in runs if r.report is not None}
    tables: dict[str, tuple[list[str], list[list[str]]]] = {}
    for stage in STAGES:
        base = by_name.get(stage)
        variants = [by_name[variant_name(stage, c)] for c in CONDITIONS if variant_name(stage, c) in by_name]
        if base is None or not variants:
            continue
        columns = [stage] + [v.name for v in variants]
        rows = []
        assert base.report is not None
        for figure, fig in base.report.figures.items():
            cells = [figure, fig.unit]
            for run in [base, *variants]:
                f = run.report.figures.get(figure) if run.report is not None else None
                cells.append("-" if f is None else f"{_fmt(f.median)} / {_fmt(f.p99)}")
            rows.append(cells)
        tables[stage] = (columns, rows)
    return tables


def _comparison_markdown(runs: Sequence[StageRun]) -> list[str]:
    tables = comparison_rows(runs)
    if not tables:
        return []
    md = ["", "## Conditions compared", "", "Median / p99 of each figure, idle (the stage's own name) beside each condition, same invocation."]
    for stage, (columns, rows) in tables.items():
        md += ["", f"### `{stage}`", "", "| figure | unit | " + " | ".join(columns) + " |", "|" + "---|" * (len(columns) + 2)]
        md += ["| " + " | ".join(r) + " |" for r in rows]
    return md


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
    from teleop_rt.netem import NetemError, impairments_from_args

    netem = None
    if "netem" in args.conditions:
        try:
            netem = impairments_from_args(args)
        except NetemError as exc:
            print(f"teleop-rt: error: {exc}", file=sys.stderr)
            return 2
    cfg = SuiteConfig(
        out_dir=args.out, stages=args.stages, quick=args.quick, seed=args.seed, busy=args.busy, netem=netem, realtime=args.realtime, conditions=args.conditions
    )
    runs = run_suite(cfg, None if args.quiet else sys.stderr)
    text = summary_text(runs, _conditions(cfg))
    print(text, end="")
    print(f"wrote {args.out / 'report.md'}, {args.out / 'summary.txt'} and the stages' JSON, samples and PNGs")
    return 0


def register(measure_stages: Any) -> argparse.ArgumentParser:
    """Add ``all`` to the ``measure`` stage sub-parsers."""
    from teleop_rt.netem import add_impairment_flags

    p = measure_stages.add_parser("all", help="every stage in one run: report.md, per-stage JSON, raw samples, PNGs and a budget summary in --out")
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
    p.add_argument("--busy", type=_busy, default=max(1, os.cpu_count() or 1), help="busy-spinning processes of the busy condition (default: one per CPU)")
    p.add_argument(
        "--realtime", action=argparse.BooleanOptionalAction, default=True, help="SCHED_FIFO and locked memory for the loop where permitted (default on)"
    )
    add_impairment_flags(p)  # the netem condition's impairments
    p.set_defaults(func=_cmd_measure_all, delay_ms=40.0, jitter_ms=10.0, loss=0.01)
    return p


__all__ = [
    "CONDITIONS",
    "DESIGN_BUDGETS",
    "STAGES",
    "StageRun",
    "SuiteConfig",
    "budget_rows",
    "missing_extra",
    "percentile",
    "plan",
    "register",
    "render_report",
    "run_suite",
    "summarize",
    "summary_text",
    "write_outputs",
]
