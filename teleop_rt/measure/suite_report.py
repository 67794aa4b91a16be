"""What ``teleop-rt measure all`` writes: ``report.md``, ``summary.txt``, per-stage JSON, raw samples (JSON, CSV) and plots.

Rendering only: it takes the :class:`~teleop_rt.measure.suite_plan.StageRun` list that
:func:`teleop_rt.measure.suite.run_suite` gathered (or any list of them: the tests build
synthetic ones) and writes files. Statistics come from :func:`kinematics.support.samples.summarise`.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from kinematics.support.samples import percentile, summarise
from teleop_rt.measure.report import Figure, StageReport, machine_info
from teleop_rt.measure.suite_plan import CONDITIONS, STAGES, StageRun, variant_name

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
    (
        "Zenoh command -> state round trip on loopback: p99 < 1 ms",
        "zenoh",
        "command->state round trip (tick: 5 groups -> JointState ack).p99",
    ),
)


# Issue 13's goals against the machine's own floor (teleop_rt.measure.loop_report), beside the absolute budgets.
FLOOR_GOALS: tuple[tuple[str, str, str], ...] = (
    ("loop wake-up error p99 within 1.5 x the bare SCHED_FIFO sleep loop's (same run)", "loop", "wake_error.p99_vs_floor"),
    (
        "tick compute p99 within the IK alone paced at 120 Hz (p99) + the floor (what the host took from a 1 ms compute, p99)",
        "loop",
        "tick_compute.p99_vs_ik_alone_plus_floor",
    ),
)


def _stats_of(figure: Figure, samples: np.ndarray | None) -> dict[str, float | None]:
    if samples is not None and samples.size == figure.n and samples.size > 0:
        return dict(summarise(samples).as_dict())
    return {"median": figure.median, "p90": None, "p99": figure.p99, "p99.9": None, "max": figure.max, "n": float(figure.n)}


def _baseline_of(report: StageReport, figure: str) -> tuple[str, float] | None:
    """The baseline a ratio pairs with ``figure`` and the ratio (the first one recorded)."""
    for key, ratio in report.ratios.items():
        num, _, den = key.partition("/")
        if num == figure and den in report.baselines:
            return den, ratio
    return None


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
    report = run.report
    if report is None:
        return []
    with_samples = [k for k in report.figures if k in run.samples and run.samples[k].size > 1]
    paired = [(k, b[0]) for k in with_samples if (b := _baseline_of(report, k)) and b[0] in run.samples]
    alone: list[tuple[str, str | None]] = [(k, None) for k in with_samples if k not in {p for p, _ in paired}]
    seen = {b for _, b in paired}
    alone += [(k, None) for k in report.baselines if k in run.samples and k not in seen and run.samples[k].size > 1]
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
                    ax.hist(s, bins=bins, histtype="step", linewidth=1.4, color=color, label=f"{label[:40]} (p99 {percentile(s, 99):.3g})")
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
        fig.suptitle(
            f"teleop-rt measure {run.name}: {'histograms' if kind == 'hist' else 'samples over time'} (ours blue, baseline orange)"
        )
        fig.tight_layout()
        name = f"{run.name}_{kind}.png"
        fig.savefig(out / name, dpi=90)
        plt.close(fig)
        written.append(name)
    return written


def budget_rows(runs: Sequence[StageRun]) -> list[tuple[str, str, str]]:
    """(budget, verdict, measured) for every DESIGN.md budget row in its order, the floor goals, then any other budget a stage checked."""
    by_stage = {r.name: r for r in runs}
    rows = []
    covered: set[tuple[str, str]] = set()
    for text, stage, key in DESIGN_BUDGETS + FLOOR_GOALS:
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
    lines = [
        f"teleop-rt measure all: {held} budgets hold, {missed} missed, {len(rows) - held - missed} not measured"
        + (f" ({conditions})" if conditions else "")
    ]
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
        md.append(
            f"{run.seconds:.1f} s. Statistics from the raw samples where the stage hands them out; `-`: the stage gives only median, p99 and max."
        )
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
        md += [f"| {k} | {b.limit:g} | {b.value:.4g} | {'holds' if b.holds else 'MISSED'} |" for k, b in r.budgets.items()] or [
            "| (none for this stage) | | | |"
        ]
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


def comparison_rows(runs: Sequence[StageRun]) -> dict[str, tuple[list[str], list[list[str]]]]:
    """Per stage that ran under conditions: (column names, rows of ``figure, median / p99 per variant``)."""
    by_name = {r.name: r for r in runs if r.report is not None}
    tables: dict[str, tuple[list[str], list[list[str]]]] = {}
    for stage in STAGES:
        base = by_name.get(stage)
        variants = [by_name[variant_name(stage, c)] for c in CONDITIONS if variant_name(stage, c) in by_name]
        if base is None or base.report is None or not variants:
            continue
        columns = [stage] + [v.name for v in variants]
        rows = []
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
    md = [
        "",
        "## Conditions compared",
        "",
        "Median / p99 of each figure, idle (the stage's own name) beside each condition, same invocation.",
    ]
    for stage, (columns, rows) in tables.items():
        md += ["", f"### `{stage}`", "", "| figure | unit | " + " | ".join(columns) + " |", "|" + "---|" * (len(columns) + 2)]
        md += ["| " + " | ".join(r) + " |" for r in rows]
    return md


__all__ = [
    "DESIGN_BUDGETS",
    "FLOOR_GOALS",
    "STAT_COLUMNS",
    "budget_rows",
    "comparison_rows",
    "render_report",
    "summary_text",
    "write_outputs",
    "write_plots",
    "write_samples",
]
