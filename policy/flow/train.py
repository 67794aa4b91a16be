"""Training the flow-matching policy: AdamW, warm-up + cosine decay, EMA weights, validation, resumable checkpoints.

Defaults follow the paper (batch 256, learning rate 1e-4) and Diffusion
Policy (AdamW betas (0.95, 0.999), weight decay 1e-6, 500 warm-up steps,
EMA). The checkpoint (:func:`save_checkpoint`, one ``torch.save`` dict,
written atomically) carries the policy config, the EMA and the raw weights
(normalisation statistics are buffers of both), optimiser and scheduler
state, the RNG state, the step / epoch, the losses so far and the dataset's
fingerprint; :func:`train` with ``resume=True`` continues from
``out_dir/last.pt`` and refuses a checkpoint for another dataset or policy
config. Inference loads the EMA weights (:func:`load_policy`).
"""

from __future__ import annotations

import copy
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch

from kinematics.support.progress import ProgressCallback, no_progress
from policy.flow.data import WindowSet, dataset_fingerprint, load_episodes
from policy.flow.errors import CheckpointError, TrainError
from policy.flow.matching import FlowPolicy, PolicyConfig

CHECKPOINT_FORMAT = "teleop-rt/flow-policy/1"


@dataclass(frozen=True)
class TrainConfig:
    """What :func:`train` does.

    Attributes:
        dataset: LeRobot dataset folder.
        out_dir: where ``last.pt`` (every ``checkpoint_every`` epochs and at the end) goes.
        policy: model / chunking sizes.
        epochs: passes over the training windows (the paper: 3000 on ~70 k frames).
        max_steps: stop after this many optimiser steps (None: no limit).
        warmup_steps: linear warm-up; then cosine decay to 0 over the remaining planned steps.
        ema_decay: upper bound of the EMA decay (warm-up ``(1 + step) / (10 + step)`` below it).
        val_fraction: tail of every episode held out for validation (0: none).
        val_every: epochs between validation losses (also at the last epoch).
        threads: torch CPU threads (None: leave as is).
    """

    dataset: str
    out_dir: str
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    epochs: int = 100
    batch_size: int = 256
    lr: float = 1e-4
    weight_decay: float = 1e-6
    betas: tuple[float, float] = (0.95, 0.999)
    warmup_steps: int = 500
    ema_decay: float = 0.999
    val_fraction: float = 0.1
    val_every: int = 10
    checkpoint_every: int = 50
    seed: int = 0
    max_steps: int | None = None
    threads: int | None = None
    resume: bool = False


@dataclass(frozen=True)
class TrainResult:
    checkpoint: Path
    epochs: int
    steps: int
    train_losses: list[float]  # mean loss of each epoch (resumed runs include the earlier ones)
    val_losses: list[tuple[int, float]]  # (epoch, EMA-model validation loss)
    fingerprint: str
    seconds: float


def lr_factor(step: int, warmup: int, total: int) -> float:
    """Linear warm-up to 1 over ``warmup`` steps, then cosine decay to 0 at ``total``."""
    if step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return 0.5 * (1.0 + math.cos(math.pi * progress))


def save_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, tmp)
    with open(tmp, "rb") as fh:
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """The checkpoint dict. Raises CheckpointError: missing, unreadable, or not this format."""
    p = Path(path)
    if not p.exists():
        raise CheckpointError(f"{p}: no such checkpoint")
    try:
        ck = torch.load(p, map_location="cpu", weights_only=False)
    except Exception as exc:  # noqa: BLE001 - torch raises many kinds on corrupt files
        raise CheckpointError(f"{p}: unreadable checkpoint ({exc})") from None
    if not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{p}: not a {CHECKPOINT_FORMAT} checkpoint")
    return ck


def load_policy(path: str | Path, ema: bool = True) -> FlowPolicy:
    """The policy of a checkpoint (EMA weights by default), in eval mode."""
    ck = read_checkpoint(path)
    policy = FlowPolicy(PolicyConfig.from_dict(ck["policy_config"]))
    policy.load_state_dict(ck["ema" if ema else "model"])
    return policy.eval()


@torch.no_grad()
def _ema_update(ema: FlowPolicy, model: FlowPolicy, decay: float) -> None:
    for pe, pm in zip(ema.parameters(), model.parameters()):
        pe.mul_(decay).add_(pm.detach(), alpha=1.0 - decay)
    for be, bm in zip(ema.buffers(), model.buffers()):
        be.copy_(bm)


@torch.no_grad()
def _val_loss(policy: FlowPolicy, windows: WindowSet, batch_size: int, seed: int) -> float:
    n = windows.size("val")
    if n == 0:
        return float("nan")
    g = torch.Generator().manual_seed(seed)  # the same noise every validation: comparable numbers
    total = 0.0
    for i in range(0, n, batch_size):
        idx = torch.arange(i, min(n, i + batch_size))
        mood, obs, act = windows.batch(idx, "val")
        total += float(policy.loss(mood, obs, act, g)) * len(idx)
    return total / n


def train(config: TrainConfig, progress: ProgressCallback = no_progress) -> TrainResult:
    """Train (or resume) a policy on ``config.dataset``; returns the losses and the checkpoint path.

    ``progress``: called after every step with (step, total steps, epoch, loss, val_loss once there is one).

    Raises:
        TrainError: empty dataset, no training windows, or (resume) a checkpoint for another dataset / policy config.
    """
    t_start = time.monotonic()
    if config.threads:
        torch.set_num_threads(config.threads)
    fingerprint = dataset_fingerprint(config.dataset) if Path(config.dataset).exists() else ""
    episodes = load_episodes(config.dataset)
    pc = config.policy
    windows = WindowSet(episodes, pc.history, pc.horizon, config.val_fraction)
    n_train = windows.size("train")
    if n_train == 0:
        raise TrainError(f"{config.dataset}: no training windows (episodes shorter than the horizon {pc.horizon}?)")
    torch.manual_seed(config.seed)
    model = FlowPolicy(pc)
    model.fit_normalisers(windows.obs, windows.actions, windows.batch(torch.arange(n_train))[2])
    ema = copy.deepcopy(model).eval()
    for p in ema.parameters():
        p.requires_grad_(False)
    opt = torch.optim.AdamW(model.parameters(), lr=config.lr, betas=config.betas, weight_decay=config.weight_decay)
    steps_per_epoch = math.ceil(n_train / config.batch_size)
    total_steps = config.epochs * steps_per_epoch if config.max_steps is None else min(config.max_steps, config.epochs * steps_per_epoch)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, config.warmup_steps, total_steps))
    gen = torch.Generator().manual_seed(config.seed)
    step, epoch0 = 0, 0
    train_losses: list[float] = []
    val_losses: list[tuple[int, float]] = []
    ckpt = Path(config.out_dir) / "last.pt"

    if config.resume and ckpt.exists():
        ck = read_checkpoint(ckpt)
        if ck["fingerprint"] != fingerprint:
            raise TrainError(f"{ckpt}: trained on another dataset (fingerprint {ck['fingerprint'][:12]} != {fingerprint[:12]})")
        if ck["policy_config"] != pc.as_dict():
            raise TrainError(f"{ckpt}: another policy config {ck['policy_config']}")
        model.load_state_dict(ck["model"])
        ema.load_state_dict(ck["ema"])
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        gen.set_state(ck["generator"])
        step, epoch0 = ck["step"], ck["epoch"]
        train_losses, val_losses = list(ck["train_losses"]), [(int(e), float(v)) for e, v in ck["val_losses"]]

    def payload(epoch: int) -> dict[str, Any]:
        tc = asdict(config)
        tc["policy"] = pc.as_dict()
        return {
            "format": CHECKPOINT_FORMAT,
            "policy_config": pc.as_dict(),
            "train_config": tc,
            "model": model.state_dict(),
            "ema": ema.state_dict(),
            "optimizer": opt.state_dict(),
            "scheduler": sched.state_dict(),
            "generator": gen.get_state(),
            "step": step,
            "epoch": epoch,
            "train_losses": train_losses,
            "val_losses": val_losses,
            "fingerprint": fingerprint,
        }

    epoch = epoch0
    for epoch in range(epoch0 + 1, config.epochs + 1):
        if config.max_steps is not None and step >= config.max_steps:
            epoch -= 1
            break
        model.train()
        perm = torch.randperm(n_train, generator=gen)
        total, count = 0.0, 0
        for i in range(0, n_train, config.batch_size):
            if config.max_steps is not None and step >= config.max_steps:
                break
            idx = perm[i : i + config.batch_size]
            mood, obs, act = windows.batch(idx)
            loss = model.loss(mood, obs, act, gen)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            step += 1
            _ema_update(ema, model, min(config.ema_decay, (1 + step) / (10 + step)))
            total += float(loss.detach()) * len(idx)
            count += len(idx)
            progress(step, total_steps, epoch=epoch, loss=float(loss.detach()), **({"val_loss": val_losses[-1][1]} if val_losses else {}))
        train_losses.append(total / max(1, count))
        if epoch % config.val_every == 0 or epoch == config.epochs:
            val_losses.append((epoch, _val_loss(ema, windows, config.batch_size, config.seed)))
            progress(step, total_steps, epoch=epoch, loss=train_losses[-1], val_loss=val_losses[-1][1])
        if epoch % config.checkpoint_every == 0:
            save_checkpoint(ckpt, payload(epoch))
    save_checkpoint(ckpt, payload(epoch))
    return TrainResult(ckpt, epoch, step, train_losses, val_losses, fingerprint, time.monotonic() - t_start)
