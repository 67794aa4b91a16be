"""Demonstration datasets: the LeRobot v3.0 format written and read with pyarrow, and the crash-safe journal.

* :mod:`policy.dataset.features`: what a 10 Hz row holds (names, shapes), the mood <-> task index order.
* :mod:`policy.dataset.lerobot`: :class:`LeRobotWriter` (append episodes atomically),
  :class:`LeRobotReader`, :func:`validate`.
* :mod:`policy.dataset.journal`: the per-episode journal used while recording, and :func:`recover`.
* :mod:`policy.dataset.targets`: ``action`` vectors <-> :class:`kinematics.targets.BodyTargets`.

Depends on kinematics, numpy and pyarrow only. Format documented in ``docs/dataset.md``.
"""

from policy.dataset.features import FPS, MOODS, RowError, build_features, check_row, mood_index
from policy.dataset.journal import JournalWriter, read_journal, recover, staging_dir
from policy.dataset.lerobot import DatasetError, EpisodeMeta, LeRobotReader, LeRobotWriter, validate
from policy.dataset.targets import action_vector, targets_from_action, task_vector

__all__ = [
    "FPS",
    "MOODS",
    "DatasetError",
    "EpisodeMeta",
    "JournalWriter",
    "LeRobotReader",
    "LeRobotWriter",
    "RowError",
    "action_vector",
    "build_features",
    "check_row",
    "mood_index",
    "read_journal",
    "recover",
    "staging_dir",
    "targets_from_action",
    "task_vector",
    "validate",
]
