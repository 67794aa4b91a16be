"""The runtime's end of its recording writer process: start and stop the child, hand it the takes.

:class:`WriterProcess` stands where an :class:`~teleop_rt.recording.writer.EpisodeWriter`
stands for the :class:`~teleop_rt.recording.recorder.Recorder` (``begin``,
``put``, ``end``, ``discard``, ``status``, ``recording_id``, ``failed``), and
owns ``python -m teleop_rt.recording.writer_process`` (a
:class:`~drivers.testing.DriverProcess`: SIGTERM if the runtime dies, so no
orphan) and one Zenoh session of its own that connects to the child's
loopback endpoint (whatever the robot backend; like the mood session,
teleop_rt/mood_zenoh.py).

The loop's thread never waits on it. Per 10 Hz slot :meth:`put` appends a
reference to the snapshot to a bounded queue (a few microseconds); a full
queue drops the row and counts it (``overflows``), as the in-process writer's
queue does. A thread of its own (``recording-link``) serialises each snapshot
(:func:`~teleop_rt.recording.wire.encode_snapshot`: list conversions and one
``json.dumps``, about a quarter of the in-process writer's per-row work in
this process, once per snapshot even when a stall makes it fill several
slots) and puts the messages, in order, on one reliable publisher; so neither
the serialisation nor any Zenoh call runs on the loop's thread.

A dead child (its liveliness token ``<prefix>/alive`` gone, or its process
exited) sets :attr:`failed`: the recorder ends the running take at its next
tick and says why, later starts are refused with the same sentence, and
``status()["error"]`` carries it. The robot does not hold for it: a recorder
is not a source of commands, and the take's journal (fsynced every 0.5 s by
the child) is recovered at the next start, as after any crash.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

from drivers.realtime import RealtimeSettings
from drivers.session import session_config, undeclare_all
from drivers.testing import DriverProcess, free_port
from kinematics.support.throttle import LogThrottle, suppressed_note
from policy.dataset.features import MOODS
from policy.dataset.lerobot import DatasetError
from policy.dataset.lock import DatasetLockedError
from teleop_rt.recording.recorder import TickSnapshot
from teleop_rt.recording.wire import (
    VERSION,
    RecordingKeys,
    WireError,
    encode_begin,
    encode_discard,
    encode_end,
    encode_row,
    encode_snapshot,
    parse_json,
)
from teleop_rt.recording.writer import WriterConfig, new_recording_id
from teleop_rt.recording.writer_process import PREFIX

log = logging.getLogger(__name__)

MODULE = "teleop_rt.recording.writer_process"
MAX_STATUS_BYTES = 65536
_RESERVE = 8  # queue slots kept for begin / end / discard
_COUNTS = ("episodes", "overflows", "rejected_rows", "pending_commits", "commit_failures", "journal_failures")


_Item = tuple[str, str, Any]  # (begin | row | end | discard, the take's id, what the message needs), queued by the loop


class WriterGoneError(ValueError):
    """The writer process is not running: a take cannot start (the recorder refuses it with this sentence)."""


class WriterProcess:
    """``python -m teleop_rt.recording.writer_process`` on a free loopback port, and the runtime's end of its keys."""

    def __init__(
        self,
        root: str | Path,
        robot: Path | None = None,
        config: WriterConfig | None = None,
        keys: RecordingKeys | None = None,
        realtime: RealtimeSettings | None = None,
        ready_timeout_s: float = 120.0,
        close_timeout_s: float = 120.0,
    ) -> None:
        """Args:
        root: the dataset folder (the child locks, recovers and writes it).
        robot: the robot description TOML (None: the bundled robot).
        config: the writer's settings; ``queue_size`` bounds both this side's queue and the child's.
        realtime: the child's own scheduling, applied by it (None: left as the OS gives it).
        ready_timeout_s, close_timeout_s: hang guards for the child's start (recovery included) and its last commit.
        """
        self.config = config or WriterConfig()
        self.keys = keys or RecordingKeys()
        self.root = Path(root).resolve()  # the child runs in the repository root, not our cwd
        self.close_timeout_s = close_timeout_s
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        args = ["--listen", self.endpoint, "--dataset", str(self.root), "--prefix", self.keys.prefix]
        args += ["--queue-size", str(self.config.queue_size), "--realtime", (realtime or RealtimeSettings()).spec()]
        if robot is not None:
            args += ["--robot", str(Path(robot).resolve())]
        self.process = DriverProcess(args, ready_timeout_s=ready_timeout_s, module=MODULE)
        self.startup_messages: list[str] = []
        self.recording_id: str | None = None
        self.failed: str | None = None
        self.overflows = 0  # rows this side's queue refused
        self.refused_rows = 0  # rows with a value that is not finite (the in-process writer refuses them as malformed)
        self.status_rejected = 0  # messages on the status key that were not a status
        self._q: queue.Queue[_Item | None] = queue.Queue(self.config.queue_size + _RESERVE)
        self._overflowed = 0  # rows of the running take the queue refused (the loop's thread)
        # the sender thread's: the next message counter, the newest one put, the running take's rows sent and refused,
        # the newest snapshot and its JSON (several slots share one)
        self._n = 0
        self._sent_n = -1
        self._rows = 0
        self._refused = 0
        self._last: tuple[TickSnapshot, bytes | None] | None = None
        self._status: dict[str, Any] = {}
        self._session: zenoh.Session | None = None
        self._pub: Any = None  # the input key's publisher (start())
        self._entities: list[Any] = []
        self._thread: threading.Thread | None = None
        self._throttle = LogThrottle(5.0)
        self._closed = False

    # --- lifecycle ---------------------------------------------------------------------------

    def start(self) -> WriterProcess:
        """Start the child (it locks and recovers the dataset), connect to it, start the sender thread.

        Raises:
            DatasetLockedError: another live recorder holds the dataset (nothing was touched).
            DatasetError: the folder holds a dataset with other features.
            RuntimeError: the child did not get ready (its last output is in the message).
        """
        if self._thread is not None:
            return self
        try:
            self.process.start()
        except RuntimeError:
            refused = self._said("refused ")
            if refused is not None:
                kind = DatasetLockedError if refused.get("error") == "DatasetLockedError" else DatasetError
                raise kind(str(refused.get("message"))) from None
            raise
        started = self._said("started ") or {}
        self.startup_messages = [str(m) for m in started.get("startup_messages", [])]
        for m in self.startup_messages:
            log.warning("dataset %s: %s", self.root, m)
        self._status = {"episodes": int(started.get("episodes", 0))}
        try:
            self._session = zenoh.open(session_config(connect=[self.endpoint]))
            s = self._session
            self._pub = s.declare_publisher(
                self.keys.input, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE
            )
            self._entities = [
                self._pub,
                s.declare_subscriber(self.keys.status, self._on_status),
                s.liveliness().declare_subscriber(self.keys.alive, self._on_alive, history=True),
            ]
            # the first message is the take's begin: send nothing before the child's subscriber is known here
            deadline = time.monotonic() + self.process.ready_timeout_s
            while not self._pub.matching_status.matching:  # (zenoh 1.10: a MatchingStatus, though its stub says bool)
                if time.monotonic() > deadline or not self.process.alive:
                    raise RuntimeError(f"the recording writer process at {self.endpoint} never subscribed to {self.keys.input}")
                time.sleep(0.01)
        except BaseException:
            self._close_session()
            self.process.terminate()
            raise
        self._thread = threading.Thread(target=self._send_run, name="recording-link", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """End a running take, let the child hear everything sent, then SIGTERM it (it commits, then exits); idempotent."""
        if self._closed:
            return
        self._closed = True
        if self._thread is not None:
            self.end()
            self._q.put(None)  # after everything queued
            self._thread.join(self.close_timeout_s)
            self._thread = None
            deadline = time.monotonic() + 10.0  # the child has heard the last message (a hang guard; it normally is at once)
            while self.failed is None and int(self._status.get("n", -1)) < self._sent_n and time.monotonic() < deadline:
                time.sleep(0.01)
        self._close_session()
        self.process.terminate(self.close_timeout_s)
        closed = self._said("closed ")
        if closed is not None:
            self._status = closed

    def _close_session(self) -> None:
        undeclare_all(self._entities)
        self._entities = []
        if self._session is not None:
            self._session.close()
            self._session = None

    def __enter__(self) -> WriterProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def alive(self) -> bool:
        return self.process.alive

    def _said(self, what: str) -> dict[str, Any] | None:
        """The JSON of the child's newest ``recording writer: <what>{...}`` line (None: it said none)."""
        for line in reversed(list(self.process.output)):
            if line.startswith(PREFIX + what):
                try:
                    obj = json.loads(line[len(PREFIX + what) :])
                except ValueError:
                    return None
                return obj if isinstance(obj, dict) else None
        return None

    # --- the recorder's side (the loop's thread; never blocks) --------------------------------

    @property
    def recording(self) -> bool:
        return self.recording_id is not None

    def begin(self, mood: str, source: str = "cli", start_unix_ns: int | None = None) -> str:
        """Start a take labelled ``mood``; returns its id. Ends a running one first.

        Raises:
            WriterGoneError: the writer process is not running (a ValueError: the recorder refuses the start with it).
            ValueError: ``mood`` is not one of the seven.
        """
        if self.failed is not None:
            raise WriterGoneError(self.failed)
        if self._thread is None:
            raise WriterGoneError("the recording writer process is not started")
        label = str(mood).strip().lower() if mood is not None else None
        if label not in MOODS:
            raise ValueError(f"cannot record: unknown mood {mood!r}; expected one of {', '.join(MOODS)}")
        if self.recording_id is not None:
            self.end()
        rid = new_recording_id()
        self._control(("begin", rid, (label, str(source)[:64] or "cli", start_unix_ns or time.time_ns())))
        self.recording_id, self._overflowed = rid, 0
        return rid

    def put(self, item: Any, repeated: bool = False) -> bool:
        """Queue one row (``item``: the recorder's pending row, holding its :class:`TickSnapshot`: a reference, serialised
        by the sender thread); False (and counted) when the queue is full or no take runs."""
        rid = self.recording_id
        if rid is None or self.failed is not None:
            return False
        if self._q.qsize() >= self.config.queue_size:
            self.overflows += 1
            self._overflowed += 1
            self._rate_limited("overflow", "recording link: queue full, %d row(s) dropped so far (writer process stalled?)", self.overflows)
            return False
        self._q.put_nowait(("row", rid, (item.snap, bool(repeated))))
        return True

    def end(self) -> None:
        """Stop the running take; the child journals its end and commits it."""
        rid = self.recording_id
        if rid is None:
            return
        self.recording_id = None
        if self.failed is None:
            self._control(("end", rid, self._overflowed))

    def discard(self) -> None:
        """Stop the running take and throw it away (the child deletes its journal)."""
        rid = self.recording_id
        if rid is None:
            return
        self.recording_id = None
        if self.failed is None:
            self._control(("discard", rid, None))

    def _control(self, msg: _Item) -> None:
        try:
            self._q.put_nowait(msg)
        except queue.Full:  # only if someone floods begin/end: wait briefly rather than lose a bracket
            self._q.put(msg, timeout=1.0)

    # --- the sender thread, the child's status and liveliness -------------------------------

    def _send_run(self) -> None:
        checked = time.monotonic()
        while True:
            try:
                item, idle = self._q.get(timeout=0.2), False
            except queue.Empty:
                item, idle = None, True
            if time.monotonic() - checked >= 0.2:  # besides the liveliness token: the process itself, 5 times a second
                checked = time.monotonic()
                if self.failed is None and not self.process.alive:
                    self._gone()
            if idle:
                continue
            if item is None:
                return
            if self.failed is not None:
                continue  # nobody to hear it
            msg = self._encode(item)
            if msg is None:
                continue
            try:
                self._pub.put(msg)
                self._sent_n = self._n - 1
            except Exception as exc:  # a closing session: counted as the child's death would be
                self._rate_limited("put", "recording link: put failed: %s: %s", type(exc).__name__, exc)

    def _encode(self, item: _Item) -> bytes | None:
        """One queued item as its message (sender thread); None: a row refused here (a value that is not finite)."""
        kind, rid, payload = item
        n = self._n
        if kind == "row":
            snap, repeated = payload
            if self._last is None or self._last[0] is not snap:  # a stall fills several slots with one snapshot
                try:
                    body: bytes | None = encode_snapshot(snap)
                except ValueError as exc:  # NaN / inf: what the in-process writer refuses as a malformed row
                    body = None
                    self._rate_limited("row", "recording: row refused, episode continues: a value is not finite (%s)", exc)
                self._last = (snap, body)
            body = self._last[1]
            if body is None:
                self.refused_rows += 1
                self._refused += 1
                return None
            msg = encode_row(n, rid, self._rows, repeated, body)
            self._rows += 1
        elif kind == "begin":
            mood, source, start_unix_ns = payload
            msg = encode_begin(n, rid, mood, source, start_unix_ns)
            self._rows, self._refused, self._last = 0, 0, None
        elif kind == "end":
            msg = encode_end(n, rid, self._rows, int(payload) + self._refused)
        else:
            msg = encode_discard(n, rid)
        self._n = n + 1
        return msg

    def _on_status(self, sample: zenoh.Sample) -> None:
        try:
            obj = parse_json(sample.payload.to_bytes(), MAX_STATUS_BYTES)
            if obj.get("v") != VERSION:
                raise WireError(f"version must be {VERSION}, got {obj.get('v')!r:.40}")
            for name in ("n", *_COUNTS):
                v = obj.get(name)
                if isinstance(v, bool) or not isinstance(v, int) or v < (-1 if name == "n" else 0):
                    raise WireError(f"{name} must be a counter, got {v!r:.40}")
            if obj.get("error") is not None and not isinstance(obj.get("error"), str):
                raise WireError("error must be a string or null")
        except WireError as exc:
            self.status_rejected += 1
            self._rate_limited("status", "recording link: a message on %s refused: %s", self.keys.status, exc)
            return
        self._status = obj

    def _on_alive(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE and not self._closed:
            self._gone()

    def _gone(self) -> None:
        """The child is gone: say so once; the recorder stops the take at its next tick."""
        if self.failed is not None or self._closed:
            return
        proc = self.process.proc
        code = None if proc is None else proc.poll()
        how = "its liveliness token is gone" if code is None else f"exit status {code}"
        self.failed = (
            f"the recording writer process died ({how}): recording stopped; the running take's journal is recovered "
            "at the next start (or teleop-rt dataset repair)"
        )
        log.error("recording: %s", self.failed)

    def _rate_limited(self, kind: str, fmt: str, *args: object) -> None:
        verdict = self._throttle.admit(kind)
        if verdict.log:
            log.warning(fmt + "%s", *args, suppressed_note(verdict.suppressed))

    # --- what the recorder and the runtime report ---------------------------------------------

    @property
    def disk_error(self) -> str | None:
        """The writer's current problem (None: everything reaches the disk), or why the process is gone."""
        return self.failed or self._status.get("error")

    def status(self) -> dict[str, Any]:
        """The writer's counters as :meth:`EpisodeWriter.status` gives them (as of the child's newest status, at most a
        quarter of a second old), this side's added in, and ``process``: the child and its key."""
        st = dict(self._status)
        proc = self.process.proc
        reported = st.get("wire")
        wire: dict[str, Any] = reported if isinstance(reported, dict) else {}
        return {
            "recording": self.recording_id is not None,
            "recording_id": self.recording_id,
            **{name: int(st.get(name, 0)) for name in _COUNTS},
            "overflows": int(st.get("overflows", 0)) + self.overflows,
            "rejected_rows": int(st.get("rejected_rows", 0)) + self.refused_rows,
            "error": self.disk_error,
            "last_episode": st.get("last_episode"),
            "last_error": st.get("last_error"),
            "process": {
                "alive": self.alive,
                "exit_code": None if proc is None else proc.poll(),
                "received": wire.get("received", 0),
                "rejected": wire.get("rejected", 0),
                "lost_rows": wire.get("lost_rows", 0),
                "last_refused": wire.get("last_error"),
                "status_rejected": self.status_rejected,
            },
        }

    # for the panel and tests: the same names as the in-process writer
    @property
    def rejected_rows(self) -> int:
        return int(self.status()["rejected_rows"])
