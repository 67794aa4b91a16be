"""Open-loop chunk motion (issue #17): chunks conditioned on demonstrations' own histories against the demonstrated chunks.

No simulator and no closed loop: at every ``every``-th frame of each (held-out) demonstration episode, the policy
samples one chunk from that episode's own history and mood, and the chunk is compared with the demonstration's
actions at the same frames. Cheap (all chunks of one checkpoint in one batch), so recipes can be compared before a
closed-loop ``teleop-rt evaluate``. In the training demonstrations' std units (the policy's action normaliser):

* ``jerk_ratio``: mean |third difference| of the sampled chunks / the demonstrated chunks';
* ``hf_share`` / ``demo_hf_share``: share of the chunk's velocity energy above 2.5 Hz (per chunk, mean);
* ``rms``: RMS error of the sampled chunk to the demonstrated one;

each on ``body`` (head and hands, :data:`policy.flow.evaluate.DIMS`) and on ``all`` dimensions.

    python -m policy.flow.open_loop HELD_OUT_DATASET CHECKPOINT [CHECKPOINT ...] [--every 25] [--seeds 0 1]
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from policy.flow.data import Episode, load_episodes
from policy.flow.evaluate import DIMS, high_frequency_share, select
from policy.flow.matching import FlowPolicy

FPS = 10.0


def chunk_starts(episodes: Sequence[Episode], history: int, horizon: int, every: int) -> list[tuple[int, int]]:
    """(episode index, frame) of every chunk: frames ``history - 1, history - 1 + every, ...`` whose chunk fits the episode."""
    if every < 1:
        raise ValueError(f"every must be >= 1 (got {every})")
    return [(e, i) for e, ep in enumerate(episodes) for i in range(history - 1, len(ep.actions) - horizon + 1, every)]


@torch.no_grad()
def sample_open_loop(
    policy: FlowPolicy, episodes: Sequence[Episode], every: int = 25, seed: int = 0, steps: int | None = None, method: str | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(sampled, demonstrated) raw chunks (N, Tp, 38) at :func:`chunk_starts`, one batch, noise from ``seed``."""
    c = policy.config
    starts = chunk_starts(episodes, c.history, c.horizon, every)
    if not starts:
        raise ValueError(f"no chunk fits: the episodes are shorter than history + horizon ({c.history} + {c.horizon})")
    obs = torch.from_numpy(np.stack([episodes[e].obs[i - c.history + 1 : i + 1] for e, i in starts]))
    demo = np.stack([episodes[e].actions[i : i + c.horizon] for e, i in starts]).astype(np.float64)
    mood = torch.tensor([episodes[e].mood for e, _ in starts])
    g = torch.Generator().manual_seed(seed)
    out = policy.sample(mood, obs, steps, g, method).double().numpy()
    return out, demo


def motion_figures(policy: FlowPolicy, sampled: np.ndarray, demo: np.ndarray) -> dict[str, float]:
    """The module's figures of sampled vs demonstrated chunks (N, Tp, 38), in the policy's std units."""
    mean = policy.action_norm.mean.double().numpy()
    std = policy.action_norm.std.double().numpy()
    s, d = (sampled - mean) / std, (demo - mean) / std
    out: dict[str, float] = {}
    for dims in DIMS:
        ss, dd = select(s, dims), select(d, dims)
        js = float(np.abs(np.diff(ss, n=3, axis=1)).mean())
        jd = float(np.abs(np.diff(dd, n=3, axis=1)).mean())
        hs = float(np.nanmean([high_frequency_share(x, FPS) for x in ss]))
        hd = float(np.nanmean([high_frequency_share(x, FPS) for x in dd]))
        out[f"{dims}_jerk_ratio"] = js / jd if jd > 0 else float("nan")
        out[f"{dims}_hf_share"] = hs
        out[f"{dims}_demo_hf_share"] = hd
        out[f"{dims}_hf_ratio"] = hs / hd if hd > 0 else float("nan")
        out[f"{dims}_rms"] = float(np.sqrt(np.mean((ss - dd) ** 2)))
    return out


def evaluate_checkpoint(
    checkpoint: str | Path,
    episodes: Sequence[Episode],
    every: int,
    seeds: Sequence[int],
    steps: int | None = None,
    method: str | None = None,
) -> dict[str, float]:
    """:func:`motion_figures` of one checkpoint, averaged over the noise ``seeds``."""
    from policy.flow.train import load_policy

    policy = load_policy(checkpoint)
    runs = [motion_figures(policy, *sample_open_loop(policy, episodes, every, seed, steps, method)) for seed in seeds]
    return {k: float(np.mean([r[k] for r in runs])) for k in runs[0]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m policy.flow.open_loop", description=__doc__.split("\n\n")[0])
    p.add_argument("dataset", type=Path, help="demonstrations to condition on (held out from training)")
    p.add_argument("checkpoints", type=Path, nargs="+")
    p.add_argument("--every", type=int, default=25, help="frames between chunk starts (default 25: 2.5 s)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    p.add_argument("--nfe", type=int, default=None, help="network evaluations (default: the checkpoint's)")
    p.add_argument("--sampler", default=None, choices=["euler", "midpoint", "heun"])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", type=Path, default=None)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    episodes = load_episodes(a.dataset)
    rows = {str(c): evaluate_checkpoint(c, episodes, a.every, a.seeds, a.nfe, a.sampler) for c in a.checkpoints}
    keys = list(next(iter(rows.values())))
    print("| checkpoint | " + " | ".join(keys) + " |")
    print("|---" * (len(keys) + 1) + "|")
    for c, r in rows.items():
        print(f"| {c} | " + " | ".join(f"{r[k]:.3f}" for k in keys) + " |")
    if a.json is not None:
        a.json.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
