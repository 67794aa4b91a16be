"""Per-feature statistics as LeRobot stores them: ``min``, ``max``, ``mean``, ``std``, ``count`` (per element)."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

STAT_KEYS = ("min", "max", "mean", "std", "count")


def column_stats(values: NDArray[Any]) -> dict[str, list[float]]:
    """Statistics of one feature's values (frames, dim) or (frames,); ``count`` holds ints."""
    x = np.asarray(values, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    return {
        "min": x.min(axis=0).tolist(),
        "max": x.max(axis=0).tolist(),
        "mean": x.mean(axis=0).tolist(),
        "std": x.std(axis=0).tolist(),
        "count": [int(x.shape[0])],
    }


def aggregate(per_episode: list[dict[str, dict[str, list[float]]]]) -> dict[str, dict[str, list[float]]]:
    """Combine episode statistics (pooled mean and variance, weighted by frame count)."""
    out: dict[str, dict[str, list[float]]] = {}
    if not per_episode:
        return out
    for key in per_episode[0]:
        eps = [s[key] for s in per_episode if key in s]
        n = np.array([e["count"][0] for e in eps], dtype=np.float64)
        means = np.array([e["mean"] for e in eps])
        vars_ = np.array([e["std"] for e in eps]) ** 2
        total = n.sum()
        mean = (n[:, None] * means).sum(axis=0) / total
        var = (n[:, None] * (vars_ + (means - mean) ** 2)).sum(axis=0) / total
        out[key] = {
            "min": np.min([e["min"] for e in eps], axis=0).tolist(),
            "max": np.max([e["max"] for e in eps], axis=0).tolist(),
            "mean": mean.tolist(),
            "std": np.sqrt(np.maximum(var, 0.0)).tolist(),
            "count": [int(total)],
        }
    return out
