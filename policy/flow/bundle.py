"""Reproduce the bundled checkpoint ``policy/checkpoints/expression_small.pt`` (SYNTHETIC training data).

    python -m policy.flow.bundle [--out policy/checkpoints/expression_small.pt] [--backbone unet|transformer]
        [--max-steps N] [--warmup-steps W] [--threads T]
    python -m policy.flow.bundle --slim out/.../last.pt [--out ...]   # slim a `teleop-rt train` checkpoint instead

Steps: write the synthetic demonstrations of all seven moods
(:func:`policy.flow.synthetic_demo.generate`, seed 0) into a temporary
folder, train the default small network of ``--backbone`` with the project's
own :func:`policy.flow.train.train` for at most ``--max-steps`` optimiser
steps (sized for minutes on a 2-core CPU), then write a *slim* checkpoint:
the same format (:data:`policy.flow.train.CHECKPOINT_FORMAT`, loadable by
:func:`policy.flow.train.load_policy` / ``ChunkPolicy.load``) with the EMA
weights only (``model`` is the same tensors; no optimiser / scheduler
state, so it cannot be resumed), the losses and the dataset fingerprint.

The result is a pipeline check that makes ``teleop-rt demo --autonomous``
work on a fresh install, not a good expression policy: the data are
hand-written caricatures and the training is short.

The bundled file (issue #17): the transformer backbone predicting the clean
chunk (``prediction="sample"``), 1500 steps, lr 1e-3, 500 warm-up steps, 1
thread, seed 0 -- the defaults below -- on the demonstrator with the moving
face. It was made with the same recipe through the CLI, ``nice -n 10
python -m teleop_rt train DATA --backbone transformer --lr 1e-3 --epochs 1000
--max-steps 1500 --threads 1 --seed 0 --prediction sample`` on ``python -m
policy.flow.synthetic_demo DATA --episodes-per-mood 3 --seconds 60 --seed 0``,
then ``--slim``; its provenance is stored under ``bundle`` in the file
(``docs/policy.md``, "Bundled checkpoint").
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch

from policy.flow.config import TransformerConfig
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


def info_of(checkpoint: Path, data: str, **extra: object) -> dict[str, object]:
    """The ``bundle`` provenance of a training checkpoint (its recorded training settings and losses)."""
    ck = read_checkpoint(checkpoint)
    tc = ck["train_config"]
    pc = ck["policy_config"]
    info: dict[str, object] = {
        "data": data,
        "backbone": pc.get("backbone", "unet") if isinstance(pc, dict) else "unet",
        "prediction": pc.get("prediction", "velocity") if isinstance(pc, dict) else "velocity",
        "chunk_basis": pc.get("chunk_basis", "time") if isinstance(pc, dict) else "time",
        "steps": ck["step"],
        "epochs": ck["epoch"],
        "lr": tc.get("lr"),
        "warmup_steps": tc.get("warmup_steps"),
        "batch_size": tc.get("batch_size"),
        "seed": tc.get("seed"),
        "threads": tc.get("threads"),
        "first_loss": ck["train_losses"][0] if ck["train_losses"] else None,
        "final_loss": ck["train_losses"][-1] if ck["train_losses"] else None,
        "final_val_loss": ck["val_losses"][-1][1] if ck["val_losses"] else None,
        "torch": torch.__version__,
    }
    info.update(extra)
    return info


def build(
    out: Path,
    *,
    episodes_per_mood: int = 3,
    seconds: float = 60.0,
    epochs: int = 1000,
    max_steps: int = 1500,
    threads: int = 1,
    seed: int = 0,
    backbone: str = "transformer",
    warmup_steps: int = 500,
    prediction: str = "sample",
    chunk_basis: str = "time",
    dct_power: float = 1.0,
) -> dict[str, object]:
    """Generate, train, slim; returns what was done (also stored in the checkpoint under ``bundle``)."""
    with tempfile.TemporaryDirectory(prefix="teleop-rt-bundle-") as tmp:
        data = Path(tmp) / "synthetic"
        t0 = time.monotonic()
        generate(data, episodes_per_mood=episodes_per_mood, seconds=seconds, seed=seed)
        t_gen = time.monotonic() - t0
        cfg = TrainConfig(
            dataset=str(data),
            out_dir=str(Path(tmp) / "train"),
            policy=policy_config(backbone, prediction, chunk_basis, dct_power),
            epochs=epochs,
            max_steps=max_steps,
            threads=threads,
            seed=seed,
            val_every=10,
            checkpoint_every=10_000,
            lr=1e-3,
            warmup_steps=warmup_steps,
        )
        r = train(cfg)
        info: dict[str, object] = {
            "data": f"SYNTHETIC (policy.flow.synthetic_demo.generate, {episodes_per_mood} episode(s) x 7 moods x {seconds:g} s, seed {seed})",
            "backbone": backbone,
            "prediction": prediction,
            "chunk_basis": chunk_basis,
            "dct_power": dct_power,
            "warmup_steps": warmup_steps,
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


def policy_config(backbone: str, prediction: str = "velocity", chunk_basis: str = "time", dct_power: float = 1.0) -> PolicyConfig:
    """The default network of ``backbone`` (``"unet"`` or ``"transformer"``) predicting ``prediction`` in ``chunk_basis``."""
    if backbone == "transformer":
        return PolicyConfig(
            backbone="transformer", transformer=TransformerConfig(), prediction=prediction, chunk_basis=chunk_basis, dct_power=dct_power
        )
    if backbone != "unet":
        raise ValueError(f"unknown backbone {backbone!r}")
    return PolicyConfig(prediction=prediction, chunk_basis=chunk_basis, dct_power=dct_power)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m policy.flow.bundle", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=BUNDLED)
    p.add_argument("--episodes-per-mood", type=int, default=3)
    p.add_argument("--seconds", type=float, default=60.0, help="length of each synthetic episode")
    p.add_argument("--epochs", type=int, default=1000)
    p.add_argument("--max-steps", type=int, default=1500, help="optimiser steps (the bound that applies on a 2-core CPU)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--backbone", choices=("unet", "transformer"), default="transformer")
    p.add_argument("--warmup-steps", type=int, default=500)
    p.add_argument(
        "--prediction", choices=("velocity", "sample"), default="sample", help="what the network outputs (default sample: issue #17)"
    )
    p.add_argument("--chunk-basis", choices=("time", "dct"), default="time", help="what the flow runs on (docs/policy.md)")
    p.add_argument("--dct-power", type=float, default=1.0, help="with --chunk-basis dct: divide each coefficient by std ** P")
    p.add_argument(
        "--slim",
        type=Path,
        default=None,
        metavar="CHECKPOINT",
        help="slim this training checkpoint (e.g. `teleop-rt train`'s last.pt) instead of training",
    )
    p.add_argument("--note", action="append", default=[], metavar="KEY=VALUE", help="with --slim: extra provenance recorded under `bundle`")
    a = p.parse_args(argv)
    if a.slim is not None:
        data = (
            f"SYNTHETIC (policy.flow.synthetic_demo.generate, {a.episodes_per_mood} episode(s) x 7 moods x {a.seconds:g} s, seed {a.seed})"
        )
        notes = dict(n.split("=", 1) for n in a.note)
        info = info_of(a.slim, data, **notes)
        slim(a.slim, a.out, info)
        info["bytes"] = a.out.stat().st_size
        print(json.dumps(info, indent=2))
        print(f"wrote {a.out}")
        return 0
    info = build(
        a.out,
        episodes_per_mood=a.episodes_per_mood,
        seconds=a.seconds,
        epochs=a.epochs,
        max_steps=a.max_steps,
        threads=a.threads,
        seed=a.seed,
        backbone=a.backbone,
        warmup_steps=a.warmup_steps,
        prediction=a.prediction,
        chunk_basis=a.chunk_basis,
        dct_power=a.dct_power,
    )
    print(json.dumps(info, indent=2))
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
