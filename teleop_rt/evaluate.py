"""``teleop-rt evaluate``: closed-loop roll-outs of the expression policy on the stand-in, and their metrics (issue #7).

Roll-outs (:func:`rollout`): the policy drives the lock-step stand-in
(:class:`~sim_backend.SimBackend` ``realtime=False``) through the normal
:class:`~teleop_rt.loop.ControlLoop` on a :class:`~teleop_rt.timing.SyntheticClock`;
:class:`~teleop_rt.policy_source.PolicySource` runs its 10 Hz steps inside the
tick (``threaded=False``). Each published step's :class:`BodyTargets` is
recorded as a policy action vector (38, :func:`policy.flow.data.action_vectors`)
and the chunk switches of the :class:`AsyncChunker` are recorded as boundaries.
For one mood the N roll-outs share the condition (the mouse's path, seed
``mouse_seed``, and the start pose) and differ in the policy's noise seed.

Metrics (:mod:`policy.flow.evaluate`), in units of the demonstrations' action std:

* recognisability: a :class:`MoodClassifier` trained on windows of the
  demonstrations' *training* episodes (never on roll-outs) labels windows
  of the held-out demonstration episodes (a ceiling) and of the roll-outs
  (per-mood accuracy, confusion matrix);
* diversity: mean pairwise RMS distance between the roll-outs of a mood;
* coverage: mean distance of each held-out demonstration window to its
  nearest roll-out window of the same mood (beside the same figure for the
  training demonstrations, a floor);
* smoothness: mean jerk; mean step at chunk boundaries / within chunks.

``--study`` (:mod:`teleop_rt.evaluate_study`): train the paper's grid (history {1, 2, 4, 16} x horizon {16, 32})
for ``--steps`` optimiser steps each on the demonstrations' training
episodes, evaluate each, and write a Markdown table and a PNG.

Demonstrations: default the SYNTHETIC demonstrator's
(:func:`policy.flow.synthetic_demo.generate`): training 3 episodes x 7 moods x
60 s, seed 0 (the bundled checkpoint's training data), held out 1 x 7 x 60 s,
seed 1. ``--dataset DIR`` (a LeRobot dataset): held out = the last episode of
each mood that has more than one (the study then trains on all episodes).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from kinematics.description import RobotDescription
from kinematics.support.progress import ProgressCallback, no_progress
from kinematics.targets import BodyTargets
from teleop_rt.evaluate_study import STUDY_HISTORIES, STUDY_HORIZONS, run_study  # noqa: F401  (moved there; old imports work)

FPS = 10
DT = 1.0 / FPS
EASE_SECONDS = 3.0  # the ease-in window at a mood's start (the demonstrator eases in over its first 1 s)
DEMO_DIVERSITY_SEED = 7000  # first demonstrator seed of the same-condition demonstrations (their diversity)


@dataclass
class Rollout:
    mood: str
    seed: int
    actions: NDArray[np.float64]  # (T, 38) policy actions, one per 10 Hz step
    boundaries: list[int]  # step indices k > 0 where a new chunk starts
    mouse: NDArray[np.float64] | None = None  # (T, 3) the mouse's position [m, base frame] at each step (the condition)


class _RecordingChunker:
    """Wraps an AsyncChunker: records every step's index at which the executed chunk changed (a boundary)."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.boundaries: list[int] = []
        self._k = 0
        self._last: object = None

    @property
    def mood(self) -> str:
        return str(self.inner.mood)

    @mood.setter
    def mood(self, mood: str) -> None:  # the Chunker protocol's mood is settable
        self.inner.set_mood(mood)

    def set_mood(self, mood: str) -> None:
        self.inner.set_mood(mood)

    def next(self, state: Any, target: Any, stamp_ns: int = 0) -> BodyTargets:
        out = self.inner.next(state, target, stamp_ns)
        cur = getattr(self.inner, "_chunk", None)  # the chunk executed now: a new object at every switch
        if self._k > 0 and cur is not self._last:
            self.boundaries.append(self._k)
        self._last, self._k = cur, self._k + 1
        return out

    def close(self) -> None:
        self.inner.close()


def _f(x: Any) -> float | None:
    x = float(x)
    return None if math.isnan(x) else x


def _nanmean(xs: list[Any]) -> float | None:
    v = [x for x in xs if x is not None]
    return float(np.mean(v)) if v else None


def _ease_summary(per_mood: dict[str, Any]) -> dict[str, Any] | None:
    """Per group, the moods' mean ``first_fraction`` / ``half_rise_s`` of the roll-outs beside the demonstrations'."""
    out: dict[str, Any] = {}
    for g in ("body", "ears"):
        rows = [v["ease_in"][g] for v in per_mood.values() if v.get("ease_in") and v["ease_in"][g]["demo"]]
        if rows:
            out[g] = {k: _nanmean([_f(r[k]) for r in rows]) for k in ("first_fraction", "half_rise_s", "level")} | {
                f"demo_{k}": _nanmean([_f(r["demo"][k]) for r in rows]) for k in ("first_fraction", "half_rise_s", "level")
            }
    return out or None


def targets_to_action(t: BodyTargets) -> NDArray[np.float64]:
    """(38,) policy action of one step's targets (the recorder's task vector, then the policy's 6D layout)."""
    from policy.dataset.targets import task_vector
    from policy.flow.data import action_vectors

    if t.left_hand is None or t.right_hand is None:
        raise ValueError("policy targets always carry both hands; these lack one")
    return action_vectors(task_vector(t.head_orientation, t.left_hand, t.right_hand, t.ears, t.left_eye, t.right_eye))[0]


def rollout(
    description: RobotDescription,
    policy: Any,
    mood: str,
    seconds: float,
    seed: int,
    *,
    mouse_seed: int = 0,
    rate_hz: float = 120.0,
    blend: int = 3,
    lead: int = 2,
) -> Rollout:
    """One lock-step closed-loop roll-out of ``policy`` (a :class:`ChunkPolicy`) conditioned on ``mood``."""
    from policy.flow.inference import AsyncChunker
    from sim_backend import MouseConfig, SimBackend, SimConfig
    from teleop_rt.loop import LoopConfig
    from teleop_rt.loop_factory import build_loop
    from teleop_rt.policy_source import PolicySource, PolicySourceConfig
    from teleop_rt.timing import SyntheticClock

    cfg = PolicySourceConfig(threaded=False, seed=seed, blend=blend, lead=lead)
    steps = int(round(seconds * FPS))
    period_ns = round(1e9 / rate_hz)
    actions: list[NDArray[np.float64]] = []
    mouse: list[NDArray[np.float64]] = []
    with SimBackend(description, SimConfig(realtime=False, mouse=MouseConfig(seed=mouse_seed))) as sim:
        chunker = _RecordingChunker(AsyncChunker(policy, mood, lead=lead, blend=blend, seed=seed, threaded=False))
        source = PolicySource(description, sim, chunker, cfg)
        clock = SyntheticClock(start_ns=5_000_000_000, read_ns=1)
        loop = build_loop(description, sim, source, LoopConfig(rate_hz=rate_hz, gil_switch_interval_s=None), clock=clock)
        published = 0
        try:
            while len(actions) < steps:
                loop.tick(clock.t_ns)
                if source.error is not None:
                    raise RuntimeError(f"policy step failed: {source.error}") from source.error
                if source.steps > published:
                    published = source.steps
                    if source.latest_targets is None:  # a step counted without its targets: the source is broken
                        raise RuntimeError("the policy source counted a step but published no targets")
                    actions.append(targets_to_action(source.latest_targets))
                    pose = sim.target_pose()
                    mouse.append(np.full(3, np.nan) if pose is None else np.asarray(pose.position, dtype=np.float64))
                sim.step(1.0 / rate_hz)
                clock.t_ns += period_ns
        finally:
            source.close()
    return Rollout(mood, seed, np.asarray(actions), [k for k in chunker.boundaries if k < steps], np.asarray(mouse))


# -- demonstrations -------------------------------------------------------------------------------


@dataclass
class Demonstrations:
    source: str
    train: list[Any]  # policy.flow.data.Episode
    held_out: list[Any]
    root: Path  # what the study trains on
    root_is_train_only: bool  # False: root holds the held-out episodes too
    synthetic: bool = False  # the synthetic demonstrator's (so it can also demonstrate under a roll-out's condition)


def load_demonstrations(
    dataset: Path | None, workdir: Path, seconds: float = 60.0, progress: ProgressCallback = no_progress
) -> Demonstrations:
    """The demonstrations, split by episode.

    Default (``dataset`` None): SYNTHETIC, written under ``workdir`` (reused when a complete copy is there): training =
    3 episodes x 7 moods x ``seconds``, seed 0 (at 60 s, the bundled checkpoint's data); held out = 1 episode x 7 moods x
    ``seconds``, seed 1. A dataset: held out = the last episode of each mood that has more than one.
    """
    from policy.flow.data import load_episodes

    if dataset is None:
        from policy.flow.synthetic_demo import generate

        root, held_root = workdir / "synthetic_train", workdir / "synthetic_held_out"
        _generate_once(generate, root, episodes_per_mood=3, seconds=seconds, seed=0, progress=progress)
        _generate_once(generate, held_root, episodes_per_mood=1, seconds=seconds, seed=1, progress=progress)
        eps, held = load_episodes(root), load_episodes(held_root)
        per_episode = len(eps[0].actions) / FPS if eps else 0.0  # a --work folder may hold another length than asked
        source = (
            f"SYNTHETIC (policy.flow.synthetic_demo.generate: training 3 episodes x 7 moods x {per_episode:g} s seed 0; "
            f"held out 1 x 7 x {per_episode:g} s seed 1)"
        )
        return Demonstrations(source, eps, held, root, True, synthetic=True)
    eps = load_episodes(dataset)
    last: dict[int, int] = {}
    for i, e in enumerate(eps):
        last[e.mood] = i
    counts = {m: sum(e.mood == m for e in eps) for m in last}
    held_idx = {i for m, i in last.items() if counts[m] > 1}
    return Demonstrations(
        str(dataset), [e for i, e in enumerate(eps) if i not in held_idx], [e for i, e in enumerate(eps) if i in held_idx], dataset, False
    )


def _generate_once(
    generate: Any, root: Path, *, episodes_per_mood: int, seconds: float, seed: int, progress: ProgressCallback = no_progress
) -> None:
    """Write the synthetic demonstrations at ``root`` unless a complete copy is there already.

    They are written beside ``root`` and renamed into place when complete, so a run killed mid-way never leaves a
    partial folder that a later ``--work`` run would take for finished.
    """
    import shutil

    if root.exists():
        return
    partial = root.with_name(root.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    generate(partial, episodes_per_mood=episodes_per_mood, seconds=seconds, seed=seed, progress=progress)
    partial.rename(root)


# -- metrics ----------------------------------------------------------------------------------------


@dataclass
class EvalSettings:
    moods: tuple[str, ...]
    rollouts: int = 3
    seconds: float = 10.0
    seed: int = 0
    mouse_seed: int = 0
    window: int = 20
    stride: int = 5
    rate_hz: float = 120.0
    blend: int = 3
    lead: int = 2
    cnn_window: int = 30  # the 1D-CNN recogniser's window (another length than the logistic regressions')
    cnn_epochs: int = 20
    method: str | None = None  # integrator of the roll-outs (None: the checkpoint's)
    nfe: int | None = None  # network evaluations per chunk (None: the checkpoint's)


@dataclass
class Evaluator:
    """The classifier and scales fitted on the training demonstrations, reused for every policy evaluated."""

    demos: Demonstrations
    settings: EvalSettings
    scale: Any = None
    classifier: Any = None  # features "full" (posture + dynamics)
    posture_classifier: Any = None  # features "posture" (window means only; blind to sampling jitter)
    bank: Any = None  # policy.flow.recognisers.RecogniserBank: every recogniser on body (head + hands) and on all dims
    demo_metrics: dict[str, Any] = field(default_factory=dict)
    progress: ProgressCallback = no_progress
    rest: Any = None  # (38,) the training demonstrations' mean first step (scaled): the rest pose an episode starts from

    def __post_init__(self) -> None:
        from policy.dataset.features import MOODS
        from policy.flow.errors import PolicyError
        from policy.flow.evaluate import ActionScale, MoodClassifier, confusion_matrix, high_frequency_share, per_class_accuracy
        from policy.flow.recognisers import RecogniserBank, default_specs

        s = self.settings
        longest = max((len(e.actions) for e in self.demos.train), default=0)
        need = max(s.window, s.cnn_window)
        if longest < need:  # no window to train a recogniser on: say so rather than fail inside a model's fit
            raise PolicyError(
                f"the demonstrations are too short for the recognisers: the longest has {longest} steps, "
                f"the windows need {need} ({need / FPS:g} s at {FPS} Hz); record longer episodes or pass a smaller --window"
            )
        self.scale = ActionScale.fit([e.actions for e in self.demos.train])
        self.rest = np.mean([self.scale(e.actions[0]) for e in self.demos.train], axis=0)
        self.bank = RecogniserBank(default_specs(s.window, s.cnn_window), len(MOODS), s.stride, s.cnn_epochs).fit(
            [(self.scale(e.actions), e.mood) for e in self.demos.train], self.progress
        )
        w, y = self._windows(self.demos.train)
        self.classifier = MoodClassifier(len(MOODS), "full").fit(w, y)
        self.posture_classifier = MoodClassifier(len(MOODS), "posture").fit(w, y)
        if self.demos.held_out:
            hw, hy = self._windows(self.demos.held_out)
            c = confusion_matrix(hy, self.classifier.predict(hw), len(MOODS))
            cp = confusion_matrix(hy, self.posture_classifier.predict(hw), len(MOODS))
            self.demo_metrics = {
                "held_out_accuracy": float(np.trace(c) / c.sum()),
                "held_out_per_mood": {m: _f(a) for m, a in zip(MOODS, per_class_accuracy(c))},
                "held_out_posture_accuracy": float(np.trace(cp) / cp.sum()),
                "held_out_windows": int(c.sum()),
                "held_out_recognisers": {
                    k: asdict(j) for k, j in self.bank.judge([(self.scale(e.actions), e.mood) for e in self.demos.held_out]).items()
                },
            }
        self.demo_metrics["train_windows"] = int(len(y))
        self.demo_metrics["window_steps"] = s.window
        self.demo_metrics["stride_steps"] = s.stride
        self.demo_metrics["cnn_window_steps"] = s.cnn_window
        ref = self.demos.held_out or self.demos.train
        self.demo_metrics["hf_share"] = _f(np.mean([high_frequency_share(self.scale(e.actions), FPS) for e in ref]))
        self.demo_metrics["ease_in"] = {
            m: self._ease_in([self.scale(e.actions) for e in self.demos.train + self.demos.held_out if e.mood == MOODS.index(m)])
            for m in MOODS
        }

    def _ease_in(self, seqs: list[NDArray[np.float64]]) -> dict[str, Any] | None:
        """:func:`policy.flow.evaluate.ease_in` of scaled sequences on each group of ``EASE_DIMS`` (None: none long enough)."""
        from policy.flow.evaluate import EASE_DIMS, ease_in

        seqs = [a for a in seqs if len(a) >= EASE_SECONDS * FPS]
        if not seqs:
            return None
        return {g: asdict(ease_in(seqs, self.rest, d, FPS, EASE_SECONDS)) for g, d in EASE_DIMS.items()}

    def _demo_diversity(self, description: RobotDescription, mood: str, mouse: NDArray[np.float64] | None, n: int) -> float | None:
        """Diversity of ``n`` synthetic demonstrations of ``mood`` under a roll-out's own mouse path (the roll-outs' units).

        The roll-outs of a mood share their condition and differ in the policy's noise; these share it too and differ in
        the demonstrator's own draws (amplitude, rate, phase, noise, the face's), so the two spreads are comparable.
        Only for the synthetic demonstrator (None otherwise, or without a recorded mouse path).
        """
        if not self.demos.synthetic or mouse is None or len(mouse) < 4 or not np.isfinite(mouse).all():
            return None
        from policy.flow.data import action_vectors
        from policy.flow.evaluate import diversity
        from policy.flow.synthetic_demo import Rig, demonstrate

        rig = Rig.of(description)
        seqs = [
            self.scale(action_vectors(demonstrate(mood, mouse, np.random.default_rng(DEMO_DIVERSITY_SEED + i), rig=rig))) for i in range(n)
        ]
        return _f(diversity(seqs))

    def _windows(self, episodes: list[Any], moods: set[int] | None = None) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
        from policy.flow.evaluate import windows

        ws, ys = [], []
        for e in episodes:
            if moods is not None and e.mood not in moods:
                continue
            w = windows(self.scale(e.actions), self.settings.window, self.settings.stride)
            ws.append(w)
            ys.append(np.full(len(w), e.mood))
        if not ws:
            return np.empty((0, self.settings.window, 38)), np.empty(0, dtype=np.int64)
        return np.concatenate(ws), np.concatenate(ys)

    def run(
        self, description: RobotDescription, policy: Any, progress: ProgressCallback = no_progress
    ) -> tuple[dict[str, Any], list[Rollout]]:
        """Roll out every mood ``rollouts`` times and compute the metrics; ``progress(i, n, mood=...)`` after each roll-out."""
        from policy.dataset.features import MOODS
        from policy.flow.evaluate import (
            boundary_jump,
            confusion_matrix,
            coverage,
            diversity,
            high_frequency_share,
            mean_jerk,
            per_class_accuracy,
            select,
            windows,
        )

        s = self.settings
        rolls: list[Rollout] = []
        total = len(s.moods) * s.rollouts
        for mood in s.moods:
            for i in range(s.rollouts):
                progress(len(rolls), total, mood=mood)
                rolls.append(
                    rollout(
                        description,
                        policy,
                        mood,
                        s.seconds,
                        s.seed + 1000 * i,
                        mouse_seed=s.mouse_seed,
                        rate_hz=s.rate_hz,
                        blend=s.blend,
                        lead=s.lead,
                    )
                )
        progress(total, total, **({"mood": s.moods[-1]} if s.moods else {}))  # the last line still names a mood
        true, pred, pred_p = [], [], []
        per_mood: dict[str, Any] = {}
        jerks, bj_b, bj_w, hfs, body_jerks, body_hfs = [], [], [], [], [], []
        for mood in s.moods:
            mine = [r for r in rolls if r.mood == mood]
            normed = [self.scale(r.actions) for r in mine]
            rw = np.concatenate([windows(a, s.window, s.stride) for a in normed])
            p = self.classifier.predict(rw)
            pp = self.posture_classifier.predict(rw)
            true += [MOODS.index(mood)] * len(p)
            pred += list(p)
            pred_p += list(pp)
            jk = [mean_jerk(a, DT) for a in normed]
            hf = [high_frequency_share(a, FPS) for a in normed]
            hfs += hf
            body_jerks += [mean_jerk(select(a, "body"), DT) for a in normed]
            body_hfs += [high_frequency_share(select(a, "body"), FPS) for a in normed]
            bjs = [boundary_jump(a, r.boundaries) for a, r in zip(normed, mine)]
            jerks += jk
            bj_b += [b.boundary for b in bjs]
            bj_w += [b.within for b in bjs]
            mi = {MOODS.index(mood)}
            held_w, _ = self._windows(self.demos.held_out, mi)
            train_w, _ = self._windows(self.demos.train, mi)
            ease = self._ease_in(normed)
            demo_ease = self.demo_metrics["ease_in"].get(mood)
            per_mood[mood] = {
                "ease_in": {g: {**ease[g], "demo": demo_ease[g] if demo_ease else None} for g in ease} if ease else None,
                "demo_diversity": self._demo_diversity(description, mood, mine[0].mouse, max(3, s.rollouts)) if mine else None,
                "accuracy": float(np.mean(p == MOODS.index(mood))),
                "posture_accuracy": float(np.mean(pp == MOODS.index(mood))),
                "diversity": _f(diversity(normed)),
                "coverage": _f(coverage(held_w, rw)) if len(held_w) else None,
                "coverage_by_train_demos": _f(coverage(held_w, train_w)) if len(held_w) else None,
                "jerk": _f(np.mean(jk)),
                "hf_share": _f(np.mean(hf)),
                "boundary_step": _f(np.nanmean([b.boundary for b in bjs])),
                "within_step": _f(np.nanmean([b.within for b in bjs])),
            }
        c = confusion_matrix(true, pred, len(MOODS))
        acc = per_class_accuracy(c)
        cp = confusion_matrix(true, pred_p, len(MOODS))
        acc_p = per_class_accuracy(cp)
        ref = self.demos.held_out or self.demos.train
        demo_jerk = [mean_jerk(self.scale(e.actions), DT) for e in ref]
        demo_body_jerk = [mean_jerk(select(self.scale(e.actions), "body"), DT) for e in ref]
        demo_body_hf = float(np.mean([high_frequency_share(select(self.scale(e.actions), "body"), FPS) for e in ref]))
        judged = self.bank.judge([(self.scale(r.actions), MOODS.index(r.mood)) for r in rolls])
        metrics = {
            "rollouts_per_mood": s.rollouts,
            "seconds": s.seconds,
            "windows": int(c.sum()),
            "accuracy": float(np.trace(c) / max(1, c.sum())),
            "chance": 1.0 / len(MOODS),
            "per_mood_accuracy": {m: _f(acc[MOODS.index(m)]) for m in s.moods},
            "confusion": {"labels": list(MOODS), "rows_true_cols_predicted": c.tolist()},
            "posture_accuracy": float(np.trace(cp) / max(1, cp.sum())),
            "per_mood_posture_accuracy": {m: _f(acc_p[MOODS.index(m)]) for m in s.moods},
            "posture_confusion": {"labels": list(MOODS), "rows_true_cols_predicted": cp.tolist()},
            "diversity": _f(np.nanmean([v["diversity"] if v["diversity"] is not None else np.nan for v in per_mood.values()]))
            if s.rollouts > 1
            else None,
            "coverage": _nanmean([v["coverage"] for v in per_mood.values()]),
            "coverage_by_train_demos": _nanmean([v["coverage_by_train_demos"] for v in per_mood.values()]),
            "jerk": _f(np.mean(jerks)),
            "demo_jerk": _f(np.mean(demo_jerk)),
            "boundary_step": _f(np.nanmean(bj_b)),
            "within_step": _f(np.nanmean(bj_w)),
            "boundary_ratio": _f(np.nanmean(bj_b) / np.nanmean(bj_w)),
            "jerk_ratio": _f(np.mean(jerks) / np.mean(demo_jerk)),
            "hf_share": _f(np.mean(hfs)),
            "demo_hf_share": self.demo_metrics.get("hf_share"),
            "hf_ratio": _f(np.mean(hfs) / self.demo_metrics["hf_share"]) if self.demo_metrics.get("hf_share") else None,
            "body_jerk": _f(np.mean(body_jerks)),
            "demo_body_jerk": _f(np.mean(demo_body_jerk)),
            "body_jerk_ratio": _f(np.mean(body_jerks) / np.mean(demo_body_jerk)),
            "body_hf_share": _f(np.mean(body_hfs)),
            "demo_body_hf_share": _f(demo_body_hf),
            "body_hf_ratio": _f(np.mean(body_hfs) / demo_body_hf) if demo_body_hf > 0 else None,
            "demo_diversity": _nanmean([v["demo_diversity"] for v in per_mood.values()]),
            "ease_in": _ease_summary(per_mood),
            "recognisers": {k: asdict(j) for k, j in judged.items()},
            "per_mood": per_mood,
        }
        return metrics, rolls
