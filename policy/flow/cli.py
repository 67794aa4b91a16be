"""``teleop-rt train``.

Registered by ``teleop_rt/cli.py`` with ``register(sub)``; its benchmark,
``teleop-rt measure policy``, is :mod:`teleop_rt.measure.policy_stage`.
Handlers return the exit code: 0 ok, 2 refused input (no dataset, bad checkpoint).
"""

from __future__ import annotations

import argparse
import sys
from contextlib import AbstractContextManager, nullcontext
from pathlib import Path
from typing import Any

from kinematics.support.progress import ProgressCallback, no_progress
from policy.flow.config import BACKBONES, TransformerConfig, UNetConfig


def _cmd_train(args: argparse.Namespace) -> int:
    from policy.flow.errors import PolicyError
    from policy.flow.matching import PolicyConfig
    from policy.flow.train import TrainConfig, train

    try:  # sizes / options that do not go together (e.g. --dct-power without --chunk-basis dct): a clear error, exit 2
        unet = UNetConfig(down_dims=tuple(args.down_dims), kernel_size=args.kernel)
        tf = TransformerConfig(d_model=args.d_model, n_layers=args.layers, n_heads=args.heads, dropout=args.dropout)
        pc = PolicyConfig(
            history=args.history,
            horizon=args.horizon,
            n_action_steps=args.action_steps,
            unet=unet,
            backbone=args.backbone,
            transformer=tf if args.backbone == "transformer" else None,
            prediction=args.prediction,
            sampler=args.sampler,
            chunk_basis=args.chunk_basis,
            dct_power=args.dct_power,
        )
    except ValueError as exc:
        print(f"teleop-rt: error: {exc}", file=sys.stderr)
        return 2
    cfg = TrainConfig(
        dataset=str(args.dataset),
        out_dir=str(args.out),
        policy=pc,
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        seed=args.seed,
        max_steps=args.max_steps,
        threads=args.threads,
        resume=args.resume,
        val_every=args.val_every,
    )
    try:
        with _progress(args, "train", "step") as progress:
            r = train(cfg, progress=progress)
    except PolicyError as exc:
        print(f"teleop-rt: error: {exc}", file=sys.stderr)
        return 2
    val = f", val {r.val_losses[-1][1]:.4f}" if r.val_losses else ""
    print(
        f"{r.checkpoint}: {r.epochs} epoch(s), {r.steps} step(s), loss {r.train_losses[0]:.4f} -> {r.train_losses[-1]:.4f}{val}, {r.seconds:.1f} s"
    )
    return 0


def _progress(args: argparse.Namespace, label: str, unit: str) -> AbstractContextManager[ProgressCallback]:
    """The renderer teleop_rt's CLI injected (``args.make_progress``, honouring ``--quiet``); none when run on its own."""
    make = getattr(args, "make_progress", None)
    if make is None:
        return nullcontext(no_progress)
    return make(label, quiet=bool(getattr(args, "quiet", False)), unit=unit)


def register(subparsers: Any) -> None:
    """Add ``train`` to the ``teleop-rt`` subcommands (its benchmark, ``measure policy``, is teleop_rt's)."""
    d = UNetConfig()
    dt = TransformerConfig()
    t = subparsers.add_parser("train", help="train the flow-matching expression policy on a LeRobot dataset")
    t.add_argument("dataset", type=Path)
    t.add_argument("--out", type=Path, required=True, help="checkpoint folder (last.pt)")
    t.add_argument("--history", type=int, default=2, choices=[1, 2, 4, 16])
    t.add_argument("--horizon", type=int, default=16, choices=[16, 32], help="Tp")
    t.add_argument("--action-steps", type=int, default=8, help="Ta")
    t.add_argument("--epochs", type=int, default=100)
    t.add_argument("--batch-size", type=int, default=256)
    t.add_argument("--lr", type=float, default=1e-4)
    t.add_argument("--max-steps", type=int, default=None)
    t.add_argument("--val-every", type=int, default=10)
    t.add_argument("--down-dims", type=int, nargs="+", default=list(d.down_dims))
    t.add_argument("--kernel", type=int, default=d.kernel_size)
    t.add_argument("--backbone", default="unet", choices=list(BACKBONES), help="velocity network (default unet)")
    t.add_argument("--d-model", type=int, default=dt.d_model, help="transformer token width")
    t.add_argument("--layers", type=int, default=dt.n_layers, help="transformer blocks")
    t.add_argument("--heads", type=int, default=dt.n_heads, help="transformer attention heads")
    t.add_argument("--dropout", type=float, default=dt.dropout, help="transformer dropout")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--threads", type=int, default=None)
    t.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    t.add_argument(
        "--prediction",
        default="velocity",
        choices=["velocity", "sample"],
        help="what the network outputs: the flow velocity (default, the paper's) or the clean chunk (docs/policy.md, Smoothness)",
    )
    t.add_argument(
        "--chunk-basis",
        default="time",
        choices=["time", "dct"],
        help="what the flow runs on: the chunk step by step (default) or its standardised temporal DCT coefficients (docs/policy.md)",
    )
    t.add_argument(
        "--dct-power", type=float, default=1.0, help="with --chunk-basis dct: divide each coefficient by std ** P (default 1; 0 < P <= 1)"
    )
    t.add_argument(
        "--sampler",
        default="euler",
        choices=["euler", "midpoint", "heun"],
        help="integrator stored as the checkpoint's default (default euler)",
    )
    t.set_defaults(func=_cmd_train)


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry without the runtime: ``python -m policy.flow.cli train ...``."""
    p = argparse.ArgumentParser(prog="python -m policy.flow.cli")
    sub = p.add_subparsers(dest="command", required=True)
    register(sub)
    args = p.parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())
