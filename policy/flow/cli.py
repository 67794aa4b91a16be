"""``teleop-rt train`` and ``teleop-rt measure policy``.

Registered by ``teleop_rt/cli.py`` with ``register(sub, stages)`` (its
subcommands and its ``measure`` stages). Handlers return the exit code: 0 ok,
2 refused input (no dataset, bad checkpoint).
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from policy.flow.config import BACKBONES, REFERENCE_UNET, TransformerConfig, UNetConfig

BUDGET_MS = 10.0  # DESIGN.md: one chunk, Tp=32, 10 Euler steps, on CPU


def _cmd_train(args: argparse.Namespace) -> int:
    from policy.flow.errors import PolicyError
    from policy.flow.matching import PolicyConfig
    from policy.flow.train import TrainConfig, train

    unet = UNetConfig(down_dims=tuple(args.down_dims), kernel_size=args.kernel)
    tf = TransformerConfig(d_model=args.d_model, n_layers=args.layers, n_heads=args.heads, dropout=args.dropout)
    pc = PolicyConfig(
        history=args.history, horizon=args.horizon, n_action_steps=args.action_steps, unet=unet, backbone=args.backbone,
        transformer=tf if args.backbone == "transformer" else None, prediction=args.prediction, sampler=args.sampler,
    )
    cfg = TrainConfig(
        dataset=str(args.dataset), out_dir=str(args.out), policy=pc, epochs=args.epochs, batch_size=args.batch_size, lr=args.lr,
        seed=args.seed, max_steps=args.max_steps, threads=args.threads, resume=args.resume, val_every=args.val_every,
    )
    try:
        r = train(cfg)
    except PolicyError as exc:
        print(f"teleop-rt: error: {exc}", file=sys.stderr)
        return 2
    val = f", val {r.val_losses[-1][1]:.4f}" if r.val_losses else ""
    print(f"{r.checkpoint}: {r.epochs} epoch(s), {r.steps} step(s), loss {r.train_losses[0]:.4f} -> {r.train_losses[-1]:.4f}{val}, {r.seconds:.1f} s")
    return 0


def _policy_config(net: UNetConfig | TransformerConfig, **kw: Any) -> Any:
    from policy.flow.matching import PolicyConfig

    if isinstance(net, TransformerConfig):
        return PolicyConfig(backbone="transformer", transformer=net, **kw)
    return PolicyConfig(unet=net, **kw)


def _timing_policy(net: UNetConfig | TransformerConfig, horizon: int, steps: int, history: int) -> Any:
    from policy.flow.matching import FlowPolicy

    return FlowPolicy(_policy_config(net, history=history, horizon=horizon, n_action_steps=min(8, horizon), steps=steps)).eval()


def time_chunks(unet: UNetConfig | TransformerConfig, horizon: int, steps: int, repeats: int, history: int = 2, threads: int = 1) -> list[float]:
    """Milliseconds per chunk (B=1) of the eager sampler of a freshly initialised policy of this size (weights do not change the cost).

    ``unet``: the network's sizes; a :class:`TransformerConfig` times the transformer backbone.
    """
    return time_chunk_paths(unet, horizon, steps, repeats, history, threads, fast=False).eager


@dataclass(frozen=True)
class ChunkTimes:
    """Interleaved per-chunk times (ms) of the eager sampler and the real-time one (``fast`` is None where it could not be built)."""

    eager: list[float]
    fast: list[float] | None
    build_seconds: float | None  # FastSampler build (trace + self-check + warm-up)
    max_error: float | None  # its self-check's relative difference from eager
    error: str | None  # why it could not be built

    @property
    def runtime(self) -> list[float]:
        """The times of the path ``ChunkPolicy`` uses (the fast one, or eager where it fell back)."""
        return self.fast if self.fast is not None else self.eager


def time_chunk_paths(
    net: UNetConfig | TransformerConfig, horizon: int, steps: int, repeats: int, history: int = 2, threads: int = 1, fast: bool = True
) -> ChunkTimes:
    """Eager and fast sampling of one policy, timed alternately in the same run (the order flips every repeat), so a
    shared, noisy CPU slows both alike and their ratio stays fair. 3 untimed warm-up chunks of each first."""
    import torch

    from policy.flow.matching import FastPathError, FastSampler

    torch.set_num_threads(threads)
    policy = _timing_policy(net, horizon, steps, history)
    sampler: FastSampler | None = None
    error = None
    if fast:
        try:
            sampler = FastSampler(policy, steps)
        except FastPathError as exc:
            error = str(exc)
    mood = torch.tensor([0])
    obs = torch.randn(1, history, policy.config.obs_dim)
    gen = torch.Generator().manual_seed(0)
    runs: list[tuple[str, Any]] = [("eager", lambda: policy.sample(mood, obs, steps, gen))]
    if sampler is not None:
        runs.append(("fast", lambda: sampler.sample(mood, obs, gen)))
    out: dict[str, list[float]] = {name: [] for name, _ in runs}
    with torch.inference_mode():
        for _ in range(min(3, repeats)):
            for _, run in runs:
                run()
        for i in range(repeats):
            for name, run in runs if i % 2 == 0 else runs[::-1]:
                t0 = time.perf_counter()
                run()
                out[name].append((time.perf_counter() - t0) * 1e3)
    return ChunkTimes(
        out["eager"], out.get("fast"), sampler.build_seconds if sampler else None, sampler.max_error if sampler else None, error
    )


def measure_policy(
    repeats: int = 50, reference_repeats: int = 5, threads: int = 1, unet: UNetConfig | None = None, transformer: TransformerConfig | None = None
) -> Any:
    """The ``measure policy`` report.

    Figures ``chunk_tp{16,32}_steps{1,2,5,10}`` (our U-Net) and ``transformer_chunk_tp32_steps10`` time the path the
    runtime uses (``ChunkPolicy``: the real-time :class:`~policy.flow.matching.FastSampler`, or eager where it cannot be
    built); beside each, the eager sampler of the same network in the same run (baselines ``eager_chunk_...`` /
    ``transformer_eager_chunk_tp32_steps10``, interleaved, with their ratio), and the reference-size network (eager) at
    Tp 32 / 10 steps. The budget ``chunk_tp32_steps10`` (median and p99) is checked on the runtime path.
    """
    import torch

    from teleop_rt.measure.report import Figure, StageReport

    ours = unet or UNetConfig()
    ref = UNetConfig(**REFERENCE_UNET)
    report = StageReport("policy")
    builds: list[float] = []
    errors: list[float] = []
    fell_back: list[str] = []

    def add(name: str, eager_name: str, times: ChunkTimes) -> None:
        report.figures[name] = Figure.of(times.runtime, "ms")
        report.baselines[eager_name] = Figure.of(times.eager, "ms")
        report.add_ratio(name, eager_name)
        if times.fast is None:
            fell_back.append(f"{name} ({times.error})")
        else:
            builds.append(float(times.build_seconds or 0.0))
            errors.append(float(times.max_error or 0.0))

    for horizon in (16, 32):
        for steps in (1, 2, 5, 10):
            add(f"chunk_tp{horizon}_steps{steps}", f"eager_chunk_tp{horizon}_steps{steps}", time_chunk_paths(ours, horizon, steps, repeats, threads=threads))
    tf = transformer or TransformerConfig()
    add("transformer_chunk_tp32_steps10", "transformer_eager_chunk_tp32_steps10", time_chunk_paths(tf, 32, 10, repeats, threads=threads))
    report.baselines["reference_chunk_tp32_steps10"] = Figure.of(time_chunks(ref, 32, 10, reference_repeats, threads=threads), "ms")
    report.add_ratio("chunk_tp32_steps10", "reference_chunk_tp32_steps10")
    report.add_budget("chunk_tp32_steps10", "median", BUDGET_MS)
    report.add_budget("chunk_tp32_steps10", "p99", BUDGET_MS)
    from policy.flow.matching import FlowPolicy

    n_ours = FlowPolicy(_policy_config(ours)).net.n_params()
    n_tf = FlowPolicy(_policy_config(tf)).net.n_params()
    n_ref = FlowPolicy(_policy_config(ref)).net.n_params()
    report.notes.append(f"ours: down_dims {ours.down_dims}, kernel {ours.kernel_size}, {n_ours / 1e6:.2f} M params; reference: down_dims {ref.down_dims}, {n_ref / 1e6:.1f} M params (eager sampler)")
    report.notes.append(
        f"transformer: d_model {tf.d_model}, {tf.n_layers} layers, {tf.n_heads} heads, {n_tf / 1e6:.2f} M params (adaLN modulation of all steps precomputed); "
        f"median transformer / U-Net at Tp 32, 10 steps: {report.figures['transformer_chunk_tp32_steps10'].median / report.figures['chunk_tp32_steps10'].median:.2f}"
    )
    if builds:
        report.notes.append(
            f"chunk_* figures: the real-time sampler (FastSampler: traced Euler loop); eager_* baselines: FlowPolicy.sample, interleaved in the same run; "
            f"build (trace + self-check + warm-up) {min(builds):.2f}-{max(builds):.2f} s, largest relative difference from eager {max(errors):.1e}"
        )
    if fell_back:
        report.notes.append("fast path unavailable, figure = eager sampler: " + "; ".join(fell_back))
    report.notes.append(f"batch 1, history 2, torch {torch.__version__}, {threads} CPU thread(s), FiLM of all steps precomputed")
    return report


def _cmd_measure(args: argparse.Namespace) -> int:
    unet = UNetConfig(down_dims=tuple(args.down_dims), kernel_size=args.kernel)
    tf = TransformerConfig(d_model=args.d_model, n_layers=args.layers, n_heads=args.heads)
    report = measure_policy(args.repeats, args.reference_repeats, args.threads, unet, tf)
    report.print()
    if args.json:
        report.write_json(args.json)
    return 0


def register(subparsers: Any, measure_stages: Any | None = None) -> None:
    """Add ``train`` to the ``teleop-rt`` subcommands and ``policy`` to its ``measure`` stages."""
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
        "--prediction", default="velocity", choices=["velocity", "sample"],
        help="what the network outputs: the flow velocity (default, the paper's) or the clean chunk (docs/policy.md, Smoothness)",
    )
    t.add_argument("--sampler", default="euler", choices=["euler", "midpoint", "heun"], help="integrator stored as the checkpoint's default (default euler)")
    t.set_defaults(func=_cmd_train)
    if measure_stages is not None:
        m = measure_stages.add_parser(
            "policy", help="time per action chunk on CPU (Tp 16/32 x 1/2/5/10 Euler steps; real-time sampler beside eager), the transformer backbone and the reference-size U-Net"
        )
        m.add_argument("--repeats", type=int, default=50)
        m.add_argument("--reference-repeats", type=int, default=5)
        m.add_argument("--threads", type=int, default=1)
        m.add_argument("--down-dims", type=int, nargs="+", default=list(d.down_dims))
        m.add_argument("--kernel", type=int, default=d.kernel_size)
        m.add_argument("--d-model", type=int, default=dt.d_model, help="transformer token width")
        m.add_argument("--layers", type=int, default=dt.n_layers, help="transformer blocks")
        m.add_argument("--heads", type=int, default=dt.n_heads, help="transformer attention heads")
        m.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")
        m.set_defaults(func=_cmd_measure)


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry until ``teleop_rt/cli.py`` registers these: ``python -m policy.flow.cli measure policy``."""
    p = argparse.ArgumentParser(prog="python -m policy.flow.cli")
    sub = p.add_subparsers(dest="command", required=True)
    measure = sub.add_parser("measure")
    register(sub, measure.add_subparsers(dest="stage", required=True))
    args = p.parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())
