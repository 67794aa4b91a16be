"""``teleop-rt evaluate``: the command (flags, validation, the run that writes report.md, metrics.json and plots).

The roll-outs and metrics are :mod:`teleop_rt.evaluate`; the tables and plots :mod:`teleop_rt.evaluate_report`.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from kinematics.support.cli_args import positive_float
from teleop_rt.evaluate import FPS, EvalSettings, Evaluator, load_demonstrations
from teleop_rt.evaluate_report import fmt_value, recogniser_plot, single_report, spectrum_plot
from teleop_rt.evaluate_study import STUDY_HISTORIES, STUDY_HORIZONS, study_command
from teleop_rt.progress import progress_of


def finite_or_null(value: Any) -> Any:
    """``value`` with every NaN / inf float replaced by None: a metric that could not be computed (one roll-out, a
    mood with no windows) is ``null`` in metrics.json, which stays strict JSON."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite_or_null(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_or_null(v) for v in value]
    return value


def _positive_int(s: str) -> int:
    v = int(s)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1 (got {s})")
    return v


def _cmd_evaluate(args: argparse.Namespace) -> int:
    import torch

    from kinematics.description import load_description
    from policy.flow.errors import PolicyError
    from policy.flow.inference import ChunkPolicy

    if args.threads:
        torch.set_num_threads(args.threads)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    settings = EvalSettings(
        moods=tuple(args.moods),
        rollouts=args.rollouts,
        seconds=args.seconds,
        seed=args.seed,
        mouse_seed=args.mouse_seed,
        window=args.window,
        stride=args.stride,
        rate_hz=args.rate,
        method=args.sampler,
        nfe=args.nfe,
        cnn_epochs=args.cnn_epochs,
    )
    t0 = time.monotonic()
    desc = load_description()
    with (
        tempfile.TemporaryDirectory(prefix="teleop-rt-eval-") as tmp,
        progress_of(args, "evaluate --study" if args.study else "evaluate", "model" if args.study else "roll-out") as log,
    ):
        try:
            with progress_of(args, "evaluate: synthetic demonstrations", "episode") as demo_progress:  # drawn only when generated
                demos = load_demonstrations(args.dataset, args.work if args.work is not None else Path(tmp), progress=demo_progress)
            ev = Evaluator(demos, settings, progress=log)
            if not args.study:
                from policy.flow.bundle import bundled_checkpoint

                ckpt = args.checkpoint or bundled_checkpoint()
                policy = ChunkPolicy.load(ckpt, steps=args.nfe, threads=args.threads, method=args.sampler)
                metrics, rolls = ev.run(desc, policy, log)
                recogniser_plot(metrics, out / "recognisers.png")
                spectrum_plot(
                    [ev.scale(e.actions) for e in demos.held_out or demos.train], [ev.scale(r.actions) for r in rolls], out / "spectrum.png"
                )
                result: dict[str, Any] = {
                    "checkpoint": str(ckpt),
                    "sampler": {"method": policy.method, "nfe": policy.steps, "path": policy.path},
                    "demonstrations": demos.source,
                    "demo_classifier": ev.demo_metrics,
                    "rollouts": metrics,
                    "seconds_wall": round(time.monotonic() - t0, 1),
                }
                (out / "report.md").write_text(single_report(metrics, ev.demo_metrics, str(ckpt), demos.source, settings))
            else:
                result = study_command(args, ev, desc, demos, out, log, t0)
        except (PolicyError, FileNotFoundError) as exc:
            print(f"teleop-rt: error: {exc}", file=sys.stderr)
            return 2
    (out / "metrics.json").write_text(json.dumps(finite_or_null(result), indent=2, allow_nan=False))
    print(f"{out / 'report.md'}: written ({result['seconds_wall']} s)")
    if not args.study:
        m: dict[str, Any] = result["rollouts"]
        print(
            f"roll-out accuracy {m['accuracy']:.3f} full / {m['posture_accuracy']:.3f} posture (chance {m['chance']:.3f}), diversity {fmt_value(m['diversity'])}, jerk {fmt_value(m['jerk'], 1)}, boundary ratio {fmt_value(m['boundary_ratio'], 2)}"
        )
    return 0


def register(sub: Any) -> None:
    """Add ``evaluate`` to the ``teleop-rt`` subcommands."""
    from policy.dataset.features import MOODS

    e = sub.add_parser(
        "evaluate", help="closed-loop roll-outs of the expression policy on the stand-in: recognisability, diversity, coverage, smoothness"
    )
    e.add_argument("--out", type=Path, default=Path("out/evaluate"), help="output folder: report.md, metrics.json (default out/evaluate)")
    e.add_argument("--checkpoint", type=Path, default=None, help="policy checkpoint (default: the bundled one; not with --study)")
    e.add_argument(
        "--dataset", type=Path, default=None, help="demonstrations (LeRobot dataset; default: the synthetic demonstrator's, seed 0)"
    )
    e.add_argument(
        "--work",
        type=Path,
        default=None,
        help="keep the synthetic demonstrations in this folder and reuse them on later runs (default: a temporary folder, regenerated, ~2 min)",
    )
    e.add_argument("--rollouts", type=_positive_int, default=3, help="roll-outs per mood (default 3)")
    e.add_argument("--seconds", type=positive_float, default=10.0, help="length of each roll-out (default 10)")
    e.add_argument("--moods", nargs="+", default=list(MOODS), help="moods to roll out (default all seven)")
    e.add_argument("--seed", type=int, default=0, help="noise seed of the first roll-out (the i-th: seed + 1000 i)")
    e.add_argument("--mouse-seed", type=int, default=0, help="the stand-in mouse's path (the shared condition)")
    e.add_argument("--window", type=int, default=20, help="classifier / coverage window in 10 Hz steps (default 20 = 2 s)")
    e.add_argument("--stride", type=_positive_int, default=5, help="window stride in steps (default 5)")
    e.add_argument("--rate", type=positive_float, default=120.0, help="control loop rate of the roll-outs (default 120 Hz)")
    e.add_argument("--threads", type=_positive_int, default=1, help="torch CPU threads (default 1)")
    # Before the progress bar, -v turned progress on; it is always on now (--quiet turns it off). Kept so scripts still run.
    e.add_argument("-v", "--verbose", action="store_true", help="accepted for compatibility: progress is always shown unless --quiet")
    e.add_argument(
        "--sampler", choices=["euler", "midpoint", "heun"], default=None, help="integrator of the roll-outs (default: the checkpoint's)"
    )
    e.add_argument("--cnn-epochs", type=_positive_int, default=20, help="training epochs of the 1D-CNN recogniser (default 20)")
    e.add_argument(
        "--nfe", type=_positive_int, default=None, help="network evaluations per chunk (default: the checkpoint's; midpoint / heun: even)"
    )
    e.add_argument("--study", action="store_true", help="train and evaluate the history x horizon grid instead of one checkpoint")
    e.add_argument("--steps", type=_positive_int, default=None, help="with --study: training steps per model (default 300)")
    e.add_argument("--histories", type=int, nargs="+", default=list(STUDY_HISTORIES), help="with --study: histories (default 1 2 4 16)")
    e.add_argument("--horizons", type=int, nargs="+", default=list(STUDY_HORIZONS), help="with --study: horizons Tp (default 16 32)")
    e.add_argument(
        "--curve", type=_positive_int, default=None, help="with --study: learning curves instead (evaluate a copy every N epochs)"
    )
    e.set_defaults(func=_run, _evaluate_parser=e)


def _run(args: argparse.Namespace) -> int:
    validate(args)
    return _cmd_evaluate(args)


def validate(args: argparse.Namespace) -> None:
    """Cross-flag checks (argparse errors, exit 2)."""
    from policy.dataset.features import MOODS

    p: argparse.ArgumentParser = args._evaluate_parser
    bad = [m for m in args.moods if m.strip().lower() not in MOODS]
    if bad:
        p.error(f"--moods must be among {', '.join(MOODS)} (got {', '.join(bad)})")
    args.moods = list(dict.fromkeys(m.strip().lower() for m in args.moods))
    if args.window < 2:
        p.error(f"--window must be >= 2 steps (got {args.window})")
    if round(args.seconds * FPS) < args.window:
        p.error(f"--seconds {args.seconds:g} gives {round(args.seconds * FPS)} steps, fewer than --window {args.window}")
    if args.study:
        if args.checkpoint is not None:
            p.error("--checkpoint cannot be used with --study (the study trains its own models)")
        if args.steps is None:
            args.steps = 300
        if any(h < 1 for h in args.histories) or any(t not in (16, 32) for t in args.horizons):
            p.error("--histories must be >= 1 and --horizons 16 or 32")
    else:
        if args.steps is not None or args.histories != list(STUDY_HISTORIES) or args.horizons != list(STUDY_HORIZONS) or args.curve:
            p.error("--steps, --histories, --horizons and --curve need --study")
        if args.checkpoint is not None and not args.checkpoint.exists():
            p.error(f"--checkpoint {args.checkpoint}: no such file")
    if args.study and (args.sampler is not None or args.nfe is not None):
        p.error("--sampler and --nfe are for one checkpoint, not --study")
    if args.sampler in ("midpoint", "heun") and args.nfe is not None and args.nfe % 2:
        p.error(f"--sampler {args.sampler} takes 2 network evaluations per step: --nfe must be even (got {args.nfe})")
    if args.dataset is not None and not args.dataset.exists():
        p.error(f"--dataset {args.dataset}: no such folder")
