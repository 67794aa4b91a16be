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
nothing is written; ``skip_bad`` drops such lines instead and counts them,
and a dropped line ends the episode (the next good line starts a new one),
so ``timestamp = frame_index / 10`` never closes over a gap.

A file already imported into the dataset (same content: its SHA-256 is in
the recording ids) is skipped with a message, so importing twice never
duplicates episodes.
"""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Set as AbstractSet
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from kinematics.description import RobotDescription
from kinematics.errors import InvalidTargetError
from kinematics.ik import IKConfig, WholeBodyIK
from kinematics.robot_interface import Expression, JointState
from kinematics.support.progress import ProgressCallback, no_progress
from policy.dataset.features import FPS, MOODS, build_features, mood_index
from policy.dataset.lerobot import EpisodeMeta, LeRobotWriter
from policy.dataset.lock import DatasetLock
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
    already: list[str] = field(default_factory=list)  # files skipped: already imported

    def lines(self) -> list[str]:
        out = [f"{f}: already imported into this dataset, skipped" for f in self.already]
        out += [f"imported {len(self.episodes)} episode(s), {self.frames} frame(s)"]
        out += [f"  episode {e.episode_index}: {e.mood}, {e.length} rows ({e.source})" for e in self.episodes]
        if self.skipped:
            out.append(f"skipped {len(self.skipped)} bad line(s):")
            out += [f"  {s}" for s in self.skipped[:20]]
        return out


def read_unity_frames(
    path: Path, *, mood: str | None = None, skip_bad: bool = False, skipped: list[str] | None = None, gap_before: set[int] | None = None
) -> list[tuple[int, OperatorSample, str]]:
    """Parse a JSON-lines file into ``(line number, sample in robot axes, mood)``.

    ``gap_before`` receives the positions (in the result) of frames that follow a dropped line.

    Raises:
        UnityImportError: a bad line (unless ``skip_bad``), or no frame at all.
    """
    if mood is not None:
        mood_index(mood)
    frames: list[tuple[int, OperatorSample, str]] = []
    gaps: set[int] = set()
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
                if frames:
                    gaps.add(len(frames))  # the next good frame starts a new episode
                continue
            frames.append((lineno, sample, label))
    if gap_before is not None:
        gap_before |= gaps
    if not frames:
        raise UnityImportError(f"{path}: no frames")
    return frames


def _episodes_of(
    frames: list[tuple[int, OperatorSample, str]], split_on_label: bool, gaps: AbstractSet[int] = frozenset()
) -> list[list[tuple[int, OperatorSample, str]]]:
    runs: list[list[tuple[int, OperatorSample, str]]] = []
    for k, f in enumerate(frames):
        if runs and k not in gaps and (not split_on_label or runs[-1][-1][2] == f[2]):
            runs[-1].append(f)
        else:
            runs.append([f])
    return runs


def _file_digest(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def import_unity(
    paths: list[Path],
    root: Path,
    description: RobotDescription,
    *,
    mood: str | None = None,
    split_on_label: bool = True,
    skip_bad: bool = False,
    progress: ProgressCallback = no_progress,
) -> ImportReport:
    """Import the authors' JSON-lines recordings into the dataset at ``root``.

    Every file is read and converted before anything is written, so a refused
    file leaves the dataset as it was.

    Raises:
        UnityImportError: see :func:`read_unity_frames`; also a frame the retargeting refuses.

    ``progress``: frames converted of the file's frames (``file``: its name), every 100 frames and at its end.
    """
    report = ImportReport()
    builder = RowBuilder(description)
    features = build_features(description.joint_names)
    prepared: list[tuple[str, str, str, list[dict]]] = []
    done: set[str] = set()
    if (Path(root) / "meta" / "episodes").exists():
        from policy.dataset.lerobot import LeRobotReader

        ids = [str(e.get("teleop/recording_id", "")) for e in LeRobotReader(root).episodes]
        done = {rid.rsplit(":", 2)[1] for rid in ids if rid.startswith("import:") and rid.count(":") >= 3}
    for path in paths:
        digest = _file_digest(Path(path))
        if digest in done:
            report.already.append(str(path))
            continue
        done.add(digest)  # the same file twice on one command line: once
        gaps: set[int] = set()
        frames = read_unity_frames(Path(path), mood=mood, skip_bad=skip_bad, skipped=report.skipped, gap_before=gaps)
        retargeter = Retargeter(description)
        ik = WholeBodyIK(description, IKConfig(dt=1.0 / (FPS * IK_STEPS_PER_FRAME)))
        q_prev = ik.q.copy()
        rows_by_episode: list[tuple[str, list[dict[str, Any]]]] = []
        converted = 0
        for run in _episodes_of(frames, split_on_label, gaps):
            rows: list[dict[str, Any]] = []
            for lineno, sample, _ in run:
                converted += 1
                if converted % 100 == 0 or converted == len(frames):
                    progress(converted, len(frames), file=Path(path).name)
                try:
                    targets = retargeter.retarget(sample).targets
                except InvalidTargetError as exc:
                    msg = f"{path}:{lineno}: the retargeting refuses this frame: {exc}"
                    if not skip_bad:
                        raise UnityImportError(msg) from None
                    report.skipped.append(msg)
                    if rows:  # a gap: what came before is an episode of its own
                        rows_by_episode.append((run[0][2], rows))
                        rows = []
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
            prepared.append((str(path), digest, label, rows))
    if not prepared:
        return report
    with DatasetLock(root, "import-unity"):  # refused while a recorder writes this dataset
        writer = LeRobotWriter(root, features)
        for k, (path_s, digest, label, rows) in enumerate(prepared):
            rid = f"import:{Path(path_s).name}:{digest}:{k}"
            meta = writer.append_episode(rows, label, recording_id=rid, source=f"import:{Path(path_s).name}")
            report.episodes.append(meta)
            report.frames += meta.length
    return report
