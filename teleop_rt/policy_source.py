"""The flow-matching policy as a target source (autonomous mode, issue #7).

:class:`PolicySource` implements :class:`~teleop_rt.sources.TargetSource`.
Every 100 ms of the loop's clock (the policy's 10 Hz, ``step_s``) one *step*
is due. A step:

1. reads the backend's measured joint state and the mouse pose
   (``backend.target_pose()``), and builds one ``observation.state`` row
   exactly as the recorder does (forward kinematics of the head frame and
   both end-effectors, measured ears, the eye parameters last commanded;
   the mouse as ``observation.target_pose``, identity when unknown) --
   the layouts of :mod:`policy.flow.data`;
2. appends it to the history and calls :meth:`AsyncChunker.next` with it:
   chunks are computed ahead in the chunker's thread, ``Ta`` steps of each
   are executed, chunk boundaries are blended;
3. publishes the step's :class:`BodyTargets` with ``sample_ns`` = the step's
   due time on the loop clock (the time it became current).

Threading: with ``threaded=True`` (the runtime) the steps run on the
source's own worker thread, started by :meth:`start` (and stopped by
:meth:`close`); :meth:`poll` only hands the due time over and
reads the newest published step, so the control tick never waits on FK,
the chunker, or a chunk in flight. If the policy falls behind (a chunk not
ready when the old one is used up: the chunker blocks its caller, here the
worker), no new step is published, the step's age passes
``stale_after_s`` and the loop holds and brakes -- the intended safety
behaviour. Once steps arrive on time again for ``reengage_after_s`` the
source asks to re-engage. With ``threaded=False`` (lock-step tests,
offline roll-outs) the step runs inside :meth:`poll` and :meth:`start` has
nothing to start.

Chunks from elsewhere (:meth:`PolicySource.from_service`, what the runtime uses): the chunker is a
:class:`~teleop_rt.policy_chunks.ChunkExecutor` around the inference process
(:class:`~teleop_rt.policy_link.PolicyProcess`) or a thread of this process
(:class:`~teleop_rt.policy_chunks.LocalChunkService`); steps run inside :meth:`poll` (``threaded`` off), and the
executor never waits: a step whose chunk is not there raises
:class:`~teleop_rt.policy_chunks.ChunkNotReady`, nothing is published (:attr:`waiting` says why, e.g. a dead
inference process), the step's observation is kept and the step is tried again at the next poll. No step for
``stale_after_s`` makes the loop hold, as above. :meth:`from_checkpoint` (the :class:`AsyncChunker` in this process,
on the worker thread) stays for tests and offline roll-outs.

Between steps the targets are interpolated at the loop rate (``interpolate``:
positions, ears and eyes linearly, orientations by slerp) from the previous
step to the current one, i.e. the motion trails the policy by one step
(100 ms) in exchange for no 10 Hz staircase.

Mood: :meth:`set_mood` (refuses an unknown mood with
:class:`~policy.flow.errors.UnknownMoodError`; thread-safe: it only swaps
the chunker's mood string), called by the CLI's ``--mood``, by
:class:`teleop_rt.mood_zenoh.MoodZenoh` for the Zenoh key ``teleop/mood``,
and, if a ``moods`` feed is given (the operator link's), for its episode events' moods and for a
*change* of its samples' mood (the authors' app's ``ActionName``: their app
repeats it in every frame, so only a new value counts, and a mood set over
Zenoh is not undone by the next frame). The latest change wins. It takes
effect from the next requested chunk (the :class:`AsyncChunker`), or at once with a cross-fade (the runtime's
:class:`~teleop_rt.policy_chunks.ChunkExecutor`).

The source does not know the operator link: it is given ``moods``, a
callable that returns the labels that arrived since its previous call
(:class:`teleop_rt.operator.moods.LinkMoods` turns a link's episode events
and sample moods into that), polled once per :meth:`poll`.

``on_step(targets, mood)`` is called after each published step (on the
worker thread): the runtime uses it to send the authors' app its
autonomous-mode frame at 10 Hz.
"""

from __future__ import annotations

import logging
import math
import threading
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinematics.description import RobotDescription
from kinematics.fk import ForwardKinematics
from kinematics.robot_interface import RobotBackend
from kinematics.rotations import matrix_to_quaternion, quaternion_slerp
from kinematics.targets import BodyTargets, EyeParams, Pose
from policy.dataset.targets import pose_vector, task_vector
from teleop_rt.sources import SourceUpdate

if TYPE_CHECKING:
    from teleop_rt.policy_chunks import ChunkService

log = logging.getLogger(__name__)

IDENTITY_POSE = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
StepCallback = Callable[[BodyTargets, str], None]
#: The moods that arrived since the previous call, oldest first (the last one wins).
MoodFeed = Callable[[], Sequence[str]]


class Chunker(Protocol):
    """What :class:`PolicySource` needs of :class:`policy.flow.inference.AsyncChunker` (tests pass stand-ins)."""

    mood: str

    def set_mood(self, mood: str) -> None: ...

    def next(self, state: ArrayLike, target: ArrayLike, stamp_ns: int = 0) -> BodyTargets: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class PolicySourceConfig:
    """How the policy drives the loop."""

    step_s: float = 0.1  # the policy's step (10 Hz, the dataset's rate)
    stale_after_s: float = 0.25  # the source's staleness bound: 2.5 steps (a step is published a little after it is due)
    reengage_after_s: float | None = 1.0  # after a hold: on-time steps for this long ask to re-engage (None: never)
    interpolate: bool = True  # interpolate between steps at the loop rate (trails by one step)
    history: int = 16  # observation rows kept (the chunker uses the last ``policy.config.history``)
    lead: int = 2  # AsyncChunker: request the next chunk this many steps before the switch
    blend: int = 3  # AsyncChunker: steps blended at the switch
    seed: int | None = 0  # AsyncChunker's noise seed (None: random)
    threaded: bool = True  # steps on a worker thread (False: inside poll; lock-step tests)
    mood_blend: bool = True  # from_service: a mood switch cross-fades and limits its steps (False: the naive switch)


def _lerp_eye(a: EyeParams, b: EyeParams, w: float) -> EyeParams:
    v = (1.0 - w) * a.as_array() + w * b.as_array()
    return EyeParams(**{name: float(np.clip(x, *EyeParams.RANGES[name])) for name, x in zip(EyeParams.RANGES, v)})


def _lerp_pose(a: Pose | None, b: Pose | None, w: float) -> Pose | None:
    if a is None or b is None:
        return b
    return Pose.make((1.0 - w) * a.position + w * b.position, quaternion_slerp(a.orientation, b.orientation, w))


def interpolate_targets(a: BodyTargets, b: BodyTargets, w: float, stamp_ns: int) -> BodyTargets:
    """``a`` (w = 0) to ``b`` (w = 1): positions, ears, eyes linearly, orientations by slerp."""
    if w >= 1.0:
        return b
    ears = np.clip((1.0 - w) * np.asarray(a.ears) + w * np.asarray(b.ears), -math.pi, math.pi)  # two ears at pi can round 1 ulp past it
    return BodyTargets(
        head_orientation=quaternion_slerp(a.head_orientation, b.head_orientation, w),
        left_hand=_lerp_pose(a.left_hand, b.left_hand, w),
        right_hand=_lerp_pose(a.right_hand, b.right_hand, w),
        ears=(float(ears[0]), float(ears[1])),
        left_eye=_lerp_eye(a.left_eye, b.left_eye, w),
        right_eye=_lerp_eye(a.right_eye, b.right_eye, w),
        stamp_ns=stamp_ns,
    )


class ObservationBuilder:
    """One ``observation.state`` (32) / ``observation.target_pose`` (7) row from the backend (the recorder's layout). One thread only."""

    def __init__(self, description: RobotDescription) -> None:
        self.description = description
        self._fk = ForwardKinematics(description)
        self._ears = description.group_indices("ears")

    def row(self, backend: RobotBackend, eyes: tuple[EyeParams, EyeParams]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        d, f = self.description, self.description.frames
        state = backend.read_state()
        q = d.rest.copy() if state is None else np.asarray(state.position, dtype=np.float64)
        self._fk.update(q)
        head_q = matrix_to_quaternion(self._fk.transform(f.head)[:3, :3])
        ee = {}
        for side in ("left", "right"):
            T = self._fk.transform(getattr(f, f"{side}_end_effector"))
            ee[side] = Pose.make(T[:3, 3], matrix_to_quaternion(T[:3, :3]), f"{side}_ee")
        ears = (float(q[self._ears[0]]), float(q[self._ears[1]]))
        obs = task_vector(head_q, ee["left"], ee["right"], ears, eyes[0], eyes[1])
        mouse = backend.target_pose()
        return obs, (IDENTITY_POSE.copy() if mouse is None else pose_vector(mouse))


@dataclass(frozen=True)
class _Step:
    index: int
    due_ns: int
    targets: BodyTargets


class PolicySource:
    """The policy's chunks as a :class:`~teleop_rt.sources.TargetSource` (see the module docstring)."""

    name = "policy"

    def __init__(
        self,
        description: RobotDescription,
        backend: RobotBackend,
        chunker: Chunker,
        config: PolicySourceConfig | None = None,
        moods: MoodFeed | None = None,
        on_step: StepCallback | None = None,
    ) -> None:
        """Args:
        description: the robot.
        backend: where the measured state and the mouse pose come from.
        chunker: an :class:`~policy.flow.inference.AsyncChunker` (or a stand-in); its mood is the initial mood.
        config: timing and chunking settings.
        moods: polled on each :meth:`poll` for the moods that arrived since (the last one wins; optional).
        on_step: called with each published step's targets and the mood (worker thread; must not block).

        No thread is started here: :meth:`start` does (``threaded=True``).
        """
        self.description = description
        self.backend = backend
        self.chunker = chunker
        self.config = config or PolicySourceConfig()
        if not self.config.step_s > 0 or not self.config.stale_after_s > 0:
            raise ValueError("step_s and stale_after_s must be > 0")
        self.moods = moods
        self.on_step = on_step
        self._obs = ObservationBuilder(description)
        self._state_hist: deque[NDArray[np.float64]] = deque(maxlen=self.config.history)
        self._target_hist: deque[NDArray[np.float64]] = deque(maxlen=self.config.history)
        self._step_ns = int(round(self.config.step_s * 1e9))
        self._start_ns: int | None = None
        self._requested = -1  # highest step index handed to the worker
        self._current: _Step | None = None
        self._previous: _Step | None = None
        self._engage = True  # the first steps ask to engage, until the loop has (anchor)
        self._stale = False
        self._fresh_since_ns: int | None = None
        self.steps = 0  # steps published
        self.skipped = 0  # due steps not run because the previous one was still running
        self.error: BaseException | None = None  # what stopped the worker (a refused history, a network failure)
        self.not_ready = 0  # polls at which a due step had no chunk step yet (ChunkNotReady: the inference process's)
        self.waiting: str | None = None  # why the newest due step has none (a dead inference process, a late chunk)
        self._obs_cache: tuple[int, NDArray[np.float64], NDArray[np.float64]] | None = None
        self._health_index, self._health_fault = -1, False  # the backend's health, read once a step
        self.anchored: dict[str, Pose] | None = None
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._due: tuple[int, int] | None = None  # (index, due_ns) waiting for the worker
        self._busy = False
        self._closed = False
        self._thread: threading.Thread | None = None

    def start(self) -> PolicySource:
        """Start the worker thread (``threaded=True``; nothing to start otherwise). Idempotent.

        Raises:
            RuntimeError: the source was closed (make a new one).
        """
        with self._lock:
            if self._closed:
                raise RuntimeError("a closed PolicySource cannot be started again")
            if not self.config.threaded or self._thread is not None:
                return self
            self._thread = threading.Thread(target=self._work, name="policy-source", daemon=True)
        self._thread.start()
        return self

    @classmethod
    def from_checkpoint(
        cls,
        description: RobotDescription,
        backend: RobotBackend,
        checkpoint: str | Path | None = None,
        mood: str = "calm",
        config: PolicySourceConfig | None = None,
        *,
        moods: MoodFeed | None = None,
        on_step: StepCallback | None = None,
        threads: int | None = 1,
    ) -> PolicySource:
        """A source around :class:`~policy.flow.inference.AsyncChunker` of a checkpoint (None: the bundled one); not started.

        Raises:
            UnknownMoodError: ``mood`` is not one of the seven.
            CheckpointError: missing or unreadable checkpoint.
        """
        from policy.flow.bundle import bundled_checkpoint
        from policy.flow.errors import CheckpointError
        from policy.flow.inference import AsyncChunker, ChunkPolicy, check_mood

        check_mood(mood)
        cfg = config or PolicySourceConfig()
        if checkpoint is None:
            try:
                checkpoint = bundled_checkpoint()
            except FileNotFoundError as exc:
                raise CheckpointError(str(exc)) from None
        policy = ChunkPolicy.load(checkpoint, threads=threads)
        chunker = AsyncChunker(policy, mood, lead=cfg.lead, blend=cfg.blend, seed=cfg.seed, threaded=cfg.threaded)
        return cls(description, backend, chunker, cfg, moods=moods, on_step=on_step)

    @classmethod
    def from_service(
        cls,
        description: RobotDescription,
        backend: RobotBackend,
        service: ChunkService,
        mood: str = "calm",
        config: PolicySourceConfig | None = None,
        *,
        moods: MoodFeed | None = None,
        on_step: StepCallback | None = None,
        owns_service: bool = False,
        record: bool = False,
    ) -> PolicySource:
        """A source around a :class:`~teleop_rt.policy_chunks.ChunkExecutor` of ``service`` (the inference process, or a
        :class:`~teleop_rt.policy_chunks.LocalChunkService`). Its steps run inside :meth:`poll` (``threaded`` is forced
        off): the executor never waits, a chunk not there is no step (:class:`~teleop_rt.policy_chunks.ChunkNotReady`).

        Raises:
            UnknownMoodError: ``mood`` is not one of the seven.
        """
        from dataclasses import replace

        from policy.flow.inference import check_mood
        from teleop_rt.policy_chunks import ChunkExecutor

        check_mood(mood)
        cfg = replace(config or PolicySourceConfig(), threaded=False)
        chunker = ChunkExecutor(
            service, mood, lead=cfg.lead, blend=cfg.blend, mood_blend=cfg.mood_blend, owns_service=owns_service, record=record
        )
        return cls(description, backend, chunker, cfg, moods=moods, on_step=on_step)

    # -- mood ----------------------------------------------------------------------------------

    @property
    def mood(self) -> str:
        return self.chunker.mood

    def set_mood(self, mood: str) -> None:
        """Switch the mood (the chunker decides how: see the module docstring). Raises UnknownMoodError for anything but the seven."""
        from policy.flow.inference import check_mood

        label = str(mood).strip().lower() if isinstance(mood, str) else mood
        check_mood(label)
        if label != self.chunker.mood:
            log.info("policy mood: %s -> %s", self.chunker.mood, label)
        self.chunker.set_mood(label)

    def _follow_moods(self) -> None:
        if self.moods is None:
            return
        try:
            moods = self.moods()
        except Exception as exc:  # noqa: BLE001 - a failing feed never stops the source
            log.warning("mood feed failed: %s", exc)
            return
        if moods and moods[-1] != self.chunker.mood:
            try:
                self.set_mood(moods[-1])
            except Exception as exc:  # noqa: BLE001 - a bad label from outside never stops the source
                log.warning("operator link mood %r refused: %s", moods[-1], exc)

    # -- steps ---------------------------------------------------------------------------------

    def _run_step(self, index: int, due_ns: int) -> None:
        """Observe, ask the chunker for this step, publish it (worker thread, or poll when not threaded).

        A chunker that has no step yet (:class:`~teleop_rt.policy_chunks.ChunkNotReady`, the inference process's)
        leaves the history as it was; the step's observation is kept for the retry at the next poll.
        """
        from teleop_rt.policy_chunks import ChunkNotReady

        cached = self._obs_cache
        if cached is not None and cached[0] == index:
            obs, target = cached[1], cached[2]
        else:
            cur = self._current
            eyes = (cur.targets.left_eye, cur.targets.right_eye) if cur is not None else (EyeParams(), EyeParams())
            obs, target = self._obs.row(self.backend, eyes)
        self._state_hist.append(obs)
        self._target_hist.append(target)
        try:
            targets = self.chunker.next(np.asarray(self._state_hist), np.asarray(self._target_hist), due_ns)
        except ChunkNotReady:
            self._state_hist.pop()
            self._target_hist.pop()
            self._obs_cache = (index, obs, target)
            raise
        self._obs_cache = None
        self.waiting = None
        step = _Step(index, due_ns, targets)
        with self._lock:
            self._previous, self._current = self._current, step
            self.steps += 1
        if self.on_step is not None:
            try:
                self.on_step(targets, self.chunker.mood)
            except Exception as exc:  # noqa: BLE001 - a display side channel never stops the policy
                log.warning("policy on_step callback failed: %s", exc)

    def _work(self) -> None:
        while True:
            with self._wake:
                while self._due is None and not self._closed:
                    self._wake.wait()
                if self._closed:
                    return
                due = self._due
                if due is None:  # the wait above ends on a due step or on close; never trust that blindly
                    continue
                index, due_ns = due
                self._due, self._busy = None, True
            try:
                self._run_step(index, due_ns)
            except BaseException as exc:  # noqa: BLE001 - the source goes stale; the loop holds
                self.error = exc
                log.error("policy step failed, autonomous mode stops: %s", exc)
                return
            finally:
                with self._lock:
                    self._busy = False

    def poll(self, now_ns: int) -> SourceUpdate:
        """The current step's targets (interpolated); hands a due step to the worker without waiting."""
        self._follow_moods()
        if self._start_ns is None:
            self._start_ns = now_ns
        index = (now_ns - self._start_ns) // self._step_ns
        if index > self._requested and self.error is None:
            due_ns = self._start_ns + index * self._step_ns
            if not self.config.threaded:
                from teleop_rt.policy_chunks import ChunkNotReady

                self._requested = index
                try:
                    self._run_step(index, due_ns)
                except ChunkNotReady as exc:  # the inference process's chunk is not here (yet): retried at the next poll
                    self._requested = index - 1
                    self.not_ready += 1
                    self.waiting = str(exc)
                except Exception as exc:  # noqa: BLE001 - the source goes stale; the loop holds
                    self.error = exc
                    log.error("policy step failed, autonomous mode stops: %s", exc)
            elif self._thread is None:
                raise RuntimeError("PolicySource.poll before start(): the worker thread is not running (threaded=True)")
            else:
                with self._wake:
                    if self._busy or self._due is not None:
                        self.skipped += 1  # still on an earlier step: this one is dropped, the next due one is asked for
                    else:
                        self._due = (index, due_ns)
                        self._requested = index
                        self._wake.notify()
        with self._lock:
            cur, prev = self._current, self._previous
        if cur is None:
            info = f"policy: {self.waiting}" if self.waiting else "policy: first chunk"
            return SourceUpdate(targets=None, sample_ns=None, stale_after_s=self.config.stale_after_s, info=info)
        targets = cur.targets
        if self.config.interpolate and prev is not None and cur.index == prev.index + 1:
            w = min(1.0, max(0.0, (now_ns - cur.due_ns) / self._step_ns))
            targets = interpolate_targets(prev.targets, cur.targets, w, cur.due_ns)
        engage = self._engagement(now_ns, cur.due_ns, cur.index)
        return SourceUpdate(
            targets=targets,
            sample_ns=cur.due_ns,
            engage_requested=engage,
            stale_after_s=self.config.stale_after_s,
            info=f"policy {self.chunker.mood} step {cur.index}" + (f" ({self.waiting})" if self.waiting else ""),
        )

    def _backend_faulted(self, index: int) -> bool:
        """Whether a backend component is down, read once a step (the loop holds for it as for a stale source)."""
        if index != self._health_index:
            self._health_index = index
            try:
                self._health_fault = any(not h.alive for h in self.backend.health())
            except Exception:  # noqa: BLE001 - a table changing under the read (a liveliness callback): next step
                self._health_fault = False
        return self._health_fault

    def _engagement(self, now_ns: int, sample_ns: int, index: int = -1) -> bool:
        """True on the first step, and after a hold -- a stale spell of its own, or a backend fault (the loop then
        waits for its source to re-engage) -- once steps were on time and the backend up for ``reengage_after_s``."""
        if self._engage:  # asked on every step until the loop engages (anchor()): a robot still starting up (a fault) does not lose it
            return True
        if now_ns - sample_ns > int(self.config.stale_after_s * 1e9) or self._backend_faulted(index):
            self._stale, self._fresh_since_ns = True, None
            return False
        if not self._stale or self.config.reengage_after_s is None:
            return False
        if self._fresh_since_ns is None:
            self._fresh_since_ns = sample_ns
        if now_ns - self._fresh_since_ns >= int(self.config.reengage_after_s * 1e9):
            self._stale, self._fresh_since_ns = False, None
            return True
        return False

    def anchor(self, hands: dict[str, Pose]) -> None:
        """The loop engaged. The policy's targets are absolute: nothing to re-anchor (recorded for inspection)."""
        self.anchored = hands
        self._engage = False

    @property
    def latest_targets(self) -> BodyTargets | None:
        """The newest published step's targets (None before the first)."""
        cur = self._current
        return None if cur is None else cur.targets

    def close(self) -> None:
        """Stop the worker (bounded: a worker stuck in a stalled chunker is a daemon and is left behind)."""
        with self._wake:
            self._closed = True
            self._wake.notify_all()
        if self._thread is not None:
            self._thread.join(1.0)
        if self._thread is None or not self._thread.is_alive():
            try:
                self.chunker.close()
            except Exception as exc:  # noqa: BLE001 - tidying up only
                log.debug("chunker close: %s", exc)

    def wait_idle(self, timeout_s: float = 1.0) -> bool:
        """Block until no step is pending on the worker (tests and offline roll-outs); False on timeout."""
        import time

        deadline = time.monotonic() + timeout_s
        while True:
            with self._lock:
                if not self._busy and self._due is None:
                    return True
            if time.monotonic() >= deadline or self.error is not None:
                return False
            time.sleep(0.0005)
