"""Executing action chunks that come from elsewhere, without ever waiting, and switching mood without a jump.

:class:`ChunkExecutor` is the :class:`~teleop_rt.policy_source.Chunker` of the inference process (and of
:class:`LocalChunkService`, the same schedule in this process): it asks a :class:`ChunkService` for chunks and
executes them step by step (10 Hz), with the schedule of :class:`policy.flow.inference.AsyncChunker`: the next
chunk is requested ``lead`` steps before the current one's ``Ta`` (``n_action_steps``) are used up, from the
history of that moment; at the switch its step aligned with now is taken and the first ``blend`` steps are blended
linearly with the old chunk's. It never blocks: a chunk not there at the switch lets the old one continue (counted
in ``late``) to its end, after which :meth:`ChunkExecutor.next` raises :class:`ChunkNotReady` (no step: the source
goes stale and the loop holds), as it does when the service reports a failure (a dead inference process).

Mood switch (``mood_blend=True``, the default): :meth:`set_mood` sends a request for the new mood at once (on the
next step, from the history executed so far), the old chunk keeps running meanwhile; when the new chunk arrives the
output cross-fades from the old chunk's remaining steps to the new chunk's over their overlap (smoothstep weight),
and from then until it has caught up with the new mood's trajectory each step is limited to the
``limit_percentile`` of the within-chunk steps seen so far (the step size of :func:`step_sizes`: mean |change| over
the body's 26 dimensions, head, hands and ears, in units of the policy's action std, the measure of ``teleop-rt
measure mood-switch``; the eyes blink by design and pass unlimited). The limit starts at that percentile (at least
:data:`LIMIT_FLOOR`) and grows by :data:`LIMIT_GROWTH` each consecutive limited step, so the catch-up always ends. With
``mood_blend=False`` (the naive switch, kept for comparison) the new mood takes effect from the next regular request
and meets the old chunk with the ordinary ``blend``.
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinematics.targets import BodyTargets
from teleop_rt.policy_wire import ChunkReply, ChunkRequest, PolicyShape

if TYPE_CHECKING:
    from policy.flow.inference import ChunkPolicy

log = logging.getLogger(__name__)


class ChunkNotReady(Exception):
    """No step this time: the first chunk, or the next one, is not here yet, or no chunk will come (``reason``)."""


class ChunkService(Protocol):
    """Where chunks come from: the inference process (:class:`~teleop_rt.policy_link.PolicyProcess`) or this process."""

    shape: PolicyShape
    action_std: NDArray[np.float64] | None  # the policy's per-dimension action scale (None: unknown, 1.0 is used)

    def request(self, request: ChunkRequest) -> None:
        """Ask for a chunk; returns at once (a newer request supersedes one not answered yet)."""

    def take(self) -> ChunkReply | None:
        """The newest reply not taken yet; returns at once."""

    def failure(self) -> str | None:
        """Why no chunk will come (a dead or silent process), None while it can."""


#: The body's action dimensions (head, hands, ears: the first 26 of 38). Step sizes are measured on these: the
#: eyes' lids and gaze blink and saccade by design (a blink is a within-chunk step of a full lid's travel).
BODY_DIMS = slice(0, 26)
LIMIT_FLOOR = 0.005  # the catch-up limit's smallest step (std units): chunks that barely move still switch mood
RETRY_AFTER_NS = 500_000_000  # an unanswered request is sent again after this (only while no step can be made)
LIMIT_GROWTH = 1.1  # the limit grows by this each consecutive limited step, so a catch-up always ends


def step_sizes(actions: ArrayLike, std: ArrayLike | None = None, dims: slice = BODY_DIMS) -> NDArray[np.float64]:
    """(n-1,) step sizes of an action sequence (n, 38): mean |a[k] - a[k-1]| over ``dims``, each divided by ``std``."""
    a = np.asarray(actions, dtype=np.float64)
    d = np.abs(np.diff(a, axis=0))
    if std is not None:
        d = d / np.asarray(std, dtype=np.float64)
    return d[:, dims].mean(axis=1)


def _smoothstep(x: float) -> float:
    x = min(1.0, max(0.0, x))
    return x * x * (3.0 - 2.0 * x)


@dataclass(frozen=True)
class StepRecord:
    """One executed step (``ChunkExecutor(record=True)``): for the mood-switch measurement and its plot."""

    step: int
    action: NDArray[np.float64]
    mood: str  # the mood of the chunk the step came from (a cross-fade: the new one)
    event: str  # "" | "chunk" (a regular switch) | "mood" (a mood switch's first blended step) | "limited"


class ChunkExecutor:
    """Steps through chunks from a :class:`ChunkService` (see the module docstring); one thread (the loop's)."""

    def __init__(
        self,
        service: ChunkService,
        mood: str,
        *,
        lead: int = 2,
        blend: int = 3,
        mood_blend: bool = True,
        limit_percentile: float = 90.0,
        owns_service: bool = False,
        record: bool = False,
    ) -> None:
        from policy.flow.inference import check_mood

        check_mood(mood)
        if not 0.0 <= limit_percentile <= 100.0:
            raise ValueError(f"limit_percentile must be in [0, 100], got {limit_percentile!r}")
        self.service, self.mood, self.lead, self.blend = service, mood, lead, blend
        self.mood_blend, self.limit_percentile, self.owns_service = mood_blend, limit_percentile, owns_service
        self.ta = 0  # configure(): the service's chunking (an inference process reports it once started)
        self._std = np.ones(38)
        self.chunks = 0  # chunks taken
        self.late = 0  # steps a chunk was not there at its switch (the old one continued)
        self.mood_switches = 0  # cross-fades begun
        self.limited_steps = 0  # steps shortened by the catch-up limit
        self.stale_replies = 0  # replies to a superseded request (ignored)
        self.retries = 0  # requests sent again after RETRY_AFTER_NS without an answer while no step could be made
        self.records: list[StepRecord] | None = [] if record else None
        self.last_chunk_ms: float | None = None  # the newest chunk's sampling time where it was computed (the panel shows it)
        self._chunk: NDArray[np.float64] | None = None
        self._chunk_mood = mood
        self._k = 0
        self._step = 0  # steps executed
        self._next_id = 0
        # (request id, step of the request, is a mood request, its stamp)
        self._pending: tuple[int, int, bool, int] | None = None
        self._mood_gen = 0  # set_mood's changes (another thread may call it: a Zenoh callback)
        self._mood_sent = 0  # the change the newest mood request was sent for
        self._limiting = False
        self._limited_run = 0  # consecutive limited steps of this catch-up
        self._fade_left = 0  # steps of the cross-fade still to come (the limit lasts at least as long)
        self._last: NDArray[np.float64] | None = None  # the newest executed action
        self._within: deque[float] = deque(maxlen=512)  # within-chunk step sizes of the chunks taken

    def configure(self) -> ChunkExecutor:
        """Take the service's chunking and action scale (idempotent; :meth:`next` calls it first).

        Raises:
            PolicyError: ``lead`` / ``blend`` do not fit the chunking.
        """
        if self.ta:
            return self
        from policy.flow.errors import PolicyError

        shape = self.service.shape
        if not 0 <= self.lead < shape.n_action_steps:
            raise PolicyError(f"lead must be in [0, Ta={shape.n_action_steps}) (got {self.lead})")
        if self.lead + shape.n_action_steps + self.blend > shape.horizon:
            raise PolicyError(f"lead + Ta + blend = {self.lead + shape.n_action_steps + self.blend} exceeds the horizon {shape.horizon}")
        std = self.service.action_std
        if std is not None:
            self._std = np.maximum(np.asarray(std, dtype=np.float64), 1e-6)
        self.ta = shape.n_action_steps
        return self

    # -- mood ------------------------------------------------------------------------------

    def set_mood(self, mood: str) -> None:
        """Switch the mood: at once with a cross-fade (``mood_blend``), else from the next regular request."""
        from policy.flow.inference import check_mood

        check_mood(mood)
        if mood != self.mood:
            self.mood = mood  # read by the next request; one attribute each, no lock the loop could wait on
            self._mood_gen += 1

    # -- the schedule ------------------------------------------------------------------------

    def _send(self, state: ArrayLike, target: ArrayLike, stamp_ns: int, mood_request: bool) -> None:
        req = ChunkRequest.of(self.mood, state, target, stamp_ns, self._next_id)
        self._pending = (req.request_id, self._step, mood_request, int(stamp_ns))
        self._next_id = (self._next_id + 1) & 0xFFFFFFFF
        self.service.request(req)

    def _retry(self, state: ArrayLike, target: ArrayLike, stamp_ns: int) -> None:
        """No step can be made without the pending chunk: send the request (again, if unanswered for ``RETRY_AFTER_NS``:
        a request or reply lost on the way, a process that was stopped, would otherwise stall the policy for good)."""
        p = self._pending
        if p is not None and stamp_ns - p[3] < RETRY_AFTER_NS:
            return
        if p is not None:
            self.retries += 1
        self._send(state, target, stamp_ns, mood_request=p[2] if p is not None else False)

    def _arrived(self) -> tuple[NDArray[np.float64], str, bool] | None:
        """The reply to the pending request, if here: (its actions aligned with now, its mood, was a mood request)."""
        pending = self._pending
        while True:
            reply = self.service.take()
            if reply is None:
                return None
            if pending is not None and reply.request_id == pending[0]:
                break
            self.stale_replies += 1
        self._pending = None
        self.last_chunk_ms = reply.chunk_ms
        actions = reply.actions
        within = step_sizes(actions, self._std)
        self._within.extend(float(x) for x in within)
        j0 = min(self._step - pending[1], len(actions) - 1)
        return actions[j0:], reply.mood, pending[2]

    @property
    def step_bound(self) -> float | None:
        """The catch-up limit: ``limit_percentile`` of the within-chunk step sizes seen (None before a chunk)."""
        if not self._within:
            return None
        return float(np.percentile(np.fromiter(self._within, dtype=np.float64), self.limit_percentile))

    def next(self, state: ArrayLike, target: ArrayLike, stamp_ns: int = 0) -> BodyTargets:
        """The targets of this 10 Hz step; never waits.

        Raises:
            ChunkNotReady: no step now (nothing changed: call again with the same history).
            PolicyWireError: the history cannot be sent (non-finite, wrong shape).
        """
        from policy.flow.data import body_targets

        failure = self.service.failure()
        if failure is not None:
            raise ChunkNotReady(failure)
        self.configure()
        if self._chunk is None:
            self._retry(state, target, stamp_ns)
            got = self._arrived()
            if got is None:
                raise ChunkNotReady("waiting for the first chunk")
            self._chunk, self._chunk_mood, _ = got
            if self._chunk_mood == self.mood:
                self._mood_sent = self._mood_gen  # the first chunk already has the newest mood
            self._k, event = 0, "chunk"
            self.chunks += 1
        else:
            event = self._advance(state, target, stamp_ns)
        action = self._chunk[self._k]
        if self._limiting and self._last is not None:
            action, event = self._limit(action, event)
        self._last = action
        if self.records is not None:
            self.records.append(StepRecord(self._step, action.copy(), self._chunk_mood, event))
        self._k += 1
        self._step += 1
        return body_targets(action, stamp_ns)

    def _advance(self, state: ArrayLike, target: ArrayLike, stamp_ns: int) -> str:
        """Requests and switches before step ``_k`` of the current chunk is executed; the step's event."""
        chunk = self._chunk
        if chunk is None:  # next() sets it first; a check rather than an assert
            raise ChunkNotReady("no chunk")
        gen = self._mood_gen
        if self.mood_blend and gen != self._mood_sent:
            self._mood_sent = gen
            self._send(state, target, stamp_ns, mood_request=True)  # supersedes any request in flight
        k = self._k
        switch = min(self.ta, len(chunk))
        request_at = max(0, switch - self.lead)
        if k == request_at and self._pending is None:
            self._send(state, target, stamp_ns, mood_request=False)
        mood_reply = self._pending is not None and self._pending[2]
        if not (k >= switch or mood_reply):
            return ""
        got = self._arrived()
        if got is None:
            if k >= len(chunk):
                self._retry(state, target, stamp_ns)
                raise ChunkNotReady("the next chunk is late and the current one is used up")
            if k >= switch:
                self.late += 1
            return ""
        new, mood, was_mood = got
        old_tail = chunk[k:]
        out = new.copy()
        if was_mood:  # a mood switch: cross-fade over the whole overlap, then limit the steps until caught up
            n = min(len(old_tail), len(out))
            for j in range(n):
                w = _smoothstep((j + 1) / (n + 1))
                out[j] = w * out[j] + (1.0 - w) * old_tail[j]
            self._limiting, self._limited_run, self._fade_left = True, 0, n
            self.mood_switches += 1
            event = "mood"
        else:
            for j in range(min(self.blend, len(old_tail), len(out))):
                w = (j + 1) / (self.blend + 1)
                out[j] = w * out[j] + (1 - w) * old_tail[j]
            event = "chunk"
        self._chunk, self._chunk_mood, self._k = out, mood, 0
        self.chunks += 1
        return event

    def _limit(self, action: NDArray[np.float64], event: str) -> tuple[NDArray[np.float64], str]:
        """Shorten the step towards ``action`` to the step bound; the limit ends once the step fits."""
        bound = self.step_bound
        if bound is None or self._last is None:
            self._limiting = False
            return action, event
        # the bound grows 10 % a limited step (from a floor): the catch-up always ends, however still the chunks were
        bound = max(bound, LIMIT_FLOOR) * LIMIT_GROWTH**self._limited_run
        delta = action - self._last
        size = float(np.mean((np.abs(delta) / self._std)[BODY_DIMS]))
        self._fade_left = max(0, self._fade_left - 1)
        if size <= bound:
            if self._fade_left == 0:  # the cross-fade is over and the step fits: caught up
                self._limiting, self._limited_run = False, 0
            return action, event
        self.limited_steps += 1
        self._limited_run += 1
        out = action.copy()  # the eyes pass (a blink stays a blink); the body's step is shortened along its direction
        out[BODY_DIMS] = self._last[BODY_DIMS] + delta[BODY_DIMS] * (bound / size)
        return out, event or "limited"

    @property
    def std(self) -> NDArray[np.float64]:
        """The per-dimension action scale of the step sizes (the policy's action std; ones when unknown)."""
        return self._std.copy()

    @property
    def last_action(self) -> NDArray[np.float64] | None:
        return self._last

    def close(self) -> None:
        """Close the service if this executor owns it (``owns_service``); otherwise its owner does."""
        close = getattr(self.service, "close", None)
        if self.owns_service and close is not None:
            close()


class LocalChunkService:
    """Chunks from a :class:`~policy.flow.inference.ChunkPolicy` in this process: inline (``threaded=False``: the
    request computes the chunk before it returns; lock-step tests and measurements) or on a worker thread."""

    def __init__(self, policy: ChunkPolicy, seed: int | None = 0, threaded: bool = False) -> None:
        self.policy = policy
        cfg = policy.config
        self.shape = PolicyShape(cfg.horizon, cfg.n_action_steps, cfg.history)
        self.action_std: NDArray[np.float64] | None = policy.policy.action_norm.std.detach().double().numpy().copy()
        self.seed, self.threaded = seed, threaded
        self._n = 0
        self._replies: deque[ChunkReply] = deque(maxlen=4)
        self._error: str | None = None
        self._wake = threading.Condition()
        self._todo: ChunkRequest | None = None
        self._closed = False
        self._thread: threading.Thread | None = None
        if threaded:
            self._thread = threading.Thread(target=self._work, name="policy-chunk", daemon=True)
            self._thread.start()

    @classmethod
    def from_checkpoint(
        cls, checkpoint: str | Path | None = None, seed: int | None = 0, threaded: bool = True, threads: int | None = 1
    ) -> LocalChunkService:
        """A service around a checkpoint (None: the bundled one).

        Raises:
            CheckpointError: missing or unreadable checkpoint.
        """
        from policy.flow.bundle import bundled_checkpoint
        from policy.flow.errors import CheckpointError
        from policy.flow.inference import ChunkPolicy

        if checkpoint is None:
            try:
                checkpoint = bundled_checkpoint()
            except FileNotFoundError as exc:
                raise CheckpointError(str(exc)) from None
        return cls(ChunkPolicy.load(checkpoint, threads=threads), seed, threaded)

    def _compute(self, req: ChunkRequest) -> None:
        seed = None if self.seed is None else self.seed + self._n
        self._n += 1
        try:
            chunk = self.policy.predict(req.mood, req.state, req.target, seed)
        except Exception as exc:  # noqa: BLE001 - reported by failure(): the source goes stale
            self._error = f"chunk failed: {type(exc).__name__}: {exc}"
            return
        self._replies.append(ChunkReply(req.mood, chunk.actions, req.request_id, req.stamp_ns, self.policy.last_chunk_ms or 0.0))

    def request(self, request: ChunkRequest) -> None:
        if not self.threaded:
            self._compute(request)
            return
        with self._wake:
            self._todo = request
            self._wake.notify()

    def _work(self) -> None:
        while True:
            with self._wake:
                while self._todo is None and not self._closed:
                    self._wake.wait()
                if self._closed:
                    return
                req, self._todo = self._todo, None
            if req is not None:
                self._compute(req)

    def take(self) -> ChunkReply | None:
        try:
            return self._replies.popleft()
        except IndexError:
            return None

    def failure(self) -> str | None:
        return self._error

    def close(self) -> None:
        with self._wake:
            self._closed = True
            self._wake.notify_all()
        if self._thread is not None:
            self._thread.join(5.0)


def switch_steps(records: Sequence[StepRecord], std: ArrayLike | None = None) -> NDArray[np.float64]:
    """Step sizes of an executed sequence (``records``), as :func:`step_sizes`."""
    return step_sizes(np.array([r.action for r in records]), std)
