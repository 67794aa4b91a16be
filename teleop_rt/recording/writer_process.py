"""The recording writer in a process of its own: ``python -m teleop_rt.recording.writer_process``.

Issue #13: forward kinematics of each row, JSON, the journal's fsyncs and the
parquet commits must not share the control loop's interpreter lock. This
process owns the dataset (its lock, recovery at start, the
:class:`~teleop_rt.recording.writer.EpisodeWriter` and its two threads, exactly
as the runtime runs them in-process) and hears the runtime's side
(:mod:`teleop_rt.recording.writer_link`) on ``<prefix>/input``
(:mod:`teleop_rt.recording.wire`; docs/dataset.md, "The recorder's writer
process"). Each row message is checked and rebuilt into a
:class:`~teleop_rt.recording.recorder.TickSnapshot`, and the writer thread
turns it into the row with the same :class:`~teleop_rt.recording.recorder.RowBuilder`.

Start-up: it prints ``recording writer: started {json}`` (episodes, what the
recovery did), then ``recording writer: ready`` once its session, subscriber
and liveliness token ``<prefix>/alive`` are up. A dataset in use by another
recorder (or with other features) prints ``recording writer: refused {json}``
and exits 3 before touching anything. It publishes its status on
``<prefix>/status``; on SIGTERM (and when its parent dies:
:func:`drivers.testing.exit_with_parent`; SIGINT too when it is not a child of
the runtime) it closes the writer, which commits the running take, prints
``recording writer: closed {json}`` and exits 0.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import zenoh

from drivers.realtime import process_realtime
from drivers.session import session_config, undeclare_all
from kinematics.description import RobotDescription, load_description
from kinematics.errors import DescriptionError
from kinematics.support.throttle import LogThrottle, suppressed_note
from policy.dataset import build_features
from policy.dataset.lerobot import DatasetError
from teleop_rt.recording.recorder import RowBuilder, _PendingRow
from teleop_rt.recording.wire import VERSION, Message, RecordingKeys, WireError, decode_message
from teleop_rt.recording.writer import EpisodeWriter, WriterConfig

log = logging.getLogger(__name__)

PREFIX = "recording writer: "
READY_LINE = PREFIX + "ready"
STATUS_HZ = 4.0
EXIT_REFUSED = 3


class TakeInbox:
    """Applies the runtime's messages to the writer: one take at a time, rows only of the running take.

    Called on Zenoh's callback thread (serialised by a lock: the order of the key is the order of the take).
    """

    def __init__(self, writer: EpisodeWriter, description: RobotDescription, on_control: Callable[[], None] = lambda: None) -> None:
        self.writer = writer
        self.builder = RowBuilder(description)
        self.n_joints = description.n_joints
        self.on_control = on_control
        self._lock = threading.Lock()
        self._rid: str | None = None
        self._handed = 0  # rows of the running take handed to the writer (accepted or counted by its queue)
        self.last_n = -1  # the newest message counter handled
        self.received = 0
        self.rejected = 0
        self.lost_rows = 0  # rows the runtime's side sent that never arrived (or were refused here)
        self.last_error: str | None = None
        self._throttle = LogThrottle(5.0)

    def on_sample(self, sample: zenoh.Sample) -> None:
        self.handle(sample.payload.to_bytes())

    def handle(self, raw: bytes) -> None:
        control = False
        with self._lock:
            try:
                msg = decode_message(raw, self.n_joints)
                control = self._apply(msg)
            except WireError as exc:
                self._refuse(str(exc))
            else:
                self.received += 1
                self.last_n = max(self.last_n, msg.n)
        if control:
            self.on_control()

    def _apply(self, msg: Message) -> bool:
        if msg.kind == "begin":
            if self._rid is not None:  # the previous take's end never came: finish it with what arrived
                self.writer.end()
            try:
                self.writer.begin(msg.mood, source=msg.source, start_unix_ns=msg.start_unix_ns, recording_id=msg.rid)
            except ValueError as exc:
                self._rid = None
                raise WireError(str(exc)) from None
            self._rid, self._handed = msg.rid, 0
            return True
        if msg.rid != self._rid:
            raise WireError(f"a {msg.kind} message of take {msg.rid}, which is not the running one ({self._rid})")
        if msg.kind == "row":
            if msg.snap is None:  # decode_message always sets it; a check rather than an assert
                raise WireError("a row without its snapshot")
            self.writer.put(_PendingRow(self.builder, msg.snap), repeated=msg.repeated)
            self._handed += 1
            return False
        lost = max(0, msg.rows - self._handed) if msg.kind == "end" else 0
        self.lost_rows += lost
        if msg.kind == "end":
            self.writer.end(dropped_elsewhere=msg.dropped + lost)
        else:
            self.writer.discard()
        self._rid = None
        return True

    def _refuse(self, why: str) -> None:
        self.rejected += 1
        self.last_error = why
        verdict = self._throttle.admit("refused")
        if verdict.log:
            log.warning("recording writer: a message refused, nothing changed: %s%s", why, suppressed_note(verdict.suppressed))

    def status(self) -> dict[str, Any]:
        """The writer's status with this process's counters: the message on ``<prefix>/status``."""
        with self._lock:
            wire = {"received": self.received, "rejected": self.rejected, "lost_rows": self.lost_rows, "last_error": self.last_error}
            n = self.last_n
        return {"v": VERSION, "n": n, **self.writer.status(), "wire": wire, "realtime": process_realtime()}


def _json(obj: dict[str, Any]) -> str:
    return json.dumps(obj, separators=(",", ":"), default=str)


def run(
    root: Path,
    description: RobotDescription,
    zconfig: zenoh.Config,
    keys: RecordingKeys,
    stop: threading.Event,
    say: Callable[[str], None] = print,
    config: WriterConfig | None = None,
) -> int:
    """Own the dataset and serve until ``stop`` is set; returns the exit status."""
    try:
        writer = EpisodeWriter(root, build_features(description.joint_names), config)
    except (DatasetError, OSError) as exc:  # DatasetLockedError is a DatasetError
        say(PREFIX + "refused " + _json({"error": type(exc).__name__, "message": str(exc)}))
        return EXIT_REFUSED
    say(PREFIX + "started " + _json({"episodes": writer.dataset.total_episodes, "startup_messages": writer.startup_messages}))
    writer.start()
    session: zenoh.Session | None = None
    entities: list[Any] = []
    try:
        session = zenoh.open(zconfig)
        status_pub = session.declare_publisher(keys.status, congestion_control=zenoh.CongestionControl.DROP)
        entities.append(status_pub)
        wake = threading.Event()
        inbox = TakeInbox(writer, description, on_control=wake.set)
        entities.append(session.declare_subscriber(keys.input, inbox.on_sample))
        entities.append(session.liveliness().declare_token(keys.alive))  # last: present means ready
        say(READY_LINE)
        while not stop.is_set():
            wake.wait(1.0 / STATUS_HZ)
            wake.clear()
            status_pub.put(_json(inbox.status()))
        undeclare_all(entities)  # no more messages: then the writer finishes what it has
        entities = []
        writer.close()
        final = inbox.status()
        final.pop("realtime", None)
        say(PREFIX + "closed " + _json(final))
    finally:
        undeclare_all(entities)
        if writer.lock.held:
            writer.close()
        if session is not None:
            session.close()
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    from drivers.realtime import add_realtime_argument, apply_process_realtime
    from drivers.signals import stop_on_signals
    from drivers.testing import PARENT_ENV, exit_with_parent

    exit_with_parent()
    p = argparse.ArgumentParser(
        prog="python -m teleop_rt.recording.writer_process", description="the recording writer in its own process (a child of the runtime)"
    )
    p.add_argument("--dataset", type=Path, required=True, help="the LeRobot v3.0 dataset folder to record into")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="Zenoh endpoint the runtime connects to (repeatable)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="Zenoh endpoint to connect to (repeatable)")
    p.add_argument("--prefix", default=RecordingKeys.prefix, help=f"key prefix of the recording keys (default {RecordingKeys.prefix})")
    p.add_argument("--robot", type=Path, default=None, help="robot description TOML (default: the bundled robot)")
    p.add_argument("--queue-size", type=int, default=WriterConfig.queue_size, help="rows the writer queues (default 256)")
    p.add_argument("--log-level", default="WARNING")
    add_realtime_argument(p)
    args = p.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        if args.queue_size < 1:
            raise ValueError(f"--queue-size must be >= 1, got {args.queue_size}")
        keys = RecordingKeys(args.prefix)
        zconfig = session_config(listen=args.listen, connect=args.connect)
        description = load_description(args.robot)
    except (ValueError, FileNotFoundError, DescriptionError) as exc:
        p.error(str(exc))
    apply_process_realtime(args.realtime)  # before any thread starts: they inherit it
    stop = threading.Event()
    if os.environ.get(PARENT_ENV):
        # a child of the runtime: a terminal's Ctrl-C reaches the whole process group, but the runtime stops in order
        # (it ends the take, waits until this process heard it, then sends SIGTERM); so only SIGTERM stops this one
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        stop_on_signals(stop, (signal.SIGTERM,))
    else:
        stop_on_signals(stop)  # not stop.set in the handler: it can deadlock on the event's own lock (drivers/signals.py)
    say: Callable[[str], None] = lambda line: print(line, flush=True)  # noqa: E731 - one line, the parent reads it
    return run(args.dataset, description, zconfig, keys, stop, say, WriterConfig(queue_size=args.queue_size))


if __name__ == "__main__":
    sys.exit(main())
