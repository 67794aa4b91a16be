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

A dead child leaves the newest sample where it was: it goes stale and the loop holds and brakes, and
:meth:`status_fields` says ``link_process.alive: false`` with the exit code.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from collections import Counter
from collections.abc import Mapping
from typing import Any

from drivers.realtime import RealtimeSettings
from drivers.testing import DriverProcess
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


class LinkProcess:
    """``python -m teleop_rt.link_process`` and the operator link's API on this side (module docstring)."""

    def __init__(self, config: OperatorLinkConfig | None = None, realtime: RealtimeSettings | None = None) -> None:
        """Args:
        config: the link's configuration (plain ``ws://``: no TLS context, no HTTP hook).
        realtime: the child's scheduling, applied by it (None: ``ChildRealtime().link``, nice 1: teleop_rt/process_realtime.py).

        Raises:
            ValueError: a configuration with a TLS context or an HTTP hook (the WebXR page).
        """
        self.config = config or OperatorLinkConfig()
        env = {CONFIG_ENV: config_to_json(self.config)}
        self.layout = Layout.build()
        self._area: MappedFile | None = None
        self._view: AreaView | None = None
        self._realtime = ChildRealtime().link if realtime is None else realtime
        self._env = env
        self.process: DriverProcess | None = None
        self._port: int | None = None
        self._wake_fd: int | None = None
        self._stopped = False
        self._lock = threading.Lock()  # start / stop
        self._slot_locks = {kind: threading.Lock() for kind in OUTBOUND}
        self._counts_lock = threading.Lock()
        self._undeliverable: Counter[str] = Counter()
        self._unserialisable = 0
        self._oversized: Counter[str] = Counter()
        self._newest_pair: tuple[int, SampleRecord | None] = (0, None)  # (slot sequence, its decoded sample)
        self._gap_taken = 0
        self._presence_seq = 0
        self._presence: tuple[LinkProtocol, str] | None = None
        self._stats_seq = 0
        self._stats: dict[str, Any] = {}
        self._bad_records = 0

    # --- lifecycle ---------------------------------------------------------------------------

    def start(self) -> LinkProcess:
        """Make the shared area, start the child, wait until it listens. Idempotent while running.

        Raises:
            OSError: the child could not bind the address (its message).
            RuntimeError: it was stopped (it cannot be restarted) or did not get ready.
        """
        with self._lock:
            if self._stopped:
                raise RuntimeError("the link process cannot be restarted; make a new one")
            if self.process is not None:
                return self
            area = self._area = MappedFile.create(self.layout.size)
            self._view = AreaView(area.buf, self.layout)
            self._view.magic.set(MAGIC)
            self.process = DriverProcess(
                ["--area", str(area.path), "--realtime", self._realtime.spec()],
                module=LINK_MODULE,
                env=self._env,
                stdin=True,
                ready_timeout_s=self.config.stop_timeout_s + 60.0,  # a loaded machine imports slowly
            )
            try:
                self.process.start()
            except RuntimeError as exc:
                area.unlink()
                self._stopped = True
                lines = [line for line in self.process.output if line.startswith(ERROR_PREFIX)]
                if lines:
                    raise OSError(lines[-1].removeprefix(ERROR_PREFIX).strip()) from exc
                raise
            area.unlink()  # both processes have it mapped: nothing is left in /dev/shm, whoever dies
            ports = [line for line in self.process.output if line.startswith(PORT_PREFIX)]
            self._port = int(ports[-1].removeprefix(PORT_PREFIX)) if ports else None
            proc = self.process.proc
            if proc is not None and proc.stdin is not None:
                self._wake_fd = proc.stdin.fileno()
                os.set_blocking(self._wake_fd, False)
        return self

    def stop(self) -> bool:
        """SIGTERM the child and wait (bounded: ``stop_timeout_s`` + 2 s, then SIGKILL). Idempotent.

        Returns:
            True if it ended by itself, False if it had to be killed or was not started.
        """
        with self._lock:
            self._stopped = True
            process, self.process = self.process, None
            self._wake_fd = None
        if process is None:
            return True
        code = process.terminate(timeout_s=self.config.stop_timeout_s + 2.0)
        if process.proc is not None and process.proc.stdin is not None:
            try:
                process.proc.stdin.close()
            except OSError:
                pass
        return code == 0

    def __enter__(self) -> LinkProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def port(self) -> int:
        """The port the child bound.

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
    def running(self) -> bool:
        return self.alive and self._port is not None

    @property
    def pid(self) -> int | None:
        process = self.process
        return None if process is None or process.proc is None else process.proc.pid

    # --- what the loop reads -----------------------------------------------------------------

    def _newest(self) -> SampleRecord | None:
        view = self._view
        known, record = self._newest_pair
        if view is None:
            return record
        got = view.sample.read(known)
        if got is not None:
            seq, raw = got
            try:
                decoded: SampleRecord | None = decode_sample(raw)
            except ValueError:
                self._bad_records += 1
                decoded = record
            # one reference swap; a slower reader (the panel) does not put back an older sample (checked just before)
            if seq > self._newest_pair[0]:
                self._newest_pair = (seq, decoded)
        return self._newest_pair[1]

    def latest(self) -> OperatorSample | None:
        """The newest valid sample, or None. Never blocks (a copy of a few hundred bytes, a decode when it changed)."""
        record = self._newest()
        return None if record is None else record.sample

    def poll_events(self) -> list[OperatorEvent]:
        """The control events since the previous call, oldest first (one consumer)."""
        view = self._view
        if view is None:
            return []
        events = []
        for raw in view.events.take():
            try:
                events.append(decode_event(raw))
            except ValueError:
                self._bad_records += 1
        return events

    def take_max_send_gap_ns(self) -> int | None:
        """As :meth:`OperatorLinkServer.take_max_send_gap_ns`: the largest gap since the last call (None: none)."""
        record = self._newest()
        view = self._view
        if record is None or view is None or record.index <= self._gap_taken:
            return None
        self._gap_taken = record.index
        view.gap_ack.set(record.index)
        return record.gap_ns

    def _read_presence(self) -> tuple[LinkProtocol, str] | None:
        view = self._view
        if view is None:
            return None
        got = view.presence.read(self._presence_seq)
        if got is not None:
            seq, raw = got
            try:
                fields = json.loads(raw)
                protocol, peer = fields["protocol"], fields["peer"]
                self._presence = None if protocol not in ("v1", "legacy") else (protocol, str(peer))
            except (ValueError, KeyError, TypeError):
                self._bad_records += 1
            self._presence_seq = seq
        if not self.alive:
            return None
        return self._presence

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
        view = self._view
        if view is not None:
            got = view.stats.read(self._stats_seq)
            if got is not None:
                seq, raw = got
                try:
                    fields = json.loads(raw)
                    if isinstance(fields, dict):
                        self._stats = fields
                except ValueError:
                    self._bad_records += 1
                self._stats_seq = seq
        return self._stats

    def stats(self) -> OperatorLinkStats:
        """The child's newest counters (at most 0.1 s old) with what this side counted."""
        s = self._child_stats()
        with self._counts_lock:
            undeliverable = Counter(s.get("undeliverable", {})) + self._undeliverable
            unserialisable = int(s.get("unserialisable", 0)) + self._unserialisable
        lost = self._view.events.lost if self._view is not None else 0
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
        """``link_process``: whether the child runs, its exit code, how old its heartbeat is, what this side counted."""
        process, view = self.process, self._view
        proc = None if process is None else process.proc
        code = None if proc is None else proc.poll()
        age_ms = None
        if view is not None and view.heartbeat.get():
            age_ms = round((time.monotonic_ns() - view.heartbeat.get()) / 1e6, 1)
        alive = self.alive and age_ms is not None and age_ms < HEARTBEAT_STALE_S * 1e3
        fields: dict[str, Any] = {
            "alive": alive,
            "pid": self.pid,
            "exit_code": code,
            "heartbeat_age_ms": age_ms,
            "bad_records": self._bad_records,
            "oversized": dict(self._oversized),
        }
        if not alive:
            fields["detail"] = (
                f"the operator link process is gone (exit code {code}): no operator input, the robot holds"
                if code is not None or process is None
                else f"the operator link process has not beaten for {age_ms} ms: its input goes stale, the robot holds"
            )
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
        view, fd = self._view, self._wake_fd
        if view is None or fd is None or (kind == "binary" and not self._deliverable(kind)):
            return False
        slot = view.outbound[kind]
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
