"""Import of the authors' recordings: JSON-lines files, one Unity-format frame per line, at 10 Hz.

Each line is a frame of the authors' Quest app (``TargetObject``,
``LeftHand``, ``RightHand``, ``Head``, ``Eye``, ``FacialExpression``,
``ActionName``; Unity world frame). Lines are validated and converted to
robot axes by the operator link's own legacy parser
(:func:`teleop_rt.operator.legacy.parse_legacy_frame`, which uses
:mod:`kinematics.rotations`), so an imported frame means exactly what the
same frame sent live means. Then, as live:

* ``operator.*`` are the frame's values in robot axes (tracking space);
* ``action`` is the :class:`~kinematics.targets.BodyTargets` the retargeting
  makes of it (neutral head = the file's first frame);
* ``observation.*`` come from a kinematic playback: the whole-body IK runs
  12 steps (one 120 Hz loop's worth) per frame from the rest pose, and the
  observation is that joint vector's forward kinematics (no dynamics; the
  mouse pose is not known: ``observation.target_valid`` false).

A run of consecutive frames with the same ``ActionName`` becomes one episode
(``split_on_label``), labelled with it; frames without a label take
``mood``. Strict by default: any bad line (unknown mood, missing field,
NaN, a wrong type) refuses the whole file with ``file:line: reason`` and
nothing is written; ``skip_bad`` drops such lines instead and counts them.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path


from kinematics.description import RobotDescription
from kinematics.errors import InvalidTargetError
from kinematics.ik import IKConfig, WholeBodyIK
from kinematics.robot_interface import Expression, JointState
from policy.dataset.features import FPS, MOODS, build_features, mood_index
from policy.dataset.lerobot import EpisodeMeta, LeRobotWriter
from teleop_rt.operator.errors import RejectedMessage
from teleop_rt.operator.legacy import parse_legacy_frame
from teleop_rt.operator.sample import OperatorSample
from teleop_rt.operator.wire import decode_json
from teleop_rt.recording.recorder import RowBuilder, TickSnapshot
from teleop_rt.retarget import Retargeter

log = logging.getLogger(__name__)

PERIOD_NS = 1_000_000_000 // FPS
IK_STEPS_PER_FRAME = 12  # 120 Hz / 10 Hz


class UnityImportError(ValueError):
    """A file that cannot be imported; the message names the file and line."""


@dataclass
class ImportReport:
    """What an import did."""

    episodes: list[EpisodeMeta] = field(default_factory=list)
    frames: int = 0
    skipped: list[str] = field(default_factory=list)  # "file:line: reason" of dropped lines (skip_bad)

    def lines(self) -> list[str]:
        out = [f"imported {len(self.episodes)} episode(s), {self.frames} frame(s)"]
        out += [f"  episode {e.episode_index}: {e.mood}, {e.length} rows ({e.source})" for e in self.episodes]
        if self.skipped:
            out.append(f"skipped {len(self.skipped)} bad line(s):")
            out += [f"  {s}" for s in self.skipped[:20]]
        return out


def read_unity_frames(path: Path, *, mood: str | None = None, skip_bad: bool = False, skipped: list[str] | None = None) -> list[tuple[int, OperatorSample, str]]:
    """Parse a JSON-lines file into ``(line number, sample in robot axes, mood)``.

    Raises:
        UnityImportError: a bad line (unless ``skip_bad``), or no frame at all.
    """
    if mood is not None:
        mood_index(mood)
    frames: list[tuple[int, OperatorSample, str]] = []
    with open(path, "rb") as f:
        for lineno, raw in enumerate(f, start=1):
            if not raw.strip():
                continue
            k = len(frames)
            try:
                sample = parse_legacy_frame(decode_json(raw.strip()), receive_ns=k * PERIOD_NS, seq=k)
                label = sample.mood or mood
                if label is None:
                    raise RejectedMessage("missing field", f"no ActionName, and no mood given to label it (one of {', '.join(MOODS)})")
            except RejectedMessage as exc:
                msg = f"{path}:{lineno}: {exc}"
                if not skip_bad:
                    raise UnityImportError(msg + " (nothing imported; pass --skip-bad to drop bad lines)") from None
                if skipped is not None:
                    skipped.append(msg)
                continue
            frames.append((lineno, sample, label))
    if not frames:
        raise UnityImportError(f"{path}: no frames")
    return frames


def _episodes_of(frames: list[tuple[int, OperatorSample, str]], split_on_label: bool) -> list[list[tuple[int, OperatorSample, str]]]:
    if not split_on_label:
        return [frames]
    runs: list[list[tuple[int, OperatorSample, str]]] = []
    for f in frames:
        if runs and runs[-1][-1][2] == f[2]:
            runs[-1].append(f)
        else:
            runs.append([f])
    return runs


def import_unity(
    paths: list[Path],
    root: Path,
    description: RobotDescription,
    *,
    mood: str | None = None,
    split_on_label: bool = True,
    skip_bad: bool = False,
) -> ImportReport:
    """Import the authors' JSON-lines recordings into the dataset at ``root``.

    Every file is read and converted before anything is written, so a refused
    file leaves the dataset as it was.

    Raises:
        UnityImportError: see :func:`read_unity_frames`; also a frame the retargeting refuses.
    """
    report = ImportReport()
    builder = RowBuilder(description)
    features = build_features(description.joint_names)
    prepared: list[tuple[str, str, list[dict]]] = []
    for path in paths:
        frames = read_unity_frames(Path(path), mood=mood, skip_bad=skip_bad, skipped=report.skipped)
        retargeter = Retargeter(description)
        ik = WholeBodyIK(description, IKConfig(dt=1.0 / (FPS * IK_STEPS_PER_FRAME)))
        q_prev = ik.q.copy()
        rows_by_episode: list[tuple[str, list[dict]]] = []
        for run in _episodes_of(frames, split_on_label):
            rows = []
            for lineno, sample, _ in run:
                try:
                    targets = retargeter.retarget(sample).targets
                except InvalidTargetError as exc:
                    msg = f"{path}:{lineno}: the retargeting refuses this frame: {exc}"
                    if not skip_bad:
                        raise UnityImportError(msg) from None
                    report.skipped.append(msg)
                    continue
                for _ in range(IK_STEPS_PER_FRAME):
                    q = ik.solve(targets).q
                state = JointState(stamp_ns=sample.receive_ns, position=q.copy(), velocity=(q - q_prev) * FPS)
                q_prev = q.copy()
                snap = TickSnapshot(sample.receive_ns, state, targets, sample, None, Expression(targets.left_eye, targets.right_eye))
                rows.append(builder.row(snap))
            if rows:
                rows_by_episode.append((run[0][2], rows))
        for label, rows in rows_by_episode:
            prepared.append((str(path), label, rows))
    writer = LeRobotWriter(root, features)
    for path_s, label, rows in prepared:
        rid = f"import:{Path(path_s).name}:{len(report.episodes)}"
        meta = writer.append_episode(rows, label, recording_id=rid, source=f"import:{Path(path_s).name}")
        report.episodes.append(meta)
        report.frames += meta.length
    return report
