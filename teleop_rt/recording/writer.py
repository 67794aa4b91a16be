"""The recording writer: rows in through a bounded queue, journal first, the LeRobot commit behind.

The control loop never waits on it: :meth:`EpisodeWriter.put` is a
``put_nowait``; when the queue is full the row is counted as dropped (in
:attr:`EpisodeWriter.overflows`, in the status and in the episode's
``teleop/rows_dropped``) and logged, never silently lost. Control messages
(begin / end) use a small reserve of the queue, so a full queue of rows
cannot swallow a stop.

Two threads, so that committing a long take (seconds of parquet) never
leaves the next take unjournalled:

* the **journal thread** checks rows and appends them to the running
  take's journal (``.recording/<id>.jsonl``); at the take's end it writes
  the ``end`` line and hands the take (its rows, counters, journal) to
* the **commit thread**, which writes the takes as LeRobot episodes, one
  after the other in the order they ended. A commit the disk refuses
  (ENOSPC, EFBIG, ...) is reported (:meth:`status` ``error``, the
  headset's ``recording.error``) and retried with back-off; later takes
  wait behind it, each in its own journal. At :meth:`close` a take that
  still cannot be committed stays in ``.recording/`` for the next start or
  ``teleop-rt dataset repair``.

Every take is one :class:`_Take` object from ``begin`` to its commit: no
state is shared between takes, so a failure can never move rows of one
take into another.

The dataset is locked (:class:`~policy.dataset.lock.DatasetLock`) from the
constructor to :meth:`close`: a second recorder on the same folder is
refused before it repairs or recovers anything.

Heavy work (forward kinematics of a snapshot, JSON, fsync, parquet) runs on
these threads: an item may be a row dict or any object with a ``to_row()``
method, called on the journal thread.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
import uuid
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from kinematics.support.throttle import LogThrottle, suppressed_note
from policy.dataset.features import MOODS, RowError, check_row
from policy.dataset.journal import JournalWriter, recover, staging_dir
from policy.dataset.lerobot import CommittedButStale, EpisodeMeta, LeRobotWriter
from policy.dataset.lock import DatasetLock

log = logging.getLogger(__name__)

_RESERVE = 8  # queue slots kept for begin/end


def new_recording_id() -> str:
    """A take's id: ``<local time YYYYmmddTHHMMSS>-<8 hex>``."""
    return f"{time.strftime('%Y%m%dT%H%M%S')}-{uuid.uuid4().hex[:8]}"


class RowSource(Protocol):
    def to_row(self) -> dict[str, Any]: ...


@dataclass(frozen=True)
class WriterConfig:
    """Settings of :class:`EpisodeWriter`."""

    queue_size: int = 256  # rows: 25 s at 10 Hz of writer stall before anything drops
    fsync_interval_s: float = 0.5  # journal fsync period: a power loss loses at most this (kill -9: only queued rows)
    min_rows: int = 1  # shorter finished episodes are discarded with a message
    min_recovered_rows: int = 2  # shorter crashed journals are discarded at recovery (a take killed as it started)
    log_interval_s: float = 5.0  # at most one log line per kind of problem per interval
    retry_initial_s: float = 0.5  # first wait before retrying a refused commit; doubles up to retry_max_s
    retry_max_s: float = 5.0


@dataclass
class _Take:
    """One episode from ``begin`` to its commit; owned by the journal thread, then by the commit thread."""

    header: dict[str, Any]
    rows: list[dict[str, Any]] = field(default_factory=list)
    bad: int = 0  # rows refused by check_row
    repeated: int = 0
    dropped: int = 0  # rows the queue refused (counted by the caller's side)
    journal: JournalWriter | None = None
    journal_error: str | None = None  # the disk refused the journal: the take lives in memory only

    @property
    def rid(self) -> str:
        return str(self.header["recording_id"])


class EpisodeWriter:
    """Owns the dataset folder while the runtime records: lock, recovery at start, the two threads, commits."""

    def __init__(
        self, root: str | Path, features: dict[str, dict[str, Any]], config: WriterConfig | None = None, robot_type: str | None = None
    ) -> None:
        """Lock the dataset, open (or create) it and recover what an earlier run left behind.

        ``startup_messages`` says what was repaired, recovered or discarded (also logged).

        Raises:
            DatasetLockedError: another live process records into ``root`` (nothing was touched).
            DatasetError: ``root`` holds a dataset with other features.
        """
        self.config = config or WriterConfig()
        self.lock = DatasetLock(root, "recording").acquire()
        try:
            self.dataset = LeRobotWriter(root, features) if robot_type is None else LeRobotWriter(root, features, robot_type=robot_type)
            stale = self.lock.stale_message()
            self.root = self.dataset.root
            self.features = features
            self.startup_messages = ([stale] if stale else []) + list(self.dataset.repairs)
            self.startup_messages += recover(self.dataset, self.config.min_rows, self.config.min_recovered_rows)
        except BaseException:
            self.lock.release()
            raise
        for m in self.startup_messages:
            log.warning("dataset %s: %s", self.root, m)
        self._q: queue.Queue[tuple[str, Any]] = queue.Queue(self.config.queue_size + _RESERVE)
        self._commits: queue.Queue[_Take | None] = queue.Queue()
        self._thread: threading.Thread | None = None
        self._committer: threading.Thread | None = None
        self._closing = threading.Event()
        self._lock = threading.Lock()  # guards the counters and state below (never held while writing)
        self.overflows = 0  # rows the queue refused, all episodes
        self.rejected_rows = 0  # rows that did not fit the features (NaN, missing field)
        self.commit_failures = 0  # refused commit attempts (each is retried)
        self.journal_failures = 0  # journal writes the disk refused
        self.committed: deque[EpisodeMeta] = deque(maxlen=64)
        self.errors: deque[str] = deque(maxlen=64)
        self.recording_id: str | None = None
        self._episode_dropped = 0
        self._pending = 0  # takes ended and not yet committed (or given up)
        self._commit_error: str | None = None  # the commit thread's current problem (None: commits go through)
        self._journal_error: str | None = None  # a journal problem of a take not yet committed
        self._journal_error_rid: str | None = None  # ... of this take (cleared once it is committed)
        self._error_since: float | None = None
        self._log_throttle = LogThrottle(self.config.log_interval_s)
        self.error: BaseException | None = None
        # Why recording cannot go on at all (the writer process's side sets it when the process dies); in this
        # process never: the writer lives as long as the process does.
        self.failed: str | None = None

    # -- lifecycle ---------------------------------------------------------------

    def start(self) -> EpisodeWriter:
        if self._thread is None:
            self._closing.clear()
            self._committer = threading.Thread(target=self._commit_run, name="recording-commit", daemon=True)
            self._committer.start()
            self._thread = threading.Thread(target=self._run, name="recording-writer", daemon=True)
            self._thread.start()
        return self

    def close(self, timeout_s: float = 30.0) -> None:
        """End a running episode, finish the queue and the commits, stop the threads, release the lock.

        A take the disk still refuses after one more attempt stays in
        ``.recording/`` (recovered at the next start or by ``dataset repair``).
        """
        if self._thread is not None and self._committer is not None:  # started (start() makes both)
            if self.recording_id is not None:
                self.end()
            self._q.put(("quit", None))
            deadline = time.monotonic() + timeout_s
            self._thread.join(timeout_s)
            self._closing.set()  # a failing commit gets one more attempt, then waits for the next start
            self._committer.join(max(0.1, deadline - time.monotonic()))
            if self._thread.is_alive() or self._committer.is_alive():
                log.error("recording writer did not finish within %.0f s; the dataset stays locked until this process exits", timeout_s)
                return
            self._thread = self._committer = None
        self.lock.release()

    def __enter__(self) -> EpisodeWriter:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the caller's side (never blocks) -------------------------------------------

    @property
    def recording(self) -> bool:
        return self.recording_id is not None

    def begin(self, mood: str, source: str = "cli", start_unix_ns: int | None = None, recording_id: str | None = None) -> str:
        """Start an episode labelled ``mood``; returns its recording id. Ends a running one first.

        ``recording_id``: the take's id when the caller chose it (the writer process: the runtime's side names
        the take); None: a new one.

        Raises:
            ValueError: ``mood`` is not one of the seven (nothing starts).
        """
        label = str(mood).strip().lower() if mood is not None else None
        if label not in MOODS:
            raise ValueError(f"cannot record: unknown mood {mood!r}; expected one of {', '.join(MOODS)}")
        if self.recording_id is not None:
            self.end()
        rid = recording_id or new_recording_id()
        header = {
            "recording_id": rid,
            "mood": label,
            "start_unix_ns": start_unix_ns or time.time_ns(),
            "source": source,
            "fps": self.dataset.fps,
        }
        self._control(("begin", header))
        with self._lock:
            self.recording_id = rid
            self._episode_dropped = 0
        return rid

    def put(self, item: dict[str, Any] | RowSource, repeated: bool = False) -> bool:
        """Queue one row of the running episode; False (and counted) when the queue is full or none runs.

        ``repeated``: the row repeats a 10 Hz slot the loop missed (counted in the episode's ``teleop/rows_repeated``).
        """
        if self.recording_id is None:
            return False
        if self._q.qsize() >= self.config.queue_size:
            with self._lock:
                self.overflows += 1
                self._episode_dropped += 1
            self._rate_limited("overflow", "recording queue full: %d row(s) dropped so far (writer stalled?)", self.overflows)
            return False
        self._q.put_nowait(("row", (item, repeated)))
        return True

    def end(self, dropped_elsewhere: int = 0) -> None:
        """Stop the running episode; the commit thread commits it.

        ``dropped_elsewhere``: rows of the take lost before they reached this writer (the writer process: rows
        the runtime's side never sent or the wire lost), added to its ``teleop/rows_dropped``.
        """
        if self.recording_id is None:
            return
        with self._lock:
            dropped = self._episode_dropped + max(0, int(dropped_elsewhere))
            self.recording_id = None
            self._pending += 1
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
        """Block until every queued item is handled and every ended take committed (tests, CLI)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self._q.unfinished_tasks == 0 and self._commits.unfinished_tasks == 0:
                return True
            time.sleep(0.005)
        return False

    def wait_journalled(self, timeout_s: float = 10.0) -> bool:
        """Block until every queued row is in its take's journal (commits may still run behind)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self._q.unfinished_tasks == 0:
                return True
            time.sleep(0.005)
        return False

    @property
    def error_since(self) -> float | None:
        """``time.monotonic()`` when the current disk problem began (None: none)."""
        return self._error_since

    @property
    def disk_error(self) -> str | None:
        """The current problem writing the dataset (None: everything reaches the disk)."""
        return self._commit_error or self._journal_error

    def status(self) -> dict[str, Any]:
        """Recording counters (for the headset's status message and the CLI)."""
        last = self.committed[-1] if self.committed else None
        return {
            "recording": self.recording_id is not None,
            "recording_id": self.recording_id,
            "episodes": self.dataset.total_episodes,
            "overflows": self.overflows,
            "rejected_rows": self.rejected_rows,
            "pending_commits": self._pending,
            "commit_failures": self.commit_failures,
            "journal_failures": self.journal_failures,
            "error": self.disk_error,
            "last_episode": None if last is None else {"index": last.episode_index, "mood": last.mood, "rows": last.length},
            "last_error": self.errors[-1] if self.errors else None,
        }

    def _rate_limited(self, kind: str, fmt: str, *args: object) -> None:
        verdict = self._log_throttle.admit(kind)
        if verdict.log:
            log.warning(fmt + "%s", *args, suppressed_note(verdict.suppressed))

    def _problem(self, kind: str, msg: str) -> None:
        """A disk problem: remembered for the status, logged at most once per interval and kind (no traceback)."""
        with self._lock:
            if kind == "commit":
                self._commit_error = msg
            else:
                self._journal_error = msg
            if self._error_since is None:
                self._error_since = time.monotonic()
        self.errors.append(msg)
        self._rate_limited(kind, "recording: %s", msg)

    # -- the journal thread ---------------------------------------------------------

    def _run(self) -> None:
        take: _Take | None = None
        while True:
            try:
                kind, payload = self._q.get(timeout=0.1)
            except queue.Empty:
                if take is not None and take.journal is not None:
                    try:
                        take.journal.sync()
                    except OSError as exc:
                        self._journal_failed(take, exc)
                continue
            try:
                if kind == "row" and take is not None:
                    self._row(take, *payload)
                elif kind == "begin":
                    if take is not None:  # begin without end (cannot happen through the API): the earlier one is finished
                        self._finish(take)
                    take = self._open(payload)
                elif kind == "end" and take is not None:
                    take.dropped = int(payload)
                    self._finish(take)
                    take = None
                elif kind == "discard" and take is not None:
                    if take.journal is not None:
                        take.journal.abandon()
                        take.journal.path.unlink(missing_ok=True)
                    log.info("recording %s discarded (%d rows)", take.rid, len(take.rows))
                    take = None
                elif kind == "quit":
                    if take is not None:
                        self._finish(take)
                    self._commits.put(None)
                    return
            except Exception as exc:  # noqa: BLE001 - the thread must survive anything a row can do; no traceback per row
                self.error = exc
                self.errors.append(f"{type(exc).__name__}: {exc}")
                self._rate_limited("internal", "recording writer: %s: %s", type(exc).__name__, exc)
            finally:
                self._q.task_done()

    def _open(self, header: dict[str, Any]) -> _Take:
        take = _Take(header=header)
        try:
            take.journal = JournalWriter(staging_dir(self.root) / f"{take.rid}.jsonl", header, self.config.fsync_interval_s)
        except OSError as exc:
            self._journal_failed(take, exc)
        else:
            with self._lock:
                self._journal_error = None
        return take

    def _row(self, take: _Take, item: dict[str, Any] | RowSource, repeated: bool) -> None:
        try:
            row = check_row(item.to_row() if hasattr(item, "to_row") else item, self.features)
        except (RowError, ValueError) as exc:
            take.bad += 1
            with self._lock:
                self.rejected_rows += 1
            self._rate_limited("row", "recording: row refused, episode continues: %s", exc)
            return
        take.rows.append(row)
        take.repeated += bool(repeated)
        if take.journal is not None:
            try:
                take.journal.append(row, repeated)
            except OSError as exc:
                self._journal_failed(take, exc)

    def _journal_failed(self, take: _Take, exc: OSError) -> None:
        """The disk refused the journal: the take goes on in memory (its commit is still tried)."""
        with self._lock:
            self.journal_failures += 1
        if take.journal is not None:
            take.journal.abandon()
            take.journal = None
        take.journal_error = f"{type(exc).__name__}: {exc}"
        self._journal_error_rid = take.rid
        self._problem(
            "journal", f"journal of take {take.rid} refused by the disk ({exc}); the take goes on in memory only (not crash-safe)"
        )

    def _finish(self, take: _Take) -> None:
        """End line, then the take goes to the commit thread."""
        if take.journal is not None:
            try:
                take.journal.close(take.dropped + take.bad, take.repeated)
            except OSError as exc:
                self._journal_failed(take, exc)
        self._commits.put(take)

    # -- the commit thread ------------------------------------------------------------

    def _commit_run(self) -> None:
        """Commit takes in the order they ended; a refused one is retried with back-off without holding up the others.

        (A take too large for a file-size limit may never fit; later, smaller
        takes still commit. Episode indices then follow commit order;
        ``teleop/start_unix_ns`` keeps the recording order.)
        """
        waiting: list[_Take] = []
        delay = self.config.retry_initial_s
        quitting = False
        while True:
            try:
                item = self._commits.get(timeout=delay) if waiting else self._commits.get()
            except queue.Empty:
                item = None
                got = False
            else:
                got = True
                if item is None:
                    quitting = True
                else:
                    waiting.append(item)
            try:
                last_chance = quitting or self._closing.is_set()
                failed = False
                for take in list(waiting):
                    try:
                        self._commit(take)
                    except Exception as exc:  # noqa: BLE001 - ENOSPC, EFBIG, EIO...: reported and retried, never fatal
                        failed = True
                        with self._lock:
                            self.commit_failures += 1
                        self.error = exc
                        if not last_chance:
                            self._problem(
                                "commit",
                                f"commit of take {take.rid} ({take.header['mood']}, {len(take.rows)} rows) failed: {exc}; retrying in {delay:g} s",
                            )
                            continue
                        self._leave_for_recovery(take, exc)
                    waiting.remove(take)
                    with self._lock:
                        self._pending = max(0, self._pending - 1)
                    if not failed and not waiting:
                        self._commits_clear()  # before task_done: whoever waits on the commits sees the error gone
                    self._commits.task_done()  # the take's own task: wait_idle waits for its commit (or give-up)
                delay = min(delay * 2, self.config.retry_max_s) if failed else self.config.retry_initial_s
                if not failed:
                    self._commits_clear()
                if quitting:
                    return
            finally:
                if got and item is None:
                    self._commits.task_done()

    def _commit(self, take: _Take) -> None:
        path = staging_dir(self.root) / f"{take.rid}.jsonl"
        dropped = take.dropped + take.bad
        if len(take.rows) < self.config.min_rows:
            path.unlink(missing_ok=True)
            msg = f"episode {take.rid} not saved: {len(take.rows)} row(s), fewer than {self.config.min_rows}"
            self.errors.append(msg)
            log.warning("recording: %s", msg)
            return
        if take.rid in self.dataset.recording_ids():  # an earlier attempt committed it; its derived files failed
            self.dataset.rewrite_derived()
        else:
            try:
                meta = self.dataset.append_episode(
                    take.rows,
                    take.header["mood"],
                    recording_id=take.rid,
                    start_unix_ns=take.header["start_unix_ns"],
                    source=take.header["source"],
                    rows_dropped=dropped,
                    rows_repeated=take.repeated,
                )
            except CommittedButStale as exc:
                self.committed.append(exc.meta)
                raise
            self.committed.append(meta)
            log.info(
                "recorded episode %d (%s, %d rows, %d dropped, %d repeated) -> %s",
                meta.episode_index,
                meta.mood,
                meta.length,
                dropped,
                take.repeated,
                meta.path,
            )
        path.unlink(missing_ok=True)
        with self._lock:
            if take.rid == self._journal_error_rid:
                self._journal_error = self._journal_error_rid = None

    def _commits_clear(self) -> None:
        """Every waiting take is committed: the commit problem is over."""
        with self._lock:
            if self._commit_error is not None:
                log.warning("recording: commits go through again")
            self._commit_error = None
            if self._journal_error is None:
                self._error_since = None

    def _leave_for_recovery(self, take: _Take, exc: BaseException) -> None:
        """Closing with a commit the disk still refuses: make sure the take's journal is whole, for the next start."""
        path = staging_dir(self.root) / f"{take.rid}.jsonl"
        if take.journal_error is not None:  # the journal on disk is short or torn: rewrite it from memory
            tmp = path.with_name(path.name + ".rewrite")
            try:
                tmp.unlink(missing_ok=True)
                j = JournalWriter(tmp, take.header, self.config.fsync_interval_s)
                try:
                    for row in take.rows:
                        j.append(row)
                finally:
                    j.close(take.dropped + take.bad, take.repeated)
                os.replace(tmp, path)
            except OSError as exc2:
                tmp.unlink(missing_ok=True)
                msg = f"take {take.rid} lost ({len(take.rows)} rows): the disk refused both its commit ({exc}) and its journal ({exc2})"
                self.errors.append(msg)
                log.error("recording: %s", msg)
                return
        msg = f"take {take.rid} not committed ({exc}); its journal stays in .recording/ for the next start or `teleop-rt dataset repair`"
        self.errors.append(msg)
        log.error("recording: %s", msg)
