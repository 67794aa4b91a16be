"""The runtime's end of its link process: the operator link's API, served by ``python -m teleop_rt.link_process``.

:class:`LinkProcess` owns the child (a :class:`~drivers.testing.DriverProcess`: SIGTERM when the runtime
dies, its stdin closes too) and the shared area it meets it in (:mod:`teleop_rt.link_wire`), and offers
what :class:`~teleop_rt.operator.server.OperatorLinkServer` offers the runtime, so the loop, the video
link and the recorder do not know which one they talk to:

- :meth:`latest` copies the ``sample`` slot (a seqlock: no lock, no waiting; a busy writer means "no new
  sample this tick") and decodes it only when its sequence changed;
- :meth:`poll_events` drains the event ring, :meth:`take_max_send_gap_ns` takes the gap the newest
  sample carries and acknowledges it (``gap_ack``);
- :meth:`publish_status`, :meth:`publish_robot_head`, :meth:`send_legacy_robot_frame` and
  :meth:`send_binary` serialise in the caller, copy into the kind's slot (newest wins; a lock per slot
  between this process's publishing threads, held for the copy) and wake the child with one byte on its
  stdin (non-blocking: a full pipe already means "wake up").

A dead child is a fault the loop sees: a watcher thread (:class:`~teleop_rt.child_restart.ChildWatcher`,
ten waitpid calls a second, never in the tick) sees it and bumps :attr:`generation`, which makes the teleop
source drop the dead session's sample (the robot holds and brakes at once), then starts a new child on the
same port with a fresh shared area after a backoff (:class:`~teleop_rt.child_restart.RestartPolicy`), up to
its budget, then gives up. The first sample of a new child carries a send gap of :data:`RESTART_SEND_GAP_NS`,
so the hold counts as the operator's: the robot moves again only when the new session engages, exactly as a
first connection does. :meth:`status_fields` says all of it (``link_process``: alive, exit code, restarts).
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from collections import Counter
from collections.abc import Mapping
from dataclasses import replace
from typing import Any

from drivers.realtime import RealtimeSettings
from drivers.testing import DriverProcess
from teleop_rt.child_restart import ChildWatcher, RestartPolicy, describe_exit
from teleop_rt.link_shm import MappedFile
from teleop_rt.link_wire import (
    CONFIG_ENV,
    ERROR_PREFIX,
    LINK_MODULE,
    MAGIC,
    OUTBOUND,
    PORT_PREFIX,
    AreaView,
    Layout,
    SampleRecord,
    config_to_json,
    decode_event,
    decode_sample,
)
from teleop_rt.operator.config import OperatorLinkConfig
from teleop_rt.operator.events import LinkProtocol, OperatorEvent
from teleop_rt.operator.handshake import to_json
from teleop_rt.operator.outbox import KIND_PROTOCOLS
from teleop_rt.operator.sample import OperatorSample
from teleop_rt.operator.stats import OperatorLinkStats
from teleop_rt.process_realtime import ChildRealtime

log = logging.getLogger(__name__)

HEARTBEAT_STALE_S = 1.0
#: The send gap the first sample of a restarted child reports: the dead session's stamps do not continue into the
#: new one, so the supervisor must count the hold as the operator's (no auto-resume; engage as a first connection)
RESTART_SEND_GAP_NS = 3600 * 10**9
_RETIRED_KEPT = 2  # dead children whose stdin stays open: a publisher that read the old fd never writes to a reused one


class _Child:
    """One child and its shared area, and what this side has read from that area (replaced whole on a restart)."""

    def __init__(self, area: MappedFile, layout: Layout, restarted: bool) -> None:
        self.area = area
        self.view = AreaView(area.buf, layout)
        self.view.magic.set(MAGIC)
        self.process: DriverProcess | None = None
        self.wake_fd: int | None = None
        self.started_s = time.monotonic()
        self.newest_pair: tuple[int, SampleRecord | None] = (0, None)  # (slot sequence, its decoded sample)
        self.gap_taken = 0
        self.restarted = restarted  # its first sample's gap is RESTART_SEND_GAP_NS
        self.dead = False  # the watcher saw it die: its sample drives nothing any more
        self.presence_seq = 0
        self.presence: tuple[LinkProtocol, str] | None = None
        self.stats_seq = 0
        self.stats: dict[str, Any] = {}


class LinkProcess:
    """``python -m teleop_rt.link_process`` and the operator link's API on this side (module docstring)."""

    def __init__(
        self,
        config: OperatorLinkConfig | None = None,
        realtime: RealtimeSettings | None = None,
        restart: RestartPolicy | None = None,
    ) -> None:
        """Args:
        config: the link's configuration (plain ``ws://``: no TLS context, no HTTP hook).
        realtime: the child's scheduling, applied by it (None: ``ChildRealtime().link``, nice 1: teleop_rt/process_realtime.py).
        restart: when a dead child is started again (None: ``RestartPolicy()``; ``max_restarts=0``: never).

        Raises:
            ValueError: a configuration with a TLS context or an HTTP hook (the WebXR page).
        """
        self.config = config or OperatorLinkConfig()
        config_to_json(self.config)  # refuses what cannot cross the process boundary, here and now
        self.layout = Layout.build()
        self._realtime = ChildRealtime().link if realtime is None else realtime
        self._child: _Child | None = None
        self._retired: list[DriverProcess] = []
        self._port: int | None = None
        self._stopped = False
        self._spawning: DriverProcess | None = None  # a restart waiting for its child's ready line (stop kills it)
        self._lock = threading.Lock()  # start / restart / stop
        self._slot_locks = {kind: threading.Lock() for kind in OUTBOUND}
        self._counts_lock = threading.Lock()
        self._undeliverable: Counter[str] = Counter()
        self._unserialisable = 0
        self._oversized: Counter[str] = Counter()
        self._bad_records = 0
        self.generation = 0  # children that died so far: a new value means the session before it is over
        self.watcher = ChildWatcher(
            "operator link", restart or RestartPolicy(), self._exit_code, self._respawn, self._died, self._silent_s, self._kill_child
        )

    # --- lifecycle ---------------------------------------------------------------------------

    def start(self) -> LinkProcess:
        """Make the shared area, start the child, wait until it listens, start watching it. Idempotent while running.

        Raises:
            OSError: the child could not bind the address (its message).
            RuntimeError: it was stopped (it cannot be restarted) or did not get ready.
        """
        with self._lock:
            if self._stopped:
                raise RuntimeError("the link process cannot be restarted; make a new one")
            if self._child is not None:
                return self
            try:
                child = self._spawn(restarted=False)
            except (OSError, RuntimeError):
                self._stopped = True
                raise
            self._adopt(child)
        self.watcher.start()
        return self

    def _spawn(self, restarted: bool) -> _Child:
        """A new area and a child that listens on it (the port the first one bound, when restarting).

        Raises:
            OSError: it could not bind. RuntimeError: it did not get ready (or :meth:`stop` killed it meanwhile).
        """
        config = self.config if self._port is None else replace(self.config, port=self._port)
        child = _Child(MappedFile.create(self.layout.size), self.layout, restarted)
        process = child.process = DriverProcess(
            ["--area", str(child.area.path), "--realtime", self._realtime.spec()],
            module=LINK_MODULE,
            env={CONFIG_ENV: config_to_json(config)},
            stdin=True,
            ready_timeout_s=self.config.stop_timeout_s + 60.0,  # a loaded machine imports slowly
        )
        if restarted:  # started from the watcher without the lock: stop() must find it to kill it
            self._spawning = process
            self._lock.release()
        try:
            process.start()
        except RuntimeError as exc:
            lines = [line for line in process.output if line.startswith(ERROR_PREFIX)]
            if lines:
                raise OSError(lines[-1].removeprefix(ERROR_PREFIX).strip()) from exc
            raise
        finally:
            child.area.unlink()  # both processes have it mapped: nothing is left in /dev/shm, whoever dies
            if restarted:
                self._lock.acquire()
                self._spawning = None
        return child

    def _adopt(self, child: _Child) -> None:
        """``child`` becomes the one the API talks to (under the lock)."""
        process = child.process
        ports = [line for line in process.output if line.startswith(PORT_PREFIX)] if process is not None else []
        if ports:
            self._port = int(ports[-1].removeprefix(PORT_PREFIX))
        proc = None if process is None else process.proc
        if proc is not None and proc.stdin is not None:
            child.wake_fd = proc.stdin.fileno()
            os.set_blocking(child.wake_fd, False)
        child.started_s = time.monotonic()
        self._child = child

    # --- the watcher's side (its thread; teleop_rt/child_restart.py) ---------------------------

    def _exit_code(self) -> int | None:
        child = self._child
        proc = None if child is None or child.process is None else child.process.proc
        return None if proc is None else proc.poll()

    def _silent_s(self) -> float | None:
        """How long the running child's heartbeat has not moved (it beats at least every 0.1 s); None: none yet."""
        child = self._child
        beat = None if child is None else child.view.heartbeat.get()
        return None if not beat else (time.monotonic_ns() - beat) / 1e9

    def _kill_child(self) -> None:
        child = self._child
        if child is not None and child.process is not None:
            child.process.kill()

    def _died(self, code: int) -> float:
        """The child is gone: its session is over (:attr:`generation`). Returns how long it had run [s]."""
        child = self._child
        if child is not None:
            child.dead = True
        self.generation += 1
        return 0.0 if child is None else time.monotonic() - child.started_s

    def _respawn(self) -> bool:
        """A new child on the same port (False: stopped meanwhile; raises OSError / RuntimeError when it fails)."""
        with self._lock:
            if self._stopped:
                return False
            child = self._spawn(restarted=True)  # releases the lock while the child starts
            if self._stopped:  # stop() came meanwhile: this one must not outlive it
                if child.process is not None:
                    child.process.kill()
                return False
            old = self._child
            self._adopt(child)
            if old is not None and old.process is not None:
                self._retire(old.process)
        return True

    def _retire(self, process: DriverProcess) -> None:
        self._retired.append(process)
        while len(self._retired) > _RETIRED_KEPT:
            self._close_stdin(self._retired.pop(0))

    @staticmethod
    def _close_stdin(process: DriverProcess) -> None:
        if process.proc is not None and process.proc.stdin is not None:
            try:
                process.proc.stdin.close()
            except OSError:
                pass

    def stop(self) -> bool:
        """Stop watching, SIGTERM the child and wait (bounded: ``stop_timeout_s`` + 2 s, then SIGKILL). Idempotent.

        A restart under way is cut short: its child is killed, and one that got ready meanwhile is killed by the
        watcher before it returns (this waits for it): nothing outlives this call.

        Returns:
            True if it ended by itself, False if it had to be killed or was not started.
        """
        with self._lock:
            self._stopped = True
            spawning = self._spawning
        if spawning is not None:
            spawning.kill()
        self.watcher.stop(timeout_s=self.config.stop_timeout_s + 70.0)  # a restart's start waits for ready at most that
        with self._lock:
            child = self._child
            retired, self._retired = self._retired, []
        for old in retired:
            self._close_stdin(old)
        process = None if child is None else child.process
        if process is None:
            return True
        code = process.terminate(timeout_s=self.config.stop_timeout_s + 2.0)
        self._close_stdin(process)
        return code == 0

    def __enter__(self) -> LinkProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def process(self) -> DriverProcess | None:
        """The current child (None before :meth:`start` and after :meth:`stop`)."""
        child = self._child
        return None if child is None or self._stopped else child.process

    @property
    def port(self) -> int:
        """The port the child bound (every restarted child binds it again).

        Raises:
            RuntimeError: before :meth:`start`.
        """
        if self._port is None:
            raise RuntimeError("the operator link is not listening")
        return self._port

    @property
    def alive(self) -> bool:
        """The child runs (``Popen.poll``: a non-blocking wait)."""
        process = self.process
        return process is not None and process.alive

    @property
    def starting(self) -> bool:
        """A restarted child is starting (waiting for its ready line)."""
        return self._spawning is not None

    @property
    def running(self) -> bool:
        return self.alive and self._port is not None

    @property
    def pid(self) -> int | None:
        process = self.process
        return None if process is None or process.proc is None else process.proc.pid

    # --- what the loop reads -----------------------------------------------------------------

    def _newest(self, child: _Child | None) -> SampleRecord | None:
        if child is None or child.dead:
            return None
        view = child.view
        known, record = child.newest_pair
        got = view.sample.read(known)
        if got is not None:
            seq, raw = got
            try:
                decoded: SampleRecord | None = decode_sample(raw)
            except ValueError:
                self._bad_records += 1
                decoded = record
            # one reference swap; a slower reader (the panel) does not put back an older sample (checked just before)
            if seq > child.newest_pair[0]:
                child.newest_pair = (seq, decoded)
        return child.newest_pair[1]

    def latest(self) -> OperatorSample | None:
        """The newest valid sample of the current child, or None. Never blocks (a copy of a few hundred bytes, a decode when it changed)."""
        record = self._newest(self._child)
        return None if record is None else record.sample

    def poll_events(self) -> list[OperatorEvent]:
        """The control events since the previous call, oldest first (one consumer)."""
        child = self._child
        if child is None:
            return []
        events = []
        for raw in child.view.events.take():
            try:
                events.append(decode_event(raw))
            except ValueError:
                self._bad_records += 1
        return events

    def take_max_send_gap_ns(self) -> int | None:
        """As :meth:`OperatorLinkServer.take_max_send_gap_ns`: the largest gap since the last call (None: none).

        A restarted child's first sample reports :data:`RESTART_SEND_GAP_NS` (module docstring)."""
        child = self._child
        record = self._newest(child)
        if child is None or record is None or record.index <= child.gap_taken:
            return None
        child.gap_taken = record.index
        child.view.gap_ack.set(record.index)
        if child.restarted:
            child.restarted = False
            return RESTART_SEND_GAP_NS
        return record.gap_ns

    def _read_presence(self) -> tuple[LinkProtocol, str] | None:
        child = self._child
        if child is None:
            return None
        got = child.view.presence.read(child.presence_seq)
        if got is not None:
            seq, raw = got
            try:
                fields = json.loads(raw)
                protocol, peer = fields["protocol"], fields["peer"]
                child.presence = None if protocol not in ("v1", "legacy") else (protocol, str(peer))
            except (ValueError, KeyError, TypeError):
                self._bad_records += 1
            child.presence_seq = seq
        if not self.alive:
            return None
        return child.presence

    @property
    def active_protocol(self) -> LinkProtocol | None:
        """Protocol of the connected operator, or None (also when the child is gone)."""
        presence = self._read_presence()
        return None if presence is None else presence[0]

    @property
    def active_client(self) -> tuple[LinkProtocol, str] | None:
        """(protocol, address) of the connected operator, or None."""
        return self._read_presence()

    def _child_stats(self) -> dict[str, Any]:
        child = self._child
        if child is None:
            return {}
        got = child.view.stats.read(child.stats_seq)
        if got is not None:
            seq, raw = got
            try:
                fields = json.loads(raw)
                if isinstance(fields, dict):
                    child.stats = fields
            except ValueError:
                self._bad_records += 1
            child.stats_seq = seq
        return child.stats

    def stats(self) -> OperatorLinkStats:
        """The current child's newest counters (at most 0.1 s old; a restarted child counts from 0) with what this side counted."""
        child = self._child
        s = self._child_stats()
        with self._counts_lock:
            undeliverable = Counter(s.get("undeliverable", {})) + self._undeliverable
            unserialisable = int(s.get("unserialisable", 0)) + self._unserialisable
        lost = child.view.events.lost if child is not None else 0
        return OperatorLinkStats(
            accepted=int(s.get("accepted", 0)),
            rejected=Counter(s.get("rejected", {})),
            connections=int(s.get("connections", 0)),
            active=self.active_protocol,
            events_dropped=int(s.get("events_dropped", 0)) + lost,
            sent=Counter(s.get("sent", {})),
            superseded=Counter(s.get("superseded", {})),
            undeliverable=undeliverable,
            unserialisable=unserialisable,
        )

    def rejection_counts(self) -> dict[str, Any]:
        """``{"total": n, "by_reason": {reason: n}}`` (the child adds them to every status message itself)."""
        by_reason = dict(sorted(self._child_stats().get("rejected", {}).items()))
        return {"total": sum(by_reason.values()), "by_reason": by_reason}

    @property
    def realtime(self) -> dict[str, Any] | None:
        """The child's scheduling as it reported it (requested, refused, policy, nice...); None before it did."""
        value = self._child_stats().get("realtime")
        return value if isinstance(value, dict) else None

    def pending_outbound(self) -> dict[int, dict[str, int]]:
        """Diagnostics of the in-process server only: {} here (the child's sockets are not visible from this side)."""
        return {}

    def status_fields(self) -> dict[str, Any]:
        """``link_process``: whether the child runs, its exit code, its heartbeat's age, its restarts, what this side counted."""
        process, child = self.process, self._child
        proc = None if process is None else process.proc
        code = None if proc is None else proc.poll()
        age_ms = None
        if child is not None and child.view.heartbeat.get():
            age_ms = round((time.monotonic_ns() - child.view.heartbeat.get()) / 1e6, 1)
        alive = self.alive and age_ms is not None and age_ms < HEARTBEAT_STALE_S * 1e3
        restarts = self.watcher.status()
        fields: dict[str, Any] = {
            "alive": alive,
            "pid": self.pid,
            "exit_code": code,
            "heartbeat_age_ms": age_ms,
            "bad_records": self._bad_records,
            "oversized": dict(self._oversized),
            **restarts,
        }
        if not alive:
            last = restarts["last_restart"]
            gone = (
                f"the operator link process is gone ({describe_exit(code) if code is not None else last['cause'] if last else 'stopped'})"
            )
            if restarts["gave_up"]:
                fields["detail"] = f"{gone} and is not restarted again: no operator input, the robot holds; restart the runtime"
            elif restarts["restarting"] or code is not None or process is None:
                fields["detail"] = f"{gone}: restarting it; the robot holds until a new session engages"
            else:
                fields["detail"] = f"the operator link process has not beaten for {age_ms} ms: its input goes stale, the robot holds"
        return {"link_process": fields}

    # --- outbound (any thread) ---------------------------------------------------------------

    def publish_status(self, status: Mapping[str, Any]) -> bool:
        """As :meth:`OperatorLinkServer.publish_status` (the child adds ``link_rejections`` and ``type``)."""
        return self._post_json("status", status)

    def publish_robot_head(self, message: Mapping[str, Any]) -> bool:
        """As :meth:`OperatorLinkServer.publish_robot_head`."""
        return self._post_json("robot_head", message)

    def send_legacy_robot_frame(self, frame: Mapping[str, Any]) -> bool:
        """As :meth:`OperatorLinkServer.send_legacy_robot_frame`."""
        return self._post_json("robot", frame)

    def send_binary(self, data: bytes) -> bool:
        """As :meth:`OperatorLinkServer.send_binary`: False when no v1 operator is connected (skip encoding then)."""
        return self._post("binary", data)

    def _post_json(self, kind: str, message: Mapping[str, Any]) -> bool:
        if not self._deliverable(kind):
            return False
        try:
            text = to_json(message)
        except (TypeError, ValueError):
            with self._counts_lock:
                self._unserialisable += 1
            return False
        return self._post(kind, text.encode())

    def _deliverable(self, kind: str) -> bool:
        presence = self._read_presence()
        if presence is None or presence[0] not in KIND_PROTOCOLS[kind]:
            with self._counts_lock:
                self._undeliverable[kind] += 1
            return False
        return True

    def _post(self, kind: str, payload: bytes) -> bool:
        child = self._child  # one child's area and pipe together (a restart swaps both at once)
        if child is None or child.wake_fd is None or (kind == "binary" and not self._deliverable(kind)):
            return False
        fd = child.wake_fd
        slot = child.view.outbound[kind]
        if len(payload) > slot.capacity:
            with self._counts_lock:
                self._oversized[kind] += 1
            return False
        with self._slot_locks[kind]:
            slot.write(payload)
        try:
            os.write(fd, b"\0")
        except BlockingIOError:  # the pipe is full of wake-ups already
            pass
        except OSError:  # the child is gone
            return False
        return True
