"""Demonstration recording (issue #6): 10 Hz rows on the loop's clock, a writer thread, crash-safe journals.

* :class:`~teleop_rt.recording.writer.EpisodeWriter`: the dataset folder, recovery at start, the writer thread.
* :class:`~teleop_rt.recording.recorder.Recorder`: episode brackets and 10 Hz resampling, driven once per tick.
* :class:`~teleop_rt.recording.source.RecordingSource`: wraps the loop's target source to feed the recorder.
* :class:`~teleop_rt.recording.writer_link.WriterProcess`: the writer in a process of its own
  (:mod:`~teleop_rt.recording.writer_process`), over Zenoh (:mod:`~teleop_rt.recording.wire`; issue #13).
* :mod:`~teleop_rt.recording.unity_import`, :mod:`~teleop_rt.recording.replay`, :mod:`~teleop_rt.recording.cli`.

The format is :mod:`policy.dataset` (``docs/dataset.md``).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from teleop_rt.recording.recorder import Recorder, RecorderConfig, RowBuilder, TickSnapshot
    from teleop_rt.recording.source import RecordingSource
    from teleop_rt.recording.writer import EpisodeWriter, WriterConfig

# Imported on first use (PEP 562): ``teleop-rt dataset ...`` imports the package for its CLI, and the recorder's
# imports (the operator link and its compiled JSON schemas) cost ~1 s of CPU it does not need.
_EXPORTS = {
    "Recorder": "teleop_rt.recording.recorder",
    "RecorderConfig": "teleop_rt.recording.recorder",
    "RowBuilder": "teleop_rt.recording.recorder",
    "TickSnapshot": "teleop_rt.recording.recorder",
    "RecordingSource": "teleop_rt.recording.source",
    "EpisodeWriter": "teleop_rt.recording.writer",
    "WriterConfig": "teleop_rt.recording.writer",
}


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)


__all__ = ["EpisodeWriter", "Recorder", "RecorderConfig", "RecordingSource", "RowBuilder", "TickSnapshot", "WriterConfig"]
