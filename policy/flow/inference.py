"""Inference: one action chunk from a mood and a history (:class:`ChunkPolicy`), and real-time chunking (:class:`AsyncChunker`).

History = the latest frames of ``observation.state`` (n, 32) and
``observation.target_pose`` (n, 7) (the dataset's layouts, oldest first); the
last ``history`` frames are used, fewer are padded by repeating the oldest
(as training pads an episode's start). A chunk is ``Tp`` policy actions
(38-vectors, 10 Hz); :meth:`Chunk.targets` turns a step into
:class:`~kinematics.targets.BodyTargets` (6D -> quaternion by Gram-Schmidt).

Refused with :class:`~policy.flow.errors.PolicyError` subclasses: a missing
or unknown mood (:class:`UnknownMoodError`), a history with NaN / inf, the
wrong width or no frame (:class:`InvalidObservationError`).

Chunks are computed by the real-time sampler (:class:`~policy.flow.matching.FastSampler`,
one traced graph per (horizon, steps), built and warmed up when the
:class:`ChunkPolicy` is made) unless ``fast=False``; where it cannot be built, the
eager sampler is used and that is logged once (``policy.flow.inference`` logger).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray

from kinematics.targets import BodyTargets
from policy.dataset.features import MOODS
from policy.flow import integrators
from policy.flow.data import body_targets, observation_vectors
from policy.flow.errors import InvalidObservationError, PolicyError, UnknownMoodError
from policy.flow.matching import FastPathError, FastSampler, FlowPolicy

log = logging.getLogger(__name__)


def check_mood(mood: object) -> int:
    """Index of ``mood`` in the authors' one-hot order. Raises UnknownMoodError (None, empty, unknown)."""
    if mood is None or (isinstance(mood, str) and not mood.strip()):
        raise UnknownMoodError(f"no mood given; expected one of {', '.join(MOODS)}")
    label = str(mood).strip().lower()
    if label not in MOODS:
        raise UnknownMoodError(f"unknown mood {mood!r}; expected one of {', '.join(MOODS)}")
    return MOODS.index(label)


def _history(name: str, value: ArrayLike, width: int) -> NDArray[np.float64]:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidObservationError(f"{name}: not numeric ({exc})") from None
    if a.ndim == 1:
        a = a[None]
    if a.ndim != 2 or a.shape[1] != width or a.shape[0] < 1:
        raise InvalidObservationError(f"{name}: expected (frames >= 1, {width}), got {a.shape}")
    bad = ~np.isfinite(a)
    if bad.any():
        frame, col = np.argwhere(bad)[0]
        raise InvalidObservationError(f"{name}: NaN or inf at frame {frame}, element {col}; the policy refuses a non-finite history")
    return a


@dataclass(frozen=True)
class Chunk:
    """One predicted action chunk."""

    mood: str
    actions: NDArray[np.float64]  # (Tp, 38) policy actions

    def __len__(self) -> int:
        return len(self.actions)

    def targets(self, step: int, stamp_ns: int = 0) -> BodyTargets:
        """Step ``step`` as BodyTargets."""
        return body_targets(self.actions[step], stamp_ns)


class ChunkPolicy:
    """A trained :class:`FlowPolicy` behind a numpy API; thread-safe (one chunk at a time).

    ``fast=True`` (default): chunks come from a :class:`FastSampler` built here (trace, self-check against eager and
    warm-up: ~1-3 s on the 2-core dev VM, :attr:`fast_build_seconds`), so the first chunk on the control path does not
    pay for it. If it cannot be built (:class:`FastPathError`) or fails later, the eager sampler is used from then on
    (logged once per policy). ``fast=False`` always samples eagerly. Both give the same chunk for a seed (within ~1e-6).
    """

    def __init__(
        self, policy: FlowPolicy, steps: int | None = None, threads: int | None = None, *, fast: bool = True, method: str | None = None
    ) -> None:
        self.policy = policy.eval()
        self.config = policy.config
        self.steps = steps or policy.config.steps  # network evaluations per chunk
        self.method = method or policy.config.sampler  # the integrator (policy.flow.integrators)
        integrators.check(self.method, self.steps)
        self.threads = threads
        self._lock = threading.Lock()
        self.fast_sampler: FastSampler | None = None
        self.fast_build_seconds = 0.0
        self.fast_error: str | None = None  # why the fast path is not used (None: it is, or fast=False)
        self.last_chunk_ms: float | None = None  # the newest chunk's sampling time (serve's status panel shows it)
        if fast:
            if threads:
                torch.set_num_threads(threads)  # warm up under the thread count the chunks will run with
            try:
                self.fast_sampler = FastSampler(self.policy, self.steps, method=self.method)
                self.fast_build_seconds = self.fast_sampler.build_seconds
            except FastPathError as exc:
                self._fall_back(str(exc))

    @property
    def path(self) -> str:
        """``"fast"`` or ``"eager"``: the sampler chunks come from."""
        return "fast" if self.fast_sampler is not None else "eager"

    def _fall_back(self, reason: str) -> None:
        self.fast_sampler, self.fast_error = None, reason
        log.warning("policy: real-time sampler unavailable, sampling eagerly (slower): %s", reason)

    @classmethod
    def load(
        cls, checkpoint: str | Path, steps: int | None = None, threads: int | None = None, *, fast: bool = True, method: str | None = None
    ) -> ChunkPolicy:
        from policy.flow.train import load_policy

        return cls(load_policy(checkpoint), steps, threads, fast=fast, method=method)

    def observation(self, state: ArrayLike, target_pose: ArrayLike) -> NDArray[np.float64]:
        """(history, 33): the validated, padded policy history."""
        s = _history("state history", state, 32)
        tp = _history("target history", target_pose, 7)
        if len(s) != len(tp):
            raise InvalidObservationError(f"state history has {len(s)} frames, target history {len(tp)}")
        h = self.config.history
        obs = observation_vectors(s[-h:], tp[-h:])
        if len(obs) < h:
            obs = np.concatenate([np.repeat(obs[:1], h - len(obs), axis=0), obs])
        return obs

    def predict(self, mood: str, state: ArrayLike, target_pose: ArrayLike, seed: int | None = None) -> Chunk:
        """One chunk (Tp steps) for ``mood`` after the history; deterministic for a given ``seed``.

        Raises:
            UnknownMoodError, InvalidObservationError: refused input.
            PolicyError: the network produced non-finite actions.
        """
        idx = check_mood(mood)
        obs = torch.from_numpy(self.observation(state, target_pose)).float()[None]
        with self._lock, torch.inference_mode():
            if self.threads:
                torch.set_num_threads(self.threads)
            t0 = time.perf_counter()
            actions = self._sample(torch.tensor([idx]), obs, seed)[0].double().numpy()
            self.last_chunk_ms = (time.perf_counter() - t0) * 1e3
        if not np.all(np.isfinite(actions)):
            raise PolicyError("the network produced non-finite actions")
        return Chunk(MOODS[idx], actions)

    def _sample(self, mood: torch.Tensor, obs: torch.Tensor, seed: int | None) -> torch.Tensor:
        gen = torch.Generator().manual_seed(seed) if seed is not None else None
        if self.fast_sampler is not None:
            try:
                return self.fast_sampler.sample(mood, obs, gen)
            except Exception as exc:  # noqa: BLE001 - never lose the chunk to the fast path: redo it eagerly from the same seed
                self._fall_back(f"{type(exc).__name__}: {exc}")
                gen = torch.Generator().manual_seed(seed) if seed is not None else None
        return self.policy.sample(mood, obs, self.steps, gen, method=self.method)


class AsyncChunker:
    """Real-time chunking: the next chunk is computed in a thread while the current one executes.

    Tick-driven (call :meth:`next` once per 10 Hz control step with the
    newest history). With ``Ta = n_action_steps``: when ``Ta - lead`` steps
    of the current chunk have been executed, the next chunk is requested
    from the history of that moment; it was predicted from a point ``lead``
    steps before the switch, so its step ``lead`` is the one aligned with the
    switch. At the switch, the first ``blend`` steps of the new chunk are
    linearly blended with the old chunk's corresponding steps (weight of the
    new one ``(j + 1) / (blend + 1)``). A chunk not ready in time: the old
    one continues (counted in :attr:`late`) up to its end, after which
    :meth:`next` waits for the new chunk.
    """

    def __init__(
        self, policy: ChunkPolicy, mood: str, *, lead: int = 2, blend: int = 3, seed: int | None = None, threaded: bool = True
    ) -> None:
        check_mood(mood)
        cfg = policy.config
        self.ta = cfg.n_action_steps
        if not 0 <= lead < self.ta:
            raise PolicyError(f"lead must be in [0, Ta={self.ta}) (got {lead})")
        if lead + self.ta + blend > cfg.horizon:
            raise PolicyError(f"lead + Ta + blend = {lead + self.ta + blend} exceeds the horizon {cfg.horizon}")
        self.policy, self.mood, self.lead, self.blend, self.seed = policy, mood, lead, blend, seed
        self.threaded = threaded  # False: the next chunk is computed inline at the request (tests, offline roll-outs)
        self.late = 0
        self.chunks = 0
        self._chunk: NDArray[np.float64] | None = None
        self._k = 0
        self._pending: threading.Thread | None = None
        self._result: NDArray[np.float64] | None = None
        self._error: BaseException | None = None

    def set_mood(self, mood: str) -> None:
        """Takes effect from the next requested chunk."""
        check_mood(mood)
        self.mood = mood

    def _seed(self) -> int | None:
        return None if self.seed is None else self.seed + self.chunks

    def _request(self, state: ArrayLike, target: ArrayLike) -> None:
        s, t = np.array(state, dtype=np.float64), np.array(target, dtype=np.float64)
        self.policy.observation(s, t)  # refuse a bad history in the caller's thread
        seed, mood = self._seed(), self.mood
        self.chunks += 1

        def work() -> None:
            try:
                self._result = self.policy.predict(mood, s, t, seed).actions
            except BaseException as exc:  # noqa: BLE001 - re-raised in next()
                self._error = exc

        self._result, self._error = None, None
        self._pending = threading.Thread(target=work, name="policy-chunk", daemon=True)
        if self.threaded:
            self._pending.start()
        else:
            work()

    def _take(self, wait: bool) -> NDArray[np.float64] | None:
        th = self._pending
        if th is None:
            return None
        if wait and th.ident is not None:
            th.join()
        if th.is_alive():
            return None
        self._pending = None
        if self._error is not None:
            raise self._error
        return self._result

    def next(self, state: ArrayLike, target: ArrayLike, stamp_ns: int = 0) -> BodyTargets:
        """The targets of this control step (the first call computes the first chunk synchronously)."""
        if self._chunk is None:
            self._chunk = self.policy.predict(self.mood, state, target, self._seed()).actions
            self.chunks += 1
            self._k = 0
        k = self._k
        switch = min(self.ta, len(self._chunk))
        request_at = max(0, switch - self.lead)
        if k == request_at and self._pending is None:
            self._request(state, target)
        if k >= switch:
            new = self._take(wait=k >= len(self._chunk))
            if new is None:
                self.late += 1
            else:
                j0 = min(k - request_at, len(new) - 1)  # control steps since the request = the new chunk's step aligned with now
                out = new[j0:].copy()
                old_tail = self._chunk[k:]
                for j in range(min(self.blend, len(old_tail), len(out))):
                    w = (j + 1) / (self.blend + 1)
                    out[j] = w * out[j] + (1 - w) * old_tail[j]
                self._chunk, k = out, 0
        self._k = k + 1
        return body_targets(self._chunk[k], stamp_ns)

    def close(self) -> None:
        """Wait for a chunk in flight (the thread is a daemon; this only tidies up)."""
        if self._pending is not None:
            self._pending.join()
            self._pending = None
