"""Reproduce the bundled checkpoint ``policy/checkpoints/expression_small.pt`` (SYNTHETIC training data).

    python -m policy.flow.bundle [--out policy/checkpoints/expression_small.pt] [--seconds-budget 220]

Steps: write the synthetic demonstrations of all seven moods
(:func:`policy.flow.synthetic_demo.generate`, seed 0) into a temporary
folder, train the default small network with the project's own
:func:`policy.flow.train.train` for at most ``--max-steps`` optimiser steps
(sized for a few minutes on a 2-core CPU), then write a *slim* checkpoint:
the same format (:data:`policy.flow.train.CHECKPOINT_FORMAT`, loadable by
:func:`policy.flow.train.load_policy` / ``ChunkPolicy.load``) with the EMA
weights only (``model`` is the same tensors; no optimiser / scheduler
state, so it cannot be resumed), the losses and the dataset fingerprint.

The result is a pipeline check that makes ``teleop-rt demo --autonomous``
work on a fresh install, not a good expression policy: the data are
hand-written caricatures and the training is short.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch

from policy.flow.matching import PolicyConfig
from policy.flow.synthetic_demo import generate
from policy.flow.train import CHECKPOINT_FORMAT, TrainConfig, read_checkpoint, save_checkpoint, train

#: Where the bundled checkpoint lives (packaged via pyproject's package-data).
BUNDLED = Path(__file__).resolve().parent.parent / "checkpoints" / "expression_small.pt"


def bundled_checkpoint() -> Path:
    """Path of the bundled checkpoint. Raises FileNotFoundError (with the command that makes it) if absent."""
    if not BUNDLED.exists():
        raise FileNotFoundError(f"{BUNDLED}: no bundled checkpoint; make it with `python -m policy.flow.bundle`")
    return BUNDLED


def slim(checkpoint: Path, out: Path, extra: dict[str, object]) -> None:
    """Write the inference-only copy of a training checkpoint."""
    ck = read_checkpoint(checkpoint)
    ema = ck["ema"]
    save_checkpoint(
        out,
        {
            "format": CHECKPOINT_FORMAT,
            "policy_config": ck["policy_config"],
            "train_config": ck["train_config"],
            "ema": ema,
            "model": ema,  # same tensors (stored once): the raw weights are not kept
            "step": ck["step"],
            "epoch": ck["epoch"],
            "train_losses": ck["train_losses"],
            "val_losses": ck["val_losses"],
            "fingerprint": ck["fingerprint"],
            "bundle": extra,
        },
    )


def build(out: Path, *, episodes_per_mood: int = 3, seconds: float = 60.0, epochs: int = 400, max_steps: int = 1500, threads: int = 2, seed: int = 0) -> dict[str, object]:
    """Generate, train, slim; returns what was done (also stored in the checkpoint under ``bundle``)."""
    with tempfile.TemporaryDirectory(prefix="teleop-rt-bundle-") as tmp:
        data = Path(tmp) / "synthetic"
        t0 = time.monotonic()
        generate(data, episodes_per_mood=episodes_per_mood, seconds=seconds, seed=seed)
        t_gen = time.monotonic() - t0
        cfg = TrainConfig(
            dataset=str(data), out_dir=str(Path(tmp) / "train"), policy=PolicyConfig(), epochs=epochs, max_steps=max_steps,
            threads=threads, seed=seed, val_every=10, checkpoint_every=10_000, lr=1e-3, warmup_steps=100,
        )
        r = train(cfg)
        info: dict[str, object] = {
            "data": f"SYNTHETIC (policy.flow.synthetic_demo.generate, {episodes_per_mood} episode(s) x 7 moods x {seconds:g} s, seed {seed})",
            "generate_s": round(t_gen, 1),
            "train_s": round(r.seconds, 1),
            "steps": r.steps,
            "epochs": r.epochs,
            "lr": cfg.lr,
            "first_loss": r.train_losses[0],
            "final_loss": r.train_losses[-1],
            "final_val_loss": r.val_losses[-1][1] if r.val_losses else None,
            "torch": torch.__version__,
            "threads": threads,
        }
        slim(r.checkpoint, out, info)
    info["bytes"] = out.stat().st_size
    return info


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m policy.flow.bundle", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=BUNDLED)
    p.add_argument("--episodes-per-mood", type=int, default=3)
    p.add_argument("--seconds", type=float, default=60.0, help="length of each synthetic episode")
    p.add_argument("--epochs", type=int, default=400)
    p.add_argument("--max-steps", type=int, default=1500, help="optimiser steps (the bound that applies on a 2-core CPU)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    info = build(a.out, episodes_per_mood=a.episodes_per_mood, seconds=a.seconds, epochs=a.epochs, max_steps=a.max_steps, threads=a.threads, seed=a.seed)
    print(json.dumps(info, indent=2))
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
