"""The recording writer thread: rows in through a bounded queue, journal while recording, LeRobot episode at the end.

The control loop never waits on it: :meth:`EpisodeWriter.put` is a
``put_nowait``; when the queue is full the row is counted as dropped (in
:attr:`EpisodeWriter.overflows`, in the status and in the episode's
``teleop/rows_dropped``) and logged, never silently lost. Control messages
(begin / end) use a small reserve of the queue, so a full queue of rows
cannot swallow a stop.

Heavy work (forward kinematics of a snapshot, JSON, fsync, parquet) runs on
the writer thread: an item may be a row dict or any object with a
``to_row()`` method, called there.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
import uuid
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from policy.dataset.features import MOODS, RowError, check_row
from policy.dataset.journal import JournalWriter, recover, staging_dir
from policy.dataset.lerobot import EpisodeMeta, LeRobotWriter

log = logging.getLogger(__name__)

_RESERVE = 8  # queue slots kept for begin/end


class RowSource(Protocol):
    def to_row(self) -> dict[str, Any]: ...


@dataclass(frozen=True)
class WriterConfig:
    """Settings of :class:`EpisodeWriter`."""

    queue_size: int = 256  # rows: 25 s at 10 Hz of writer stall before anything drops
    fsync_interval_s: float = 0.5  # journal fsync period: a power loss loses at most this (kill -9: only queued rows)
    min_rows: int = 1  # shorter episodes (and recovered journals) are discarded with a message
    log_interval_s: float = 5.0  # at most one overflow / bad-row log line per interval


class EpisodeWriter:
    """Owns the dataset folder while the runtime records: recovery at start, the writer thread, commits."""

    def __init__(self, root: str | Path, features: dict[str, dict[str, Any]], config: WriterConfig | None = None, robot_type: str | None = None) -> None:
        """Open (or create) the dataset and recover what an earlier run left behind.

        ``startup_messages`` says what was repaired, recovered or discarded (also logged).
        """
        self.config = config or WriterConfig()
        kwargs = {} if robot_type is None else {"robot_type": robot_type}
        self.dataset = LeRobotWriter(root, features, **kwargs)
        self.root = self.dataset.root
        self.features = features
        self.startup_messages = list(self.dataset.repairs) + recover(self.dataset, self.config.min_rows)
        for m in self.startup_messages:
            log.warning("dataset %s: %s", self.root, m)
        self._q: queue.Queue[tuple[str, Any]] = queue.Queue(self.config.queue_size + _RESERVE)
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()  # guards the counters and state below (never held while writing)
        self.overflows = 0  # rows the queue refused, all episodes
        self.rejected_rows = 0  # rows that did not fit the features (NaN, missing field)
        self.committed: deque[EpisodeMeta] = deque(maxlen=64)
        self.errors: deque[str] = deque(maxlen=64)
        self.recording_id: str | None = None
        self._episode_dropped = 0
        self._last_log = 0.0
        self.error: BaseException | None = None

    # -- lifecycle ---------------------------------------------------------------

    def start(self) -> EpisodeWriter:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="recording-writer", daemon=True)
            self._thread.start()
        return self

    def close(self, timeout_s: float = 10.0) -> None:
        """End a running episode (it is committed), finish the queue, stop the thread."""
        if self._thread is None:
            return
        if self.recording_id is not None:
            self.end()
        self._q.put(("quit", None))
        self._thread.join(timeout_s)
        self._thread = None

    def __enter__(self) -> EpisodeWriter:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the caller's side (never blocks) -------------------------------------------

    @property
    def recording(self) -> bool:
        return self.recording_id is not None

    def begin(self, mood: str, source: str = "cli", start_unix_ns: int | None = None) -> str:
        """Start an episode labelled ``mood``; returns its recording id. Ends a running one first.

        Raises:
            ValueError: ``mood`` is not one of the seven (nothing starts).
        """
        label = str(mood).strip().lower() if mood is not None else None
        if label not in MOODS:
            raise ValueError(f"cannot record: unknown mood {mood!r}; expected one of {', '.join(MOODS)}")
        if self.recording_id is not None:
            self.end()
        rid = f"{time.strftime('%Y%m%dT%H%M%S')}-{uuid.uuid4().hex[:8]}"
        header = {"recording_id": rid, "mood": label, "start_unix_ns": start_unix_ns or time.time_ns(), "source": source, "fps": self.dataset.fps}
        self._control(("begin", header))
        with self._lock:
            self.recording_id = rid
            self._episode_dropped = 0
        return rid

    def put(self, item: dict[str, Any] | RowSource) -> bool:
        """Queue one row of the running episode; False (and counted) when the queue is full or none runs."""
        if self.recording_id is None:
            return False
        if self._q.qsize() >= self.config.queue_size:
            with self._lock:
                self.overflows += 1
                self._episode_dropped += 1
            self._rate_limited("recording queue full: %d row(s) dropped so far (writer stalled?)", self.overflows)
            return False
        self._q.put_nowait(("row", item))
        return True

    def end(self) -> None:
        """Stop the running episode; the writer thread commits it."""
        if self.recording_id is None:
            return
        with self._lock:
            dropped = self._episode_dropped
            self.recording_id = None
        self._control(("end", dropped))

    def discard(self) -> None:
        """Stop the running episode and throw it away (its journal is deleted)."""
        if self.recording_id is None:
            return
        with self._lock:
            self.recording_id = None
        self._control(("discard", None))

    def _control(self, msg: tuple[str, Any]) -> None:
        try:
            self._q.put_nowait(msg)
        except queue.Full:  # only if someone floods begin/end: wait briefly rather than lose a bracket
            self._q.put(msg, timeout=1.0)

    def wait_idle(self, timeout_s: float = 10.0) -> bool:
        """Block until every queued item is handled (tests, CLI)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self._q.unfinished_tasks == 0:
                return True
            time.sleep(0.005)
        return False

    def status(self) -> dict[str, Any]:
        """Recording counters (for the headset's status message and the CLI)."""
        last = self.committed[-1] if self.committed else None
        return {
            "recording": self.recording_id is not None,
            "recording_id": self.recording_id,
            "episodes": self.dataset.total_episodes,
            "overflows": self.overflows,
            "rejected_rows": self.rejected_rows,
            "last_episode": None if last is None else {"index": last.episode_index, "mood": last.mood, "rows": last.length},
            "last_error": self.errors[-1] if self.errors else None,
        }

    def _rate_limited(self, fmt: str, *args: object) -> None:
        now = time.monotonic()
        if now - self._last_log >= self.config.log_interval_s:
            self._last_log = now
            log.warning(fmt, *args)

    # -- the writer thread -----------------------------------------------------------

    def _run(self) -> None:
        journal: JournalWriter | None = None
        header: dict[str, Any] | None = None
        rows: list[dict[str, Any]] = []
        bad = 0
        while True:
            try:
                kind, payload = self._q.get(timeout=0.1)
            except queue.Empty:
                if journal is not None:
                    journal.sync()
                continue
            try:
                if kind == "row" and journal is not None:
                    try:
                        row = check_row(payload.to_row() if hasattr(payload, "to_row") else payload, self.features)
                    except (RowError, ValueError) as exc:
                        bad += 1
                        with self._lock:
                            self.rejected_rows += 1
                        self._rate_limited("recording: row refused, episode continues: %s", exc)
                    else:
                        journal.append(row)
                        rows.append(row)
                elif kind == "begin":
                    if journal is not None:  # begin without end (cannot happen through the API): commit the earlier one
                        self._commit(journal, header, rows, bad)
                    header, rows, bad = payload, [], 0
                    path = staging_dir(self.root) / f"{header['recording_id']}.jsonl"
                    journal = JournalWriter(path, header, self.config.fsync_interval_s)
                elif kind == "end" and journal is not None:
                    self._commit(journal, header, rows, bad + int(payload))
                    journal, header, rows = None, None, []
                elif kind == "discard" and journal is not None:
                    journal.abandon()
                    journal.path.unlink(missing_ok=True)
                    log.info("recording %s discarded (%d rows)", header and header["recording_id"], len(rows))
                    journal, header, rows = None, None, []
                elif kind == "quit":
                    if journal is not None:
                        self._commit(journal, header, rows, bad)
                    return
            except Exception as exc:  # noqa: BLE001 - the thread must survive a disk error; the journal stays for recovery
                self.error = exc
                self.errors.append(f"{type(exc).__name__}: {exc}")
                log.exception("recording writer: %s", exc)
            finally:
                self._q.task_done()

    def _commit(self, journal: JournalWriter, header: dict[str, Any] | None, rows: list[dict[str, Any]], dropped: int) -> None:
        journal.close(dropped)
        assert header is not None
        if len(rows) < self.config.min_rows:
            journal.path.unlink(missing_ok=True)
            msg = f"episode {header['recording_id']} not saved: {len(rows)} row(s), fewer than {self.config.min_rows}"
            self.errors.append(msg)
            log.warning("recording: %s", msg)
            return
        meta = self.dataset.append_episode(
            rows,
            header["mood"],
            recording_id=header["recording_id"],
            start_unix_ns=header["start_unix_ns"],
            source=header["source"],
            rows_dropped=dropped,
        )
        journal.path.unlink(missing_ok=True)
        self.committed.append(meta)
        log.info("recorded episode %d (%s, %d rows, %d dropped) -> %s", meta.episode_index, meta.mood, meta.length, dropped, meta.path)
