"""``teleop-rt evaluate``'s report: the Markdown tables (one checkpoint, the study grid) and the plots.

Split from :mod:`teleop_rt.evaluate` (the roll-outs and their metrics) so each file has one job.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from teleop_rt.evaluate import FPS, EvalSettings
from teleop_rt.evaluate_study import study_plot, study_table  # noqa: F401  (moved there; old imports work)


def fmt_value(x: Any, p: int = 3) -> str:
    return "n/a" if x is None else f"{x:.{p}f}"


# -- reports ----------------------------------------------------------------------------------------


def single_report(m: dict[str, Any], demos: dict[str, Any], checkpoint: str, source: str, s: EvalSettings) -> str:
    lines = [
        "# teleop-rt evaluate",
        "",
        f"* checkpoint: `{checkpoint}`",
        f"* demonstrations: {source}",
        f"* roll-outs: {s.rollouts} per mood x {s.seconds:g} s, lock-step stand-in, loop {s.rate_hz:g} Hz, same mouse path (seed {s.mouse_seed}), noise seeds {s.seed} + 1000 i",
        f"* windows: {s.window} steps ({s.window / FPS:g} s), stride {s.stride}; units: demonstrations' action std",
        "",
        "## Recognisability (classifier trained on demonstration windows only)",
        "",
        "Two classifiers (logistic regression): *full* = per-window mean / std / range of every action dimension and of its "
        "velocity (posture and dynamics); *posture* = per-window means only (blind to step-to-step jitter).",
        "",
        f"Held-out demonstrations: full {fmt_value(demos.get('held_out_accuracy'))}, posture {fmt_value(demos.get('held_out_posture_accuracy'))} "
        f"({demos.get('held_out_windows', 0)} windows). Roll-outs: full **{fmt_value(m['accuracy'])}**, posture **{fmt_value(m['posture_accuracy'])}** "
        f"over {m['windows']} windows (chance {m['chance']:.3f}).",
        "",
        "| mood | accuracy (full) | accuracy (posture) | diversity | coverage (roll-outs) | coverage (train demos) | jerk | boundary step | within step |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for mood, v in m["per_mood"].items():
        lines.append(
            f"| {mood} | {fmt_value(v['accuracy'])} | {fmt_value(v['posture_accuracy'])} | {fmt_value(v['diversity'])} | {fmt_value(v['coverage'])} | {fmt_value(v['coverage_by_train_demos'])} | "
            f"{fmt_value(v['jerk'], 1)} | {fmt_value(v['boundary_step'])} | {fmt_value(v['within_step'])} |"
        )
    labels = m["confusion"]["labels"]
    for title, key in (("full", "confusion"), ("posture", "posture_confusion")):
        lines += [
            "",
            f"Confusion, {title} classifier (rows: conditioned mood, columns: classified as):",
            "",
            "| | " + " | ".join(labels) + " |",
            "|---" * (len(labels) + 1) + "|",
        ]
        for lab, row in zip(labels, m[key]["rows_true_cols_predicted"]):
            if sum(row):
                lines.append(f"| {lab} | " + " | ".join(str(x) for x in row) + " |")
    lines += ["", *recogniser_table(m, demos), ""]
    lines += [
        "",
        "## Diversity, coverage, smoothness",
        "",
        f"* diversity (mean pairwise RMS distance, same mood and condition): {fmt_value(m['diversity'])}; the demonstrator's own "
        f"under the same condition (synthetic demonstrations along the roll-outs' mouse path, other demonstrator seeds): "
        f"{fmt_value(m.get('demo_diversity'))}",
        f"* coverage (held-out demo window -> nearest roll-out window, RMS): {fmt_value(m['coverage'])} (nearest training-demo window: {fmt_value(m['coverage_by_train_demos'])})",
        f"* mean jerk: {fmt_value(m['jerk'], 1)} std/s^3 (held-out demonstrations: {fmt_value(m['demo_jerk'], 1)})",
        f"* chunk boundary step {fmt_value(m['boundary_step'])} vs within-chunk step {fmt_value(m['within_step'])}: ratio **{fmt_value(m['boundary_ratio'], 2)}**",
        f"* jerk ratio (roll-outs / held-out demonstrations): **{fmt_value(m.get('jerk_ratio'), 2)}**",
        f"* share of velocity energy above 2.5 Hz: roll-outs {fmt_value(m.get('hf_share'))}, held-out demonstrations {fmt_value(m.get('demo_hf_share'))}: ratio **{fmt_value(m.get('hf_ratio'), 2)}**",
        f"* head and hands alone: jerk {fmt_value(m.get('body_jerk'), 1)} vs {fmt_value(m.get('demo_body_jerk'), 1)} std/s^3 (ratio **{fmt_value(m.get('body_jerk_ratio'), 2)}**), "
        f"energy above 2.5 Hz {fmt_value(m.get('body_hf_share'))} vs {fmt_value(m.get('demo_body_hf_share'))} (ratio **{fmt_value(m.get('body_hf_ratio'), 2)}**)",
        *ease_in_lines(m),
        "",
        "![recognisers](recognisers.png)",
        "",
        "![velocity spectrum](spectrum.png)",
        "",
    ]
    return "\n".join(lines)


def ease_in_lines(m: dict[str, Any]) -> list[str]:
    """The ease-in from rest at a mood's start, roll-outs beside the demonstrations (moods' means)."""
    e = m.get("ease_in")
    if not e:
        return ["* ease-in from rest: n/a (roll-outs or demonstrations shorter than its window)"]
    out = []
    for g, v in e.items():
        out.append(
            f"* ease-in from rest, {g}: share of the way covered at the first step {fmt_value(v['first_fraction'], 2)} "
            f"(demonstrations {fmt_value(v['demo_first_fraction'], 2)}), time to half of it {fmt_value(v['half_rise_s'], 1)} s "
            f"(demonstrations {fmt_value(v['demo_half_rise_s'], 1)} s)"
        )
    return out


def recogniser_table(m: dict[str, Any], demos: dict[str, Any]) -> list[str]:
    """Markdown: every recogniser of the bank, held-out demonstrations and roll-outs, per mood."""
    rec = m.get("recognisers") or {}
    if not rec:
        return []
    held = demos.get("held_out_recognisers") or {}
    labels = m["confusion"]["labels"]
    moods = list(m["per_mood"])
    out = [
        "## Every recogniser (trained on demonstration windows only)",
        "",
        "*body* = head and hands alone (24 of the 38 action dimensions), *all* = with ears and eyes; *logreg_full*: window "
        "mean / std / range of actions and velocities; *logreg_posture*: window means; *logreg_dynamics*: velocity spectrum "
        "bands, autocorrelation and spread (no positions); *cnn*: a small 1D-CNN on the raw window (another model family and "
        "window length).",
        "",
        "| recogniser | window | held-out demos | roll-outs | " + " | ".join(moods) + " |",
        "|---" * (4 + len(moods)) + "|",
    ]
    for name, j in rec.items():
        per = {lab: a for lab, a in zip(labels, j["per_class"])}
        h = held.get(name, {}).get("accuracy")
        win = demos.get("cnn_window_steps") if name.startswith("cnn") else demos.get("window_steps")
        out.append(
            f"| {name} | {win} | {fmt_value(h)} | **{fmt_value(j['accuracy'])}** | "
            + " | ".join(fmt_value(per.get(mo)) for mo in moods)
            + " |"
        )
    return out


def recogniser_plot(m: dict[str, Any], path: Path) -> None:
    """Confusion matrices (roll-out windows; rows: conditioned mood, normalised) of every recogniser."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rec = m["recognisers"]
    labels = m["confusion"]["labels"]
    cols = 4
    rows = (len(rec) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.2 * rows), squeeze=False)
    for ax, (name, j) in zip(axes.flat, rec.items()):
        c = np.asarray(j["confusion"], dtype=np.float64)
        c = c / np.maximum(c.sum(1, keepdims=True), 1)
        ax.imshow(c, vmin=0, vmax=1, cmap="Blues")
        ax.set_title(f"{name}: {j['accuracy']:.2f}", fontsize=9)
        ax.set_xticks(range(len(labels)), [lab[:3] for lab in labels], fontsize=7)
        ax.set_yticks(range(len(labels)), [lab[:3] for lab in labels], fontsize=7)
    for ax in list(axes.flat)[len(rec) :]:
        ax.axis("off")
    fig.suptitle("roll-out windows: conditioned mood (rows) -> recognised as (columns)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def spectrum_plot(demo_seqs: list[NDArray[np.float64]], roll_seqs: list[NDArray[np.float64]], path: Path) -> None:
    """Mean velocity power per frequency (body dims, std units) of held-out demonstrations vs roll-outs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from policy.flow.evaluate import select, velocity_spectrum

    fig, ax = plt.subplots(figsize=(6, 3.6))
    for label, seqs in (("held-out demonstrations", demo_seqs), ("roll-outs", roll_seqs)):
        for dims, ls in (("body", "-"), ("all", ":")):
            f, pw = velocity_spectrum([select(a, dims) for a in seqs], FPS)
            ax.semilogy(f[1:], pw[1:], ls, label=f"{label} ({dims})")
    ax.axvline(2.5, color="grey", lw=1, ls="--")
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("velocity power [std^2]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# -- command ----------------------------------------------------------------------------------------
