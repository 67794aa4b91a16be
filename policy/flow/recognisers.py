"""A second, independent mood recogniser: a small 1D-CNN over action windows (issue #17).

The logistic regression of :mod:`policy.flow.evaluate` sees hand-made window statistics; this one learns its own
features from the raw (standardised) window, on another window length (default 30 steps = 3 s against 20), so that no
single metric is what a policy gets tuned to. Like the other, it is trained on demonstration windows only.

Architecture: ``Conv1d(D, 32, 5) - GELU - Conv1d(32, 64, 5, stride 2) - GELU - Conv1d(64, 64, 3) - GELU``, then the
mean and the max over time side by side, ``Linear(128, n_classes)``. AdamW (lr 3e-3, weight decay 1e-2), batch 128,
a fixed number of epochs, cross-entropy; the input is the window with its mean over time removed and that mean beside
it as a second set of channels, so it reads both level and motion. Deterministic for a ``seed`` (its own generator; the
global RNG is untouched). CPU, single process: ~10-30 s for ~3 000 windows on the 2-core dev VM.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray
from torch import Tensor, nn

from kinematics.support.progress import ProgressCallback, no_progress
from policy.flow.evaluate import DIMS, FEATURES, FloatArray, MoodClassifier, confusion_matrix, per_class_accuracy, select, windows


class _Net(nn.Module):
    def __init__(self, dims: int, n_classes: int) -> None:
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv1d(2 * dims, 32, 5, padding=2), nn.GELU(),
            nn.Conv1d(32, 64, 5, stride=2, padding=2), nn.GELU(),
            nn.Conv1d(64, 64, 3, padding=1), nn.GELU(),
        )  # fmt: skip
        self.head = nn.Linear(128, n_classes)

    def forward(self, x: Tensor) -> Tensor:  # x: (B, W, D)
        level = x.mean(1, keepdim=True).expand_as(x)
        h = self.body(torch.cat([x - level, level], dim=2).transpose(1, 2))
        out: Tensor = self.head(torch.cat([h.mean(2), h.amax(2)], dim=1))
        return out


class CnnMoodClassifier:
    """``fit(windows (n, W, D), labels (n,))`` / ``predict(windows) -> (n,)`` labels, as :class:`policy.flow.evaluate.MoodClassifier`."""

    def __init__(self, n_classes: int, epochs: int = 40, batch_size: int = 128, lr: float = 3e-3, seed: int = 0) -> None:
        if n_classes < 2 or epochs < 1 or batch_size < 1 or not lr > 0:
            raise ValueError(f"need n_classes >= 2, epochs >= 1, batch_size >= 1, lr > 0 (got {n_classes}, {epochs}, {batch_size}, {lr})")
        self.n_classes, self.epochs, self.batch_size, self.lr, self.seed = n_classes, epochs, batch_size, lr, seed
        self.net: _Net | None = None
        self.window: int | None = None

    def fit(self, w: ArrayLike, labels: ArrayLike) -> CnnMoodClassifier:
        x = torch.as_tensor(np.asarray(w, dtype=np.float32))
        y = torch.as_tensor(np.asarray(labels, dtype=np.int64))
        if x.ndim != 3 or len(x) == 0 or len(x) != len(y):
            raise ValueError(f"need (n, W, D) windows and as many labels, at least one (got {tuple(x.shape)}, {tuple(y.shape)})")
        if int(y.min()) < 0 or int(y.max()) >= self.n_classes:
            raise ValueError(f"labels must be in [0, {self.n_classes})")
        g = torch.Generator().manual_seed(self.seed)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)  # the initial weights
            net = _Net(x.shape[2], self.n_classes)
        opt = torch.optim.AdamW(net.parameters(), lr=self.lr, weight_decay=1e-2)
        net.train()
        for _ in range(self.epochs):
            perm = torch.randperm(len(x), generator=g)
            for i in range(0, len(x), self.batch_size):
                idx = perm[i : i + self.batch_size]
                loss = nn.functional.cross_entropy(net(x[idx]), y[idx])
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
        self.net, self.window = net.eval(), int(x.shape[1])
        return self

    def predict(self, w: ArrayLike) -> NDArray[np.int64]:
        if self.net is None:
            raise RuntimeError("the classifier is not trained")
        x = torch.as_tensor(np.asarray(w, dtype=np.float32))
        if x.ndim != 3 or x.shape[1] != self.window:
            raise ValueError(f"expected (n, {self.window}, D) windows (got {tuple(x.shape)})")
        if len(x) == 0:
            return np.empty(0, dtype=np.int64)
        with torch.inference_mode():
            out: NDArray[np.int64] = self.net(x).argmax(1).numpy().astype(np.int64)
        return out


# -- a bank of recognisers, judged alike ---------------------------------------------------------------------------


@dataclass(frozen=True)
class RecogniserSpec:
    """One recogniser: a model on windows of ``window`` steps of the ``dims`` columns (:data:`policy.flow.evaluate.DIMS`).

    ``kind``: ``"cnn"`` (:class:`CnnMoodClassifier`) or a :class:`~policy.flow.evaluate.MoodClassifier` feature kind
    (``"full"``, ``"posture"``, ``"dynamics"``: logistic regression).
    """

    kind: str
    dims: str
    window: int

    @property
    def name(self) -> str:
        family = "cnn" if self.kind == "cnn" else f"logreg_{self.kind}"
        return f"{family}_{self.dims}"


def default_specs(window: int = 20, cnn_window: int = 30) -> tuple[RecogniserSpec, ...]:
    """Every kind on head and hands alone (``body``) and on everything (``all``)."""
    return tuple(
        RecogniserSpec(k, d, cnn_window if k == "cnn" else window) for d in ("body", "all") for k in ("full", "posture", "dynamics", "cnn")
    )


@dataclass
class Judgement:
    """How one recogniser labels a set of windows: overall and per-class accuracy, confusion ``[true, predicted]``."""

    accuracy: float
    per_class: list[float | None]
    confusion: list[list[int]]
    windows: int


class RecogniserBank:
    """Recognisers fitted on demonstration sequences only, then asked about any other sequences (held-out, roll-outs)."""

    def __init__(self, specs: Sequence[RecogniserSpec], n_classes: int, stride: int = 5, cnn_epochs: int = 20, seed: int = 0) -> None:
        for s in specs:
            if s.kind != "cnn" and s.kind not in FEATURES:
                raise ValueError(f"unknown recogniser kind {s.kind!r}")
        self.specs, self.n_classes, self.stride, self.cnn_epochs, self.seed = tuple(specs), n_classes, stride, cnn_epochs, seed
        self.models: dict[str, MoodClassifier | CnnMoodClassifier] = {}

    def _windows(self, spec: RecogniserSpec, seqs: Sequence[tuple[ArrayLike, int]]) -> tuple[FloatArray, NDArray[np.int64]]:
        ws, ys = [], []
        for seq, label in seqs:
            w = windows(select(seq, spec.dims), spec.window, self.stride)
            ws.append(w)
            ys.append(np.full(len(w), label, dtype=np.int64))
        width = DIMS[spec.dims].stop - DIMS[spec.dims].start
        if not ws:
            return np.empty((0, spec.window, width)), np.empty(0, dtype=np.int64)
        return np.concatenate(ws), np.concatenate(ys)

    def fit(self, seqs: Sequence[tuple[ArrayLike, int]], progress: ProgressCallback = no_progress) -> RecogniserBank:
        """Train every recogniser on (standardised sequence (T, 38), label) pairs of demonstrations."""
        for i, spec in enumerate(self.specs):
            progress(i, len(self.specs), recogniser=spec.name)
            w, y = self._windows(spec, seqs)
            model: MoodClassifier | CnnMoodClassifier
            model = (
                CnnMoodClassifier(self.n_classes, epochs=self.cnn_epochs, seed=self.seed)
                if spec.kind == "cnn"
                else MoodClassifier(self.n_classes, spec.kind)
            )
            self.models[spec.name] = model.fit(w, y)
        progress(len(self.specs), len(self.specs))
        return self

    def judge(self, seqs: Sequence[tuple[ArrayLike, int]]) -> dict[str, Judgement]:
        """Each recogniser's labels for the windows of (standardised sequence, true label) pairs."""
        out = {}
        for spec in self.specs:
            w, y = self._windows(spec, seqs)
            pred = self.models[spec.name].predict(w) if len(w) else np.empty(0, dtype=np.int64)
            c = confusion_matrix(y, pred, self.n_classes)
            acc = per_class_accuracy(c)
            out[spec.name] = Judgement(
                float(np.trace(c) / c.sum()) if c.sum() else float("nan"),
                [None if np.isnan(a) else float(a) for a in acc],
                c.tolist(),
                int(c.sum()),
            )
        return out
