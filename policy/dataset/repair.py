"""``repair``: what the recorder's next start would do to a dataset folder, without starting a recorder.

Takes the dataset's lock (refused while a recorder writes it), then, as
:class:`~teleop_rt.recording.writer.EpisodeWriter` does at start: removes
data files no episode references and temp files (``.tmp-*``), rewrites
derived metadata that disagrees with ``meta/episodes``, and turns every
journal in ``.recording/`` into an episode (or moves it to
``.recording/discarded/``), one message each.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from policy.dataset.journal import recover
from policy.dataset.lerobot import INFO_PATH, DatasetError, LeRobotWriter
from policy.dataset.lock import DatasetLock


def repair(
    root: str | Path, features: dict[str, dict[str, Any]] | None = None, min_rows: int = 1, min_recovered_rows: int = 2
) -> list[str]:
    """Repair ``root`` in place; returns what was done (empty: nothing to do).

    ``features``: used only when the folder has no ``meta/info.json`` yet (journals of a first take).

    Raises:
        DatasetLockedError: a live recorder writes the dataset.
        DatasetError: neither ``info.json`` nor ``features`` tells the features.
    """
    root = Path(root)
    info_file = root / INFO_PATH
    robot_type: dict[str, Any] = {}
    if info_file.exists():
        try:
            info = json.loads(info_file.read_text())
        except (OSError, ValueError) as exc:
            raise DatasetError(f"{info_file}: unreadable ({exc}); nothing repaired") from None
        features = info.get("features")
        if info.get("robot_type"):
            robot_type = {"robot_type": info["robot_type"]}
    if not isinstance(features, dict):
        raise DatasetError(f"{root}: no {INFO_PATH} and no features to create it from; nothing repaired")
    with DatasetLock(root, "repair") as lock:
        writer = LeRobotWriter(root, features, **robot_type)
        stale = lock.stale_message()
        return ([stale] if stale else []) + list(writer.repairs) + recover(writer, min_rows, min_recovered_rows)
