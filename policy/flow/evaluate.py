"""Evaluation metrics of the expression policy on action arrays (issue #7): pure numpy, no torch, no simulator.

Everything here works on sequences of policy actions ``(T, 38)`` (the
layout of :data:`policy.flow.data.ACTION_NAMES`, 10 Hz); the roll-outs that
produce them on the stand-in live in :mod:`teleop_rt.evaluate`.

* :class:`ActionScale`: per-dimension mean / std of the demonstrations
  (std floored at 0.01, as the policy's normaliser); "normalised units" =
  standardised by it.
* :func:`windows`: fixed-length windows (``window`` steps, ``stride``) of a sequence.
* :func:`window_features`: per window and dimension, the mean, std and
  range of the actions and of their step-to-step velocities.
* :class:`MoodClassifier`: multinomial logistic regression (L2, full-batch
  gradient descent with Adam, numpy) on standardised window features
  (``full`` or ``posture``: the means only); trained on demonstration
  windows only, it tells which mood a window shows.
* :func:`confusion_matrix` / :func:`per_class_accuracy`.
* :func:`mean_jerk`: mean |third finite difference| / dt^3.
* :func:`boundary_jump`: mean |a[k] - a[k-1]| (over dimensions) at chunk
  boundaries vs. within chunks, and their ratio.
* :func:`diversity`: mean pairwise RMS distance between equally long sequences.
* :func:`coverage`: mean RMS distance from each reference window to its nearest candidate window.
* :func:`ease_in`: how sequences leave the rest pose at a mood's start (their distance from rest over the first
  seconds: the share of the way covered at the first step, the time to half of it).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
STD_FLOOR = 0.01


@dataclass(frozen=True)
class ActionScale:
    """Per-dimension standardisation of actions (fitted on demonstrations)."""

    mean: FloatArray
    std: FloatArray

    @classmethod
    def fit(cls, sequences: Sequence[ArrayLike]) -> ActionScale:
        x = np.concatenate([np.asarray(s, dtype=np.float64) for s in sequences])
        return cls(x.mean(0), np.maximum(x.std(0), STD_FLOOR))

    def __call__(self, a: ArrayLike) -> FloatArray:
        return (np.asarray(a, dtype=np.float64) - self.mean) / self.std


def windows(seq: ArrayLike, window: int, stride: int) -> FloatArray:
    """(n, window, D) windows of a (T, D) sequence starting at 0, stride, ... (none if T < window)."""
    a = np.asarray(seq, dtype=np.float64)
    if window < 2 or stride < 1:
        raise ValueError(f"window must be >= 2 and stride >= 1 (got {window}, {stride})")
    starts = range(0, len(a) - window + 1, stride)
    if len(a) < window:
        return np.empty((0, window, a.shape[1]))
    return np.stack([a[s : s + window] for s in starts])


FEATURES = ("full", "posture", "dynamics")

#: Action dimensions a recogniser may be shown (policy.flow.data.ACTION_NAMES): ``body`` = head (6D) and both hands
#: (position + 6D), what the robot's posture and motion are made of; ``all`` adds the ears and the eye parameters.
DIMS: dict[str, slice] = {"body": slice(0, 24), "all": slice(0, 38)}
#: Groups whose ease-in from rest :func:`ease_in` measures: the posture (head and hands) and the ears.
EASE_DIMS: dict[str, slice] = {"body": slice(0, 24), "ears": slice(24, 26)}


def select(w: ArrayLike, dims: str) -> FloatArray:
    """The ``dims`` columns (:data:`DIMS`) of (..., D) windows or sequences."""
    if dims not in DIMS:
        raise ValueError(f"unknown dimension set {dims!r}; expected one of {', '.join(DIMS)}")
    return np.asarray(w, dtype=np.float64)[..., DIMS[dims]]


def dynamics_features(w: ArrayLike, lags: Sequence[int] = (1, 2, 3, 5)) -> FloatArray:
    """(n, D (bands + lags + 1)) features of how (n, W, D) windows move, blind to where they are.

    Per dimension, from the step-to-step velocity (mean removed): the log energy in 4 frequency bands of its spectrum
    (equal width up to Nyquist), its autocorrelation at ``lags``, and its log std. No window mean, level or range: a
    recogniser on these cannot use the posture.
    """
    x = np.asarray(w, dtype=np.float64)
    v = np.diff(x, axis=1)
    v = v - v.mean(1, keepdims=True)
    power = np.abs(np.fft.rfft(v, axis=1)) ** 2  # (n, F, D)
    bands = np.array_split(np.arange(1, power.shape[1]), 4)
    parts = [np.log(power[:, b].sum(1) + 1e-6) for b in bands]
    var = (v * v).mean(1) + 1e-9
    for lag in lags:
        if lag < v.shape[1]:
            parts.append((v[:, lag:] * v[:, :-lag]).mean(1) / var)
    parts.append(0.5 * np.log(var))
    return np.concatenate(parts, axis=1)


def window_features(w: ArrayLike, kind: str = "full") -> FloatArray:
    """Features of (n, W, D) windows.

    ``full`` (n, 6 D): mean, std, range of the actions and of their velocities (posture and dynamics).
    ``posture`` (n, D): the mean only (where the body is; blind to step-to-step jitter).
    ``dynamics``: :func:`dynamics_features` (how it moves; blind to where it is).
    """
    w = np.asarray(w, dtype=np.float64)
    if kind == "posture":
        return w.mean(1)
    if kind == "dynamics":
        return dynamics_features(w)
    if kind != "full":
        raise ValueError(f"unknown feature kind {kind!r}; expected one of {FEATURES}")
    v = np.diff(w, axis=1)
    parts = []
    for x in (w, v):
        parts += [x.mean(1), x.std(1), x.max(1) - x.min(1)]
    return np.concatenate(parts, axis=1)


class MoodClassifier:
    """Multinomial logistic regression on :func:`window_features` of kind ``features`` (standardised), numpy only."""

    def __init__(self, n_classes: int, features: str = "full", l2: float = 1e-3, iterations: int = 400, lr: float = 0.05) -> None:
        if features not in FEATURES:
            raise ValueError(f"unknown feature kind {features!r}; expected one of {FEATURES}")
        self.n_classes, self.features, self.l2, self.iterations, self.lr = n_classes, features, l2, iterations, lr
        self.mu: FloatArray | None = None
        self.sd: FloatArray | None = None
        self.W: FloatArray | None = None
        self.b: FloatArray | None = None

    def _x(self, w: ArrayLike) -> FloatArray:
        if self.mu is None or self.sd is None:
            raise RuntimeError("the classifier is used before fit()")
        return (window_features(w, self.features) - self.mu) / self.sd

    def fit(self, w: ArrayLike, labels: ArrayLike) -> MoodClassifier:
        """Train on windows (n, W, D) with integer labels (n,)."""
        y = np.asarray(labels, dtype=np.int64)
        f = window_features(w, self.features)
        if len(f) == 0 or len(f) != len(y):
            raise ValueError(f"need as many windows as labels, at least one (got {len(f)}, {len(y)})")
        self.mu, self.sd = f.mean(0), np.maximum(f.std(0), 1e-6)
        x = (f - self.mu) / self.sd
        n, d = x.shape
        onehot = np.eye(self.n_classes)[y]
        W, b = np.zeros((d, self.n_classes)), np.zeros(self.n_classes)
        m = [np.zeros_like(W), np.zeros_like(b)]
        v = [np.zeros_like(W), np.zeros_like(b)]
        for it in range(1, self.iterations + 1):
            p = _softmax(x @ W + b)
            g = [x.T @ (p - onehot) / n + self.l2 * W, (p - onehot).mean(0)]
            for i, (param, grad) in enumerate(zip((W, b), g)):
                m[i] = 0.9 * m[i] + 0.1 * grad
                v[i] = 0.999 * v[i] + 0.001 * grad * grad
                param -= self.lr * (m[i] / (1 - 0.9**it)) / (np.sqrt(v[i] / (1 - 0.999**it)) + 1e-8)
        self.W, self.b = W, b
        return self

    def proba(self, w: ArrayLike) -> FloatArray:
        if self.W is None or self.b is None:
            raise RuntimeError("the classifier is not trained")
        return _softmax(self._x(w) @ self.W + self.b)

    def predict(self, w: ArrayLike) -> NDArray[np.int64]:
        return np.argmax(self.proba(w), axis=1)


def _softmax(z: FloatArray) -> FloatArray:
    z = z - z.max(1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(1, keepdims=True)


def confusion_matrix(true: ArrayLike, pred: ArrayLike, n_classes: int) -> NDArray[np.int64]:
    """Counts ``[true, predicted]``."""
    c = np.zeros((n_classes, n_classes), dtype=np.int64)
    np.add.at(c, (np.asarray(true, dtype=np.int64), np.asarray(pred, dtype=np.int64)), 1)
    return c


def per_class_accuracy(c: ArrayLike) -> FloatArray:
    """Recall of each class from a confusion matrix (NaN where a class has no sample)."""
    c = np.asarray(c, dtype=np.float64)
    tot = c.sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(tot > 0, np.diag(c) / np.where(tot > 0, tot, 1), np.nan)


def high_frequency_share(seq: ArrayLike, fps: float, cutoff_hz: float = 2.5) -> float:
    """Share of the velocity's energy above ``cutoff_hz`` (all dimensions pooled; velocity mean removed); NaN below 4 steps.

    Jitter that a demonstration does not have shows up here as energy near Nyquist (``fps / 2``).
    """
    a = np.asarray(seq, dtype=np.float64)
    if len(a) < 4:
        return float("nan")
    v = np.diff(a, axis=0)
    v = v - v.mean(0)
    power = (np.abs(np.fft.rfft(v, axis=0)) ** 2).sum(1)
    f = np.fft.rfftfreq(len(v), 1.0 / fps)
    total = float(power[1:].sum())
    return float(power[f > cutoff_hz].sum() / total) if total > 0 else float("nan")


def velocity_spectrum(seqs: Sequence[ArrayLike], fps: float, n: int = 32) -> tuple[FloatArray, FloatArray]:
    """(frequencies, mean velocity power per frequency) over windows of ``n`` steps of the sequences (for plots)."""
    ps = []
    for s in seqs:
        v = np.diff(np.asarray(s, dtype=np.float64), axis=0)
        for w in windows(v, n, n // 2) if len(v) >= n else []:
            w = w - w.mean(0)
            ps.append((np.abs(np.fft.rfft(w, axis=0)) ** 2).mean(1))
    f: FloatArray = np.fft.rfftfreq(n, 1.0 / fps).astype(np.float64)
    mean: FloatArray = np.mean(ps, axis=0) if ps else np.full(len(f), np.nan)
    return f, mean


def mean_jerk(seq: ArrayLike, dt: float) -> float:
    """Mean |d^3 a / dt^3| over steps and dimensions (third finite difference / dt^3); NaN below 4 steps."""
    a = np.asarray(seq, dtype=np.float64)
    if len(a) < 4:
        return float("nan")
    return float(np.abs(np.diff(a, n=3, axis=0)).mean() / dt**3)


@dataclass(frozen=True)
class BoundaryJump:
    boundary: float  # mean |a[k] - a[k-1]| (over dimensions) where k is the first step of a new chunk
    within: float  # the same for the other steps
    ratio: float  # boundary / within
    n_boundaries: int


def boundary_jump(seq: ArrayLike, boundaries: Sequence[int]) -> BoundaryJump:
    """Step sizes at chunk boundaries (``boundaries``: indices k > 0 of the first step of each new chunk) vs. within chunks."""
    a = np.asarray(seq, dtype=np.float64)
    steps = np.abs(np.diff(a, axis=0)).mean(1)  # steps[k-1] = |a[k] - a[k-1]|
    at = np.zeros(len(steps), dtype=bool)
    for k in boundaries:
        if 0 < k < len(a):
            at[k - 1] = True
    b = float(steps[at].mean()) if at.any() else float("nan")
    w = float(steps[~at].mean()) if (~at).any() else float("nan")
    return BoundaryJump(b, w, b / w if w > 0 else float("nan"), int(at.sum()))


def _rms_dist(x: FloatArray, y: FloatArray) -> FloatArray:
    """Pairwise RMS distances between rows of (n, F) and (m, F)."""
    d2 = (x * x).sum(1)[:, None] + (y * y).sum(1)[None, :] - 2.0 * x @ y.T
    return np.sqrt(np.maximum(d2, 0.0) / x.shape[1])


def diversity(seqs: Sequence[ArrayLike]) -> float:
    """Mean pairwise RMS distance between sequences of equal shape (same mood and condition); NaN for fewer than 2."""
    if len(seqs) < 2:
        return float("nan")
    x = np.stack([np.asarray(s, dtype=np.float64).ravel() for s in seqs])
    d = [np.sqrt(np.mean((x[i] - x[j]) ** 2)) for i in range(len(x)) for j in range(i + 1, len(x))]  # direct: exactly 0 for identical
    return float(np.mean(d))


def coverage(reference: ArrayLike, candidates: ArrayLike) -> float:
    """Mean over reference windows (n, W, D) of the RMS distance to the nearest candidate window (m, W, D); lower = better covered."""
    r = np.asarray(reference, dtype=np.float64)
    c = np.asarray(candidates, dtype=np.float64)
    if len(r) == 0 or len(c) == 0:
        return float("nan")
    return float(_rms_dist(r.reshape(len(r), -1), c.reshape(len(c), -1)).min(1).mean())


@dataclass(frozen=True)
class EaseIn:
    """How a set of sequences leaves the rest pose: ``d(k)`` = RMS over the group's dimensions of ``a[k] - rest``, mean over sequences.

    Attributes:
        level: mean ``d`` over the last second of the window (where the style is under way).
        first_fraction: ``d(0) / level``: 0 = the first step still at rest (eases in), ~1 = jumps to the mood at once.
        half_rise_s: time until ``d`` first reaches half of ``level`` (0 for a jump).
        profile: ``d(k)`` for the window's steps.
    """

    level: float
    first_fraction: float
    half_rise_s: float
    profile: list[float]


def ease_in(seqs: Sequence[ArrayLike], rest: ArrayLike, dims: slice, fps: float, seconds: float = 3.0) -> EaseIn:
    """:class:`EaseIn` of the first ``seconds`` of sequences (T, D) (at least that long) from ``rest`` (D,), on ``dims``.

    Raises:
        ValueError: no sequence, or one shorter than the window (``seconds`` >= 2 s so the level has its second).
    """
    n = int(round(seconds * fps))
    if not seqs or n < 2 * fps:
        raise ValueError(f"ease_in needs sequences and a window of >= 2 s (got {len(seqs)}, {seconds} s)")
    r = np.asarray(rest, dtype=np.float64)[dims]
    d = []
    for s in seqs:
        a = np.asarray(s, dtype=np.float64)
        if len(a) < n:
            raise ValueError(f"a sequence of {len(a)} steps is shorter than the ease-in window ({n})")
        d.append(np.sqrt(np.mean((a[:n, dims] - r) ** 2, axis=1)))
    profile = np.mean(d, axis=0)
    level = float(profile[n - int(fps) :].mean())
    if level <= 0:
        return EaseIn(level, float("nan"), float("nan"), profile.tolist())
    reached = np.flatnonzero(profile >= 0.5 * level)
    return EaseIn(level, float(profile[0] / level), float(reached[0] / fps) if len(reached) else float("nan"), profile.tolist())
