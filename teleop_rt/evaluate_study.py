"""``teleop-rt evaluate --study``: the paper's history x horizon grid, trained and evaluated cell by cell (issue #17).

Each cell (history H, horizon Tp) is one small model (:class:`StudyRecipe`) trained on the demonstrations' training
episodes for the same number of optimiser steps, then rolled out by the :class:`~teleop_rt.evaluate.Evaluator` (the
same recognisers, the same conditions) as ``teleop-rt evaluate`` does for one checkpoint.

Resumable: a cell's folder ``WORKDIR/h{H}_tp{Tp}/`` holds ``plan.json`` (what it is trained for, written first),
``last.pt`` (the training checkpoint, every few epochs: a killed training resumes there), ``train.json`` (written when
training ends: steps, wall and CPU seconds, losses) and ``cell.json`` (written last: the whole row, metrics included).
A later run with the same folder reads a finished cell's ``cell.json`` instead of training it again and refuses a
folder planned for another recipe, step count or dataset (:class:`~policy.flow.errors.PolicyError`).

``learning_curve`` trains one cell with a copy of its checkpoint every few epochs and evaluates each copy: the
validation loss and the closed-loop metrics against the training steps (how the study's budget was chosen).
"""

from __future__ import annotations

import json
import math
import shutil
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from kinematics.description import RobotDescription
from kinematics.support.progress import ProgressCallback, no_progress

STUDY_HISTORIES = (1, 2, 4, 16)
STUDY_HORIZONS = (16, 32)
PLAN_FORMAT = "teleop-rt/study-cell/1"
VAL_FRACTION = 0.1  # the tail of every training episode the validation loss is computed on


@dataclass(frozen=True)
class StudyRecipe:
    """The model and optimiser of every cell: the bundled transformer recipe (clean-chunk prediction, lr 1e-3, batch
    256), much smaller (d_model 32, 2 layers: ~0.07 M parameters, ~65 / 117 ms a step at Tp 16 / 32 on one thread) so
    that eight cells train on the shared 2-core machine within the hour (docs/policy.md, "History x horizon study")."""

    d_model: int = 32
    n_layers: int = 2
    n_heads: int = 4
    prediction: str = "sample"
    lr: float = 1e-3
    batch_size: int = 256
    warmup_steps: int = 100
    seed: int = 0
    checkpoint_every: int = 5  # epochs between training checkpoints (what a killed cell resumes from)

    def policy_config(self, history: int, horizon: int) -> Any:
        from policy.flow.config import TransformerConfig
        from policy.flow.matching import PolicyConfig

        return PolicyConfig(
            history=history,
            horizon=horizon,
            backbone="transformer",
            transformer=TransformerConfig(d_model=self.d_model, n_layers=self.n_layers, n_heads=self.n_heads),
            prediction=self.prediction,
        )


def cell_dir(workdir: Path, history: int, horizon: int) -> Path:
    return workdir / f"h{history}_tp{horizon}"


def _write_json(path: Path, value: Any) -> None:
    """Atomically (a killed run never leaves half a file that a later run would read as finished)."""
    from teleop_rt.evaluate_cli import finite_or_null

    tmp = path.with_name(path.name + ".partial")
    tmp.write_text(json.dumps(finite_or_null(value), indent=2, allow_nan=False))
    tmp.replace(path)


def steps_per_epoch(dataset: Path | str, history: int, horizon: int, batch_size: int) -> int:
    """Optimiser steps in one epoch of a cell's training windows (the validation tail left out)."""
    from policy.flow.data import WindowSet, load_episodes
    from policy.flow.errors import TrainError

    n_train = WindowSet(load_episodes(dataset), history, horizon, VAL_FRACTION).size("train")
    if n_train == 0:
        raise TrainError(f"{dataset}: no training windows for history {history}, horizon {horizon}")
    return math.ceil(n_train / batch_size)


def _train_config(ev: Any, history: int, horizon: int, steps: int, out_dir: Path, threads: int | None, recipe: StudyRecipe) -> Any:
    """The cell's TrainConfig: ``steps`` optimiser steps ending at an epoch's end (so its last epoch is validated)."""
    from policy.flow.train import TrainConfig

    per_epoch = steps_per_epoch(ev.demos.root, history, horizon, recipe.batch_size)
    return TrainConfig(
        dataset=str(ev.demos.root),
        out_dir=str(out_dir),
        policy=recipe.policy_config(history, horizon),
        epochs=math.ceil(steps / per_epoch),
        batch_size=recipe.batch_size,
        lr=recipe.lr,
        warmup_steps=max(1, min(recipe.warmup_steps, steps // 10)),
        val_fraction=VAL_FRACTION,
        val_every=1,
        checkpoint_every=recipe.checkpoint_every,
        seed=recipe.seed,
        max_steps=steps,
        threads=threads,
        resume=True,
    )


def _plan(ev: Any, history: int, horizon: int, steps: int, recipe: StudyRecipe) -> dict[str, Any]:
    from policy.flow.data import dataset_fingerprint

    return {
        "format": PLAN_FORMAT,
        "history": history,
        "horizon": horizon,
        "steps": steps,
        "recipe": asdict(recipe),
        "dataset": str(ev.demos.root),
        "fingerprint": dataset_fingerprint(ev.demos.root),
    }


def _check_plan(folder: Path, plan: dict[str, Any]) -> None:
    from policy.flow.errors import PolicyError

    path = folder / "plan.json"
    if path.exists():
        try:
            old = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise PolicyError(f"{path}: unreadable ({exc}); remove the folder to train this cell again") from exc
        if old != json.loads(json.dumps(plan)):  # compared as JSON (tuples read back as lists)
            diff = sorted(k for k in set(old) | set(plan) if old.get(k) != json.loads(json.dumps(plan.get(k))))
            raise PolicyError(f"{folder}: planned for another study ({', '.join(diff)} differ); use another --work (or --out) or remove it")
    else:
        folder.mkdir(parents=True, exist_ok=True)
        _write_json(path, plan)


def _train_cell(
    cfg: Any, folder: Path, label: str, k: int, n: int, progress: ProgressCallback, hook: ProgressCallback = no_progress
) -> dict[str, Any]:
    """Train (or resume) one cell; its ``train.json``. A cell whose training had finished is not trained again.
    ``hook`` sees every training step's progress call (the learning curve's copies)."""
    from policy.flow.train import train

    done_file = folder / "train.json"
    if done_file.exists():
        return dict(json.loads(done_file.read_text()))

    def on_step(done: int, total: int | None, **fields: float | int | str) -> None:
        hook(done, total, **fields)
        progress(k, n, cell=label, step=done, **{f: v for f, v in fields.items() if f in ("loss", "val_loss")})

    resumed = (folder / "last.pt").exists()
    wall0, cpu0 = time.monotonic(), time.process_time()
    r = train(cfg, on_step)
    per_epoch = steps_per_epoch(cfg.dataset, cfg.policy.history, cfg.policy.horizon, cfg.batch_size)
    info = {
        "steps": r.steps,
        "epochs": r.epochs,
        "steps_per_epoch": per_epoch,
        # A resumed training counts only this process's part of the time ("resumed": true says so).
        "train_wall_s": round(time.monotonic() - wall0, 1),
        "train_cpu_s": round(time.process_time() - cpu0, 1),
        "resumed": resumed,
        "final_train_loss": r.train_losses[-1] if r.train_losses else None,
        "final_val_loss": r.val_losses[-1][1] if r.val_losses else None,
        "train_losses": r.train_losses,
        "val_losses": [[e, v] for e, v in r.val_losses],  # (epoch, EMA validation loss)
        "checkpoint": str(r.checkpoint),
    }
    _write_json(done_file, info)
    return info


def cell_row(
    info: dict[str, Any], metrics: dict[str, Any], history: int, horizon: int, eval_wall: float, eval_cpu: float
) -> dict[str, Any]:
    """The table's row of one cell (also its ``cell.json``)."""
    return {
        "history": history,
        "horizon": horizon,
        "steps": info["steps"],
        "final_loss": info["final_train_loss"],
        "final_val_loss": info["final_val_loss"],
        "train_wall_s": info["train_wall_s"],
        "train_cpu_s": info["train_cpu_s"],
        "eval_wall_s": round(eval_wall, 1),
        "eval_cpu_s": round(eval_cpu, 1),
        "val_losses": info["val_losses"],
        "metrics": metrics,
    }


def run_study(
    ev: Any,
    description: RobotDescription,
    histories: list[int],
    horizons: list[int],
    steps: int,
    workdir: Path,
    threads: int | None,
    progress: ProgressCallback = no_progress,
    recipe: StudyRecipe = StudyRecipe(),
) -> list[dict[str, Any]]:
    """Train and evaluate one model per (history, horizon) under ``workdir``, skipping the cells already finished there.

    ``progress(k, n, cell=..., step=..., loss=...)`` while cell k trains, ``progress(k + 1, n, cell=..., accuracy=...)``
    after it. Trains on ``ev.demos.root``: the training episodes only for the synthetic default; a ``--dataset``'s
    held-out episodes are included (the report says so).
    """
    from policy.flow.errors import PolicyError
    from policy.flow.inference import ChunkPolicy

    cells = [(h, tp) for tp in horizons for h in histories]
    rows: list[dict[str, Any]] = []
    for k, (h, tp) in enumerate(cells):
        folder = cell_dir(workdir, h, tp)
        label = f"H={h} Tp={tp}"
        _check_plan(folder, _plan(ev, h, tp, steps, recipe))
        finished = folder / "cell.json"
        if finished.exists():
            row = dict(json.loads(finished.read_text()))
            if row.get("eval_settings") != json.loads(json.dumps(asdict(ev.settings))):
                raise PolicyError(
                    f"{finished}: evaluated with other settings ({row.get('eval_settings')}); use another --work (or --out) or remove it"
                )
            rows.append(row)
            progress(k + 1, len(cells), cell=label, skipped="finished before")
            continue
        progress(k, len(cells), cell=label)
        info = _train_cell(_train_config(ev, h, tp, steps, folder, threads, recipe), folder, label, k, len(cells), progress)
        wall0, cpu0 = time.monotonic(), time.process_time()
        metrics, _ = ev.run(description, ChunkPolicy.load(Path(info["checkpoint"]), threads=threads))
        row = cell_row(info, metrics, h, tp, time.monotonic() - wall0, time.process_time() - cpu0)
        row["eval_settings"] = asdict(ev.settings)
        _write_json(finished, row)
        rows.append(dict(json.loads(finished.read_text())))  # as a later run reads it (NaN as null)
        progress(k + 1, len(cells), cell=label, accuracy=float(metrics["accuracy"]))
    return rows


def learning_curve(
    ev: Any,
    description: RobotDescription,
    history: int,
    horizon: int,
    steps: int,
    every: int,
    workdir: Path,
    threads: int | None,
    progress: ProgressCallback = no_progress,
    recipe: StudyRecipe = StudyRecipe(),
) -> dict[str, Any]:
    """Train the cell (history, horizon) for ``steps`` with a copy of its checkpoint every ``every`` epochs; evaluate
    every copy with ``ev``.

    The training is the study's own for that cell (the same folder, plan and ``train.json``: a later ``run_study`` with
    the same steps only evaluates it). Returns and writes ``h{H}_tp{Tp}/curve.json``: the validation loss of every
    epoch and the closed-loop metrics of every copy. One run, one cosine schedule: the copy at step s is not what a
    run of s steps would give (its learning rate has not decayed); the curve says where the losses stop falling.
    """
    from policy.flow.errors import PolicyError
    from policy.flow.inference import ChunkPolicy

    folder = cell_dir(workdir, history, horizon)
    label = f"H={history} Tp={horizon}"
    if (folder / "curve.json").exists():
        return dict(json.loads((folder / "curve.json").read_text()))
    _check_plan(folder, _plan(ev, history, horizon, steps, recipe))
    if (folder / "last.pt").exists() and not (folder / "curve").exists():
        raise PolicyError(f"{folder}: trained without the curve's copies; use another --work (or --out) for the learning curve")
    cfg = replace(_train_config(ev, history, horizon, steps, folder, threads, recipe), checkpoint_every=every, resume=False)
    copies = folder / "curve"
    shutil.rmtree(copies, ignore_errors=True)  # an interrupted curve starts again: its copies are of one run
    copies.mkdir()
    snaps: list[tuple[int, Path]] = []
    seen = {"epoch": 0}

    def on_step(done: int, total: int | None, **fields: float | int | str) -> None:
        e = int(fields.get("epoch", 0))
        if e != seen["epoch"]:  # a new epoch began: the previous one's checkpoint (if any) is on disk
            prev, seen["epoch"] = seen["epoch"], e
            if prev and prev % every == 0:
                dst = copies / f"step{done - 1}.pt"
                shutil.copyfile(folder / "last.pt", dst)
                snaps.append((done - 1, dst))

    (folder / "train.json").unlink(missing_ok=True)
    info = _train_cell(cfg, folder, label, 0, 1, progress, on_step)
    snaps.append((int(info["steps"]), Path(info["checkpoint"])))
    points = []
    for i, (s, path) in enumerate(snaps):
        progress(i, len(snaps), cell=label, evaluating=f"step {s}")
        m, _ = ev.run(description, ChunkPolicy.load(path, threads=threads))
        points.append(
            {"step": s, **{k: m.get(k) for k in CURVE_METRICS}, "recognisers": {k: v["accuracy"] for k, v in m["recognisers"].items()}}
        )
    per_epoch = int(info["steps_per_epoch"])
    out = {
        "history": history,
        "horizon": horizon,
        "eval_settings": asdict(ev.settings),
        **{k: info[k] for k in ("steps", "steps_per_epoch", "train_wall_s", "train_cpu_s")},
        "recipe": asdict(recipe),
        "val_losses": [[min(steps, e * per_epoch), v] for e, v in info["val_losses"]],
        "train_losses": [[min(steps, (i + 1) * per_epoch), v] for i, v in enumerate(info["train_losses"])],
        "points": points,
    }
    _write_json(folder / "curve.json", out)
    return dict(json.loads((folder / "curve.json").read_text()))  # as a later run reads it (NaN as null)


CURVE_METRICS = ("accuracy", "posture_accuracy", "jerk_ratio", "body_jerk_ratio", "hf_ratio", "boundary_ratio")


# -- report -------------------------------------------------------------------------------------------

#: (column title, how to read it from a row, decimals)
STUDY_COLUMNS: tuple[tuple[str, str, int], ...] = (
    ("val loss", "final_val_loss", 3),
    ("train CPU s", "train_cpu_s", 0),
    ("logreg full body / all", "recognisers:logreg_full", 2),
    ("logreg posture body / all", "recognisers:logreg_posture", 2),
    ("logreg dynamics body / all", "recognisers:logreg_dynamics", 2),
    ("CNN body / all", "recognisers:cnn", 2),
    ("jerk ratio body / all", "ratio:jerk_ratio", 2),
    ("> 2.5 Hz ratio body / all", "ratio:hf_ratio", 2),
    ("boundary / within", "metrics:boundary_ratio", 2),
    ("diversity", "metrics:diversity", 3),
)

#: What the plot draws: (title, metrics key or "recognisers:NAME" / "row:KEY")
PLOT_PANELS: tuple[tuple[str, str], ...] = (
    ("validation loss", "row:final_val_loss"),
    ("CNN recogniser, head + hands", "recognisers:cnn_body"),
    ("logreg (full), head + hands", "recognisers:logreg_full_body"),
    ("jerk / held-out demos' (all)", "metrics:jerk_ratio"),
    ("> 2.5 Hz energy / demos' (all)", "metrics:hf_ratio"),
    ("boundary / within-chunk step", "metrics:boundary_ratio"),
)


def _value(row: dict[str, Any], key: str) -> Any:
    kind, _, name = key.partition(":")
    m = row["metrics"]
    if kind == "row":
        return row.get(name)
    if kind == "metrics":
        return m.get(name)
    if kind == "recognisers":
        j = m.get("recognisers", {}).get(name)
        return None if j is None else j.get("accuracy")
    raise ValueError(f"unknown column key {key!r}")


def _cell(row: dict[str, Any], key: str, decimals: int) -> str:
    from teleop_rt.evaluate_report import fmt_value

    kind, _, name = key.partition(":")
    if kind == "recognisers":
        return f"{fmt_value(_value(row, f'recognisers:{name}_body'), decimals)} / {fmt_value(_value(row, f'recognisers:{name}_all'), decimals)}"
    if kind == "ratio":  # body_X / X
        return f"{fmt_value(row['metrics'].get('body_' + name), decimals)} / {fmt_value(row['metrics'].get(name), decimals)}"
    if key in row:
        return fmt_value(row[key], decimals)
    return fmt_value(_value(row, key), decimals)


def study_table(rows: list[dict[str, Any]]) -> str:
    """The Markdown table: one line per cell; recognisers are accuracies on roll-out windows (head + hands / all)."""
    head = "| H | Tp | steps | " + " | ".join(t for t, _, _ in STUDY_COLUMNS) + " |"
    out = [head, "|---" * (3 + len(STUDY_COLUMNS)) + "|"]
    for r in rows:
        out.append(f"| {r['history']} | {r['horizon']} | {r['steps']} | " + " | ".join(_cell(r, k, d) for _, k, d in STUDY_COLUMNS) + " |")
    return "\n".join(out)


def study_plot(rows: list[dict[str, Any]], path: Path) -> None:
    """One panel per figure of :data:`PLOT_PANELS`, history on x, one line per horizon."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = 3
    fig, grid = plt.subplots(math.ceil(len(PLOT_PANELS) / cols), cols, figsize=(4.2 * cols, 3.2 * math.ceil(len(PLOT_PANELS) / cols)))
    axes = list(np.ravel(grid))
    hs = sorted({r["history"] for r in rows})  # evenly spaced ticks (1, 2, 4, 16), numbers as positions
    for ax, (title, key) in zip(axes, PLOT_PANELS):
        for tp in sorted({r["horizon"] for r in rows}):
            mine = sorted((r for r in rows if r["horizon"] == tp), key=lambda r: r["history"])
            ys = [np.nan if _value(r, key) is None else float(_value(r, key)) for r in mine]
            ax.plot([hs.index(r["history"]) for r in mine], ys, "o-", label=f"Tp={tp}")
        ax.set_xticks(range(len(hs)), [str(h) for h in hs])
        if key.startswith("recognisers:"):
            ax.axhline(1 / 7, color="grey", ls="--", lw=1, label="chance")
        if "ratio" in key:
            ax.axhline(1.0, color="grey", ls=":", lw=1)
        ax.set_xlabel("history H")
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def curve_plot(curves: list[dict[str, Any]], path: Path) -> None:
    """Validation loss and the closed-loop metrics of :func:`learning_curve` against the training steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = (
        ("validation loss (EMA)", ""),
        ("CNN head + hands", "cnn_body"),
        ("jerk ratio", "jerk_ratio"),
        ("boundary / within", "boundary_ratio"),
    )
    fig, axes = plt.subplots(1, len(panels), figsize=(3.8 * len(panels), 3.4))
    for c in curves:
        label = f"H={c['history']} Tp={c['horizon']}"
        axes[0].plot([s for s, _ in c["val_losses"]], [v for _, v in c["val_losses"]], label=label)
        for ax, (_, key) in zip(axes[1:], panels[1:]):
            ys = [p["recognisers"].get(key) if key in p["recognisers"] else p.get(key) for p in c["points"]]
            ax.plot([p["step"] for p in c["points"]], [np.nan if y is None else y for y in ys], "o-", label=label)
    for ax, (title, _) in zip(axes, panels):
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("training step")
        ax.grid(alpha=0.3)
    axes[0].set_yscale("log")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# -- command ------------------------------------------------------------------------------------------


def study_command(
    args: Any, ev: Any, description: RobotDescription, demos: Any, out: Path, progress: ProgressCallback, t0: float
) -> dict[str, Any]:
    """``evaluate --study`` (``--curve N``: the learning curves instead): writes report.md and the plot, returns
    metrics.json's content. Cells live under ``WORK/study`` (``--work``; else ``OUT/study``): the same folder again
    resumes them, and several runs with one ``--work`` (other cells, other ``--out``) share them."""
    from policy.dataset.features import MOODS
    from teleop_rt.evaluate_report import fmt_value

    s = ev.settings
    cells_root = (args.work if args.work is not None else out) / "study"  # with --work, several --out share the cells
    trained_on = "the training episodes" if demos.root_is_train_only else "all episodes (held-out ones included)"
    recipe = StudyRecipe()
    head = (
        f"* demonstrations: {demos.source}; models trained on {trained_on}, {args.steps} steps each "
        f"(transformer d_model {recipe.d_model} x {recipe.n_layers} layers, prediction {recipe.prediction}, lr {recipe.lr:g}, "
        f"batch {recipe.batch_size}, {args.threads} thread(s))\n"
        f"* roll-outs: {s.rollouts} per mood x {s.seconds:g} s, mouse seed {s.mouse_seed}; logistic regression on held-out demos: "
        f"{fmt_value(ev.demo_metrics.get('held_out_accuracy'))}\n"
    )
    if args.curve:
        cells = [(h, tp) for tp in args.horizons for h in args.histories]
        curves = []
        for k, (h, tp) in enumerate(cells):
            progress(k, len(cells), cell=f"H={h} Tp={tp}")
            curves.append(
                learning_curve(
                    ev,
                    description,
                    h,
                    tp,
                    args.steps,
                    args.curve,
                    cells_root,
                    args.threads,
                    lambda done, total, k=k, **f: progress(k, len(cells), **f),
                )
            )
        progress(len(cells), len(cells))
        curve_plot(curves, out / "curve.png")
        lines = [
            f"| H={c['history']} Tp={c['horizon']} step {p['step']} | "
            + " | ".join(fmt_value(p.get(m), 3) for m in CURVE_METRICS)
            + f" | {fmt_value(p['recognisers'].get('cnn_body'), 3)} |"
            for c in curves
            for p in c["points"]
        ]
        table = (
            "| cell, step | " + " | ".join(CURVE_METRICS) + " | cnn_body |\n" + "|---" * (2 + len(CURVE_METRICS)) + "|\n" + "\n".join(lines)
        )
        (out / "report.md").write_text(f"# teleop-rt evaluate --study --curve {args.curve}\n\n{head}\n{table}\n\n![curve](curve.png)\n")
        return {
            "curves": curves,
            "demonstrations": demos.source,
            "demo_classifier": ev.demo_metrics,
            "seconds_wall": round(time.monotonic() - t0, 1),
        }
    rows = run_study(ev, description, args.histories, args.horizons, args.steps, cells_root, args.threads, progress, recipe)
    study_plot(rows, out / "study.png")
    (out / "report.md").write_text(
        "# teleop-rt evaluate --study\n\n"
        + head
        + f"* recognisers (trained on demonstrations only) on roll-out windows, head + hands / all, "
        f"chance {1 / len(MOODS):.3f}; ratios to the held-out demonstrations'; boundary / within = mean step at chunk switches / within chunks\n\n"
        f"{study_table(rows)}\n\n![study](study.png)\n"
    )
    return {
        "study": rows,
        "demonstrations": demos.source,
        "demo_classifier": ev.demo_metrics,
        "seconds_wall": round(time.monotonic() - t0, 1),
    }
