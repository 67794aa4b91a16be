"""The crash-safe journal of an episode being recorded, and its recovery.

While an episode records, its rows are appended to
``<root>/.recording/<recording_id>.jsonl``: one JSON object per line, each
line written to the OS as soon as it is complete (so ``kill -9`` of the
recording process loses only rows not yet handed to the writer thread) and
fsynced at least every ``fsync_interval_s`` (so a power loss loses at most
that much). Lines::

    {"journal": "teleop-rt/1", "recording_id": ..., "mood": ..., "start_unix_ns": ..., "source": ..., "fps": 10}
    {"r": {<feature>: <value or list>, ...}}          one per row, in time order ("rep": true: a repeated 10 Hz slot)
    {"end": {"rows": n, "dropped": k, "repeated": m}}  written when the episode stopped normally

On the next start, :func:`recover` turns every journal left in
``.recording/`` into an episode (a journal without its ``end`` line is a
crashed recording: its complete lines are kept, a torn last line dropped),
or moves it to ``.recording/discarded/`` when it cannot be used, and says
which in one message per journal.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from policy.dataset.features import MOODS, RowError, check_row
from policy.dataset.io import fsync_dir
from policy.dataset.lerobot import LeRobotWriter

JOURNAL_FORMAT = "teleop-rt/1"
STAGING_DIR = ".recording"
DISCARDED_DIR = "discarded"


def staging_dir(root: Path) -> Path:
    """Where journals of episodes being recorded live."""
    return Path(root) / STAGING_DIR


def _plain(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


class JournalWriter:
    """Appends rows of one episode; durable per line against kill -9, per ``fsync_interval_s`` against power loss."""

    def __init__(
        self, path: Path, header: dict[str, Any], fsync_interval_s: float = 0.5, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._clock = clock
        self._interval = fsync_interval_s
        self._f = open(self.path, "xb", buffering=0)  # unbuffered: each write() reaches the OS
        fsync_dir(self.path.parent)
        self.rows = 0
        self._write({"journal": JOURNAL_FORMAT, **header})
        self._sync()

    def _write(self, obj: dict[str, Any]) -> None:
        view = memoryview((json.dumps(obj, allow_nan=False, separators=(",", ":")) + "\n").encode("utf-8"))
        while view:  # an unbuffered write may be short (a file-size limit): the rest then raises EFBIG
            view = view[self._f.write(view) :]

    def _sync(self) -> None:
        os.fsync(self._f.fileno())
        self._last_sync = self._clock()

    def append(self, row: dict[str, Any], repeated: bool = False) -> None:
        """One checked row (numpy values allowed); ``repeated``: the row repeats a missed 10 Hz slot.

        Raises:
            OSError: the disk refused the line (ENOSPC, EFBIG); the journal may now end in a torn line.
        """
        line: dict[str, Any] = {"r": {k: _plain(v) for k, v in row.items()}}
        if repeated:
            line["rep"] = True
        self._write(line)
        self.rows += 1
        if self._clock() - self._last_sync >= self._interval:
            self._sync()

    def sync(self) -> None:
        """fsync now (the writer thread calls it when idle, so the bound holds without new rows)."""
        if not self._f.closed and self._clock() - self._last_sync >= self._interval:
            self._sync()

    def close(self, dropped: int = 0, repeated: int = 0) -> None:
        """Write the ``end`` line and close (closed even when the disk refuses the line; the error is raised)."""
        if self._f.closed:
            return
        try:
            self._write({"end": {"rows": self.rows, "dropped": int(dropped), "repeated": int(repeated)}})
            self._sync()
        finally:
            self._f.close()

    def abandon(self) -> None:
        """Close without an end line (the journal then reads as interrupted)."""
        if not self._f.closed:
            self._f.close()


@dataclass
class Journal:
    """A journal read back."""

    path: Path
    header: dict[str, Any]
    rows: list[dict[str, Any]] = field(default_factory=list)
    complete: bool = False  # the end line is there
    dropped: int = 0
    repeated: int = 0  # rows marked "rep" (repeated 10 Hz slots)
    torn: int = 0  # lines after the last good one (a torn write at the crash)


class JournalError(Exception):
    """A journal whose header cannot be read."""


def read_journal(path: Path) -> Journal:
    """Read every good line of a journal; stops at the first torn one.

    Raises:
        JournalError: no readable header line.
    """
    lines = Path(path).read_bytes().split(b"\n")
    try:
        header = json.loads(lines[0])
    except (json.JSONDecodeError, UnicodeDecodeError, IndexError):
        raise JournalError(f"{path.name}: no readable header") from None
    if not isinstance(header, dict) or header.get("journal") != JOURNAL_FORMAT:
        raise JournalError(f"{path.name}: not a {JOURNAL_FORMAT} journal")
    j = Journal(path=Path(path), header=header)
    body = lines[1:]
    for k, line in enumerate(body):
        if not line:
            continue
        try:
            obj = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError):
            j.torn = sum(1 for rest in body[k:] if rest)
            break
        if not isinstance(obj, dict):
            j.torn = sum(1 for rest in body[k:] if rest)
            break
        if "r" in obj:
            j.rows.append(obj["r"])
            j.repeated += bool(obj.get("rep"))
        elif "end" in obj:
            end = obj["end"] if isinstance(obj["end"], dict) else {}
            j.complete = True
            try:
                j.dropped = max(0, int(end.get("dropped", 0)))
            except (TypeError, ValueError):
                j.dropped = 0
            break
    return j


def _discard(path: Path, why: str) -> str:
    target = path.parent / DISCARDED_DIR
    target.mkdir(exist_ok=True)
    os.replace(path, target / path.name)
    return f"discarded interrupted recording {path.name}: {why} (kept in {STAGING_DIR}/{DISCARDED_DIR}/)"


def recover(writer: LeRobotWriter, min_rows: int = 1, min_recovered_rows: int = 2) -> list[str]:
    """Turn leftover journals into episodes or discard them; one message per journal.

    Journals are committed in the order they were started. A journal whose
    recording id is already committed (a crash after the commit, before the
    journal was removed) is simply removed. A journal cut by a crash (no
    ``end`` line) needs ``min_recovered_rows`` usable rows (default 2: a
    single row is a take killed as it started, not a demonstration); a
    finished one needs ``min_rows``.
    """
    staging = staging_dir(writer.root)
    messages: list[str] = []
    if not staging.exists():
        return messages
    committed = writer.recording_ids()
    journals: list[Journal] = []
    for path in sorted(staging.glob("*.jsonl")):
        try:
            journals.append(read_journal(path))
        except (JournalError, OSError) as exc:
            messages.append(_discard(path, str(exc)))
    journals.sort(key=lambda j: (_int(j.header.get("start_unix_ns")), j.path.name))
    for j in journals:
        path = j.path
        rid = str(j.header.get("recording_id", path.stem))
        if rid in committed:
            path.unlink()
            messages.append(f"removed journal {path.name}: episode already committed")
            continue
        mood = j.header.get("mood")
        if mood not in MOODS:
            messages.append(_discard(path, f"unknown mood {mood!r}"))
            continue
        good = []
        bad = 0
        for row in j.rows:
            try:
                good.append(check_row(row, writer.features))
            except (RowError, TypeError, ValueError):
                bad += 1
        need = min_rows if j.complete else max(min_rows, min_recovered_rows)
        if len(good) < need:
            messages.append(_discard(path, f"{len(good)} usable row(s), fewer than {need}"))
            continue
        meta = writer.append_episode(
            good,
            str(mood),
            recording_id=rid,
            start_unix_ns=_int(j.header.get("start_unix_ns")),
            source=str(j.header.get("source", "unknown")),
            recovered=not j.complete,
            rows_dropped=j.dropped + bad,
            rows_repeated=j.repeated,
        )
        path.unlink()
        fsync_dir(staging)
        state = "finished" if j.complete else f"interrupted, cut at the crash{f'; {j.torn} torn line(s) dropped' if j.torn else ''}"
        messages.append(
            f"recovered episode {meta.episode_index} ({mood}, {meta.length} rows = {meta.length / writer.fps:.1f} s) "
            f"from recording {rid} ({state})"
        )
    return messages


def pending(root: str | Path) -> list[Path]:
    """Journals waiting in ``.recording/`` (being recorded, waiting for their commit, or left by a crash)."""
    staging = staging_dir(Path(root))
    return sorted(staging.glob("*.jsonl")) if staging.exists() else []


def _int(value: Any) -> int:
    try:
        return int(value)
    except (TypeError, ValueError, OverflowError):
        return 0
