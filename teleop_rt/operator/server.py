"""The operator link: the WebSocket server the headset connects to.

Threading model
---------------
:class:`OperatorLinkServer` owns one thread running an asyncio event loop
with a ``websockets`` server. The control loop (another thread, 120 Hz) never
waits on the socket:

* :meth:`~OperatorLinkServer.latest` returns the newest valid sample: a
  reference read, no lock. Samples are immutable (frozen dataclasses,
  read-only arrays); treat ``face`` as read-only too.
* :meth:`~OperatorLinkServer.poll_events` drains a bounded deque of control
  events (a lock held for a deque swap only; overflow drops the oldest and is
  counted).
* :meth:`~OperatorLinkServer.publish_status`, :meth:`~OperatorLinkServer.send_binary`
  and :meth:`~OperatorLinkServer.send_legacy_robot_frame` serialise in the
  caller, put the payload in a one-slot mailbox per kind (newest wins) and
  wake the event loop with at most one ``call_soon_threadsafe`` per kind in
  flight. Each client has one slot per kind too, drained by its own writer
  task: a client that reads slowly, or not at all, gets only the newest
  message of each kind, never a growing queue (replaced ones are counted).

Sessions
--------
The first message of a connection decides its protocol: a v1 ``hello`` (with
the configured token) or the legacy app's greeting / a legacy frame (only
with ``allow_legacy``). Anything else is refused: an error (JSON for v1, a
text for legacy) and a close with 1008 (policy violation). One operator is
active at a time and the newest identified connection wins: a headset that
reconnects after a Wi-Fi drop takes over at once instead of waiting for the
old, half-open connection to time out; the replaced connection is closed
with 4001 and messages still arriving on it are dropped. Except: a
token-less legacy peer never replaces an authenticated v1 operator (it is
refused, ``authenticated operator active``); a v1 operator does replace a
legacy one.

Rejections
----------
Every rejected message is counted under its reason (:mod:`teleop_rt.operator.errors`),
logged (rate-limited per reason) and, for v1, answered with
``{"type": "error", "reason": ..., "detail": ...}``; it never reaches
``latest()``; the connection stays open, except for frames over
``max_message_bytes``, which websockets refuses by closing with 1009 (counted
as ``oversized``).
"""

from __future__ import annotations

import asyncio
import hmac
import itertools
import json
import logging
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed, ConnectionClosedError
from websockets.frames import CloseCode

import teleop_rt
from teleop_rt.operator import errors as R
from teleop_rt.operator.errors import RejectedMessage
from teleop_rt.operator.legacy import LegacyControl, is_legacy_control_text, parse_legacy
from teleop_rt.operator.sample import OperatorSample
from teleop_rt.operator.v1 import PROTOCOL_VERSION, Episode, Hello, Ping, parse_v1
from teleop_rt.operator.wire import decode_json

logger = logging.getLogger(__name__)

Protocol = Literal["legacy", "v1"]
EventKind = Literal["connected", "disconnected", "episode_start", "episode_stop", "recentre"]

#: Close code for a connection replaced by a newer operator (application range 4000-4999).
CLOSE_REPLACED = 4001

_CLOSE_REASONS = {CloseCode.MESSAGE_TOO_BIG: R.OVERSIZED, CloseCode.INVALID_DATA: R.INVALID_UTF8}

# Outbound kinds, in the order a writer sends what is pending, and who gets them.
_KINDS = ("reply", "robot", "robot_head", "status", "binary")
_KIND_PROTOCOLS: dict[str, tuple[Protocol, ...]] = {"robot": ("legacy",), "robot_head": ("v1",), "status": ("v1",), "binary": ("v1",)}


@dataclass(frozen=True)
class OperatorLinkConfig:
    """Configuration of :class:`OperatorLinkServer`.

    Attributes:
        host: interface to bind; the loopback by default. Binding a LAN
            interface (``0.0.0.0``) is what the headset needs, and exposes the
            link to the network: keep a token and leave legacy off there.
        port: TCP port; 0 picks a free one (read it back from ``server.port``).
        token: shared secret v1 clients send in their ``hello``. ``None``: v1
            is refused (no token, no v1). Not shown in ``repr``.
        allow_legacy: accept the authors' token-less app protocol.
        max_message_bytes: largest incoming message; websockets closes the
            connection (1009) for larger ones.
        status_hz: most status messages per second sent to one client (the
            newest wins in between); 0: no limit.
        hello_timeout_s: a connection that sends nothing identifying within
            this is refused.
        event_capacity: events kept between two :meth:`~OperatorLinkServer.poll_events`.
        allowed_origins: ``Origin`` headers accepted. The default ``()``
            accepts only clients that send none (native apps: the Quest app,
            Python clients) and refuses every web page, so that a browser tab
            cannot drive the robot through a loopback or LAN link
            (cross-site WebSocket hijacking). ``None`` disables the check.
        ping_interval_s, ping_timeout_s: websockets keepalive; a dead peer is
            dropped after about their sum. ``None`` disables.
        write_timeout_s: a send that waits longer than this (a peer that
            stopped reading: its TCP window is full) drops the connection,
            counted as ``stalled peer``. websockets' keepalive cannot catch
            that peer: its ping waits behind the same full buffer.
        close_timeout_s: how long a closing handshake may take.
        stop_timeout_s: bound on the thread join in :meth:`~OperatorLinkServer.stop`.
        log_interval_s: at most one log line per rejection reason per interval.
        ssl_context: serve TLS (``wss://``) with this context; None: plain ``ws://``.
        process_request: websockets' HTTP hook, called before each handshake
            (the WebXR page's files and same-origin check, ``teleop_rt.webxr``).
    """

    host: str = "127.0.0.1"
    port: int = 20000
    token: str | None = field(default=None, repr=False)
    allow_legacy: bool = False
    max_message_bytes: int = 65536
    status_hz: float = 10.0
    hello_timeout_s: float = 5.0
    event_capacity: int = 256
    allowed_origins: tuple[str, ...] | None = ()
    ping_interval_s: float | None = 20.0
    ping_timeout_s: float | None = 20.0
    write_timeout_s: float = 10.0
    close_timeout_s: float = 2.0
    stop_timeout_s: float = 5.0
    log_interval_s: float = 5.0
    ssl_context: Any = field(default=None, repr=False, compare=False)  # ssl.SSLContext | None
    process_request: Callable[..., Any] | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.port, int) or not 0 <= self.port <= 65535:
            raise ValueError(f"port must be in [0, 65535], got {self.port!r}")
        if self.token is not None and (not isinstance(self.token, str) or not self.token):
            raise ValueError("token must be a non-empty string or None")
        if not 1024 <= self.max_message_bytes <= 16 * 2**20:
            raise ValueError(f"max_message_bytes must be in [1 KiB, 16 MiB], got {self.max_message_bytes}")
        if self.status_hz < 0:
            raise ValueError("status_hz must be >= 0")
        if self.event_capacity < 1:
            raise ValueError("event_capacity must be >= 1")
        for name in ("hello_timeout_s", "close_timeout_s", "stop_timeout_s", "write_timeout_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0")


@dataclass(frozen=True)
class OperatorEvent:
    """A control event for the loop.

    Attributes:
        kind: ``connected`` / ``disconnected`` (an operator session began or
            ended), ``episode_start`` / ``episode_stop`` (recording brackets:
            legacy ``start_transmit`` / ``stop_transmit``, v1 ``episode``),
            ``recentre`` (v1 ``buttons.recentre`` went from released to held).
        receive_ns: ``time.monotonic_ns()`` when it happened.
        protocol: of the connection.
        connection: the connection's number (unique per server). When a newer
            operator replaces a connection, the old one's ``disconnected``
            comes after the new one's ``connected``: compare numbers.
        mood: for episode events: the v1 message's mood, or the legacy
            app's last ``ActionName`` on that connection.
        detail: the client's name and address (connected), why it ended (disconnected).
    """

    kind: EventKind
    receive_ns: int
    protocol: Protocol
    connection: int
    mood: str | None = None
    detail: str = ""


@dataclass(frozen=True)
class OperatorLinkStats:
    """A snapshot of the link's counters.

    Attributes:
        accepted: samples that reached ``latest()``.
        rejected: rejected messages and refused connections, by reason.
        connections: operator sessions started (identified connections).
        active: protocol of the active operator, or None.
        events_dropped: events lost to a full event deque.
        sent: outbound messages written to a socket, by kind (reply, robot, status, binary).
        superseded: outbound messages replaced by a newer one before they were sent, by kind.
        undeliverable: outbound messages published while no client of their protocol was active, by kind.
        unserialisable: ``publish_status`` / ``send_legacy_robot_frame`` calls whose dict was not JSON (NaN, a numpy array...).
    """

    accepted: int
    rejected: Counter[str]
    connections: int
    active: Protocol | None
    events_dropped: int
    sent: Counter[str]
    superseded: Counter[str]
    undeliverable: Counter[str]
    unserialisable: int


Payload = str | bytes | Callable[[], str]


class _Client:
    """One identified connection (lives on the event loop thread)."""

    def __init__(self, ws: ServerConnection, number: int, protocol: Protocol, name: str, peer: str) -> None:
        self.ws = ws
        self.number = number
        self.protocol: Protocol = protocol
        self.name = name
        self.peer = peer
        self.last_seq = -1
        self.recentre_held = False
        self.mood: str | None = None
        self.replaced = False
        self.stalled = False
        self.slots: dict[str, Payload] = {}
        self.wake = asyncio.Event()
        self.last_status_ns: int | None = None
        self.last_sent_ns: int | None = None  # v1: the previous sample's sent_ns

    def describe(self) -> str:
        return f"#{self.number} {self.protocol} {self.name or '?'} from {self.peer}"


class _LogLimiter:
    """At most one log line per key per interval; says how many it swallowed."""

    def __init__(self, interval_s: float) -> None:
        self._interval_ns = int(interval_s * 1e9)
        self._state: dict[str, tuple[int, int]] = {}

    def warning(self, key: str, message: str, *args: Any) -> None:
        now = time.monotonic_ns()
        last, suppressed = self._state.get(key, (None, 0))  # type: ignore[assignment]
        if last is not None and now - last < self._interval_ns:
            self._state[key] = (last, suppressed + 1)
            return
        self._state[key] = (now, 0)
        if suppressed:
            message += " (%d more like it suppressed)"
            args = (*args, suppressed)
        logger.warning(message, *args)


def _peer(ws: ServerConnection) -> str:
    try:
        address = ws.remote_address
        return f"{address[0]}:{address[1]}"
    except (TypeError, IndexError, AttributeError):
        return "?"


def _json(obj: Mapping[str, Any]) -> str:
    return json.dumps(obj, allow_nan=False, separators=(",", ":"))


class OperatorLinkServer:
    """The WebSocket server for the operator's headset (see the module docstring).

    Usage::

        with OperatorLinkServer(OperatorLinkConfig(host="0.0.0.0", token=secret)) as link:
            while running:
                sample = link.latest()
                for event in link.poll_events(): ...
                link.publish_status({"mode": "teleop"})
    """

    def __init__(self, config: OperatorLinkConfig | None = None) -> None:
        self.config = config or OperatorLinkConfig()
        self._latest: OperatorSample | None = None
        self._events: deque[OperatorEvent] = deque()
        self._events_lock = threading.Lock()
        self._stats_lock = threading.Lock()
        self._accepted = 0
        self._rejected: Counter[str] = Counter()
        self._connections = 0
        self._events_dropped = 0
        self._sent: Counter[str] = Counter()
        self._superseded: Counter[str] = Counter()
        self._undeliverable: Counter[str] = Counter()
        self._unserialisable = 0
        self._max_send_gap_ns: int | None = None  # see take_max_send_gap_ns
        # cross-thread outbox: newest payload per kind, and whether a flush is scheduled
        self._outbox_lock = threading.Lock()
        self._outbox: dict[str, Payload] = {}
        self._flush_scheduled: set[str] = set()
        # lifecycle
        self._lifecycle_lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop_requested: asyncio.Event | None = None
        self._ready = threading.Event()
        self._startup_error: BaseException | None = None
        self._stopped = False
        self._port: int | None = None
        # event-loop-thread state
        self._numbers = itertools.count(1)
        self._legacy_seq = 0
        self._active: _Client | None = None
        self._background: set[asyncio.Task[Any]] = set()
        self._log = _LogLimiter(self.config.log_interval_s)

    # ------------------------------------------------------------ lifecycle

    def start(self) -> OperatorLinkServer:
        """Bind and serve in the server's own thread; returns once listening.

        Idempotent while running.

        Raises:
            OSError: the address could not be bound.
            RuntimeError: the server was stopped (it cannot be restarted) or did not come up.
        """
        with self._lifecycle_lock:
            if self._stopped:
                raise RuntimeError("an OperatorLinkServer cannot be restarted; make a new one")
            if self._thread is not None:
                return self
            self._thread = threading.Thread(target=self._run, name="operator-link", daemon=True)
            self._thread.start()
        if not self._ready.wait(timeout=self.config.stop_timeout_s + 5.0):
            self.stop()
            raise RuntimeError("the operator link did not start in time")
        if self._startup_error is not None:
            self.stop()
            raise self._startup_error
        return self

    def stop(self) -> bool:
        """Close every connection (1001), stop the loop and join the thread (bounded by ``stop_timeout_s``).

        Idempotent. Returns:
            True if the thread ended (or never ran), False if the join timed out.
        """
        with self._lifecycle_lock:
            self._stopped = True
            thread = self._thread
        if thread is None:
            return True
        loop, stop_requested = self._loop, self._stop_requested
        if loop is not None and stop_requested is not None:
            try:
                loop.call_soon_threadsafe(stop_requested.set)
            except RuntimeError:  # loop already closed
                pass
        if thread is not threading.current_thread():
            thread.join(timeout=self.config.stop_timeout_s)
        if thread.is_alive():
            logger.error("operator link thread did not stop within %.1f s", self.config.stop_timeout_s)
            return False
        return True

    def __enter__(self) -> OperatorLinkServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def port(self) -> int:
        """The bound TCP port (useful with ``port=0``).

        Raises:
            RuntimeError: before :meth:`start`.
        """
        if self._port is None:
            raise RuntimeError("the operator link is not listening")
        return self._port

    @property
    def running(self) -> bool:
        """True between a successful :meth:`start` and :meth:`stop`."""
        thread = self._thread
        return thread is not None and thread.is_alive() and self._port is not None and not self._stopped

    def _run(self) -> None:
        try:
            asyncio.run(self._main())
        except BaseException as exc:  # noqa: BLE001 - reported to start() or logged
            if not self._ready.is_set():
                self._startup_error = exc
            else:
                logger.exception("operator link event loop failed")
        finally:
            self._ready.set()
            self._port = None

    async def _main(self) -> None:
        cfg = self.config
        self._loop = asyncio.get_running_loop()
        self._stop_requested = asyncio.Event()
        origins = None if cfg.allowed_origins is None else [None, *cfg.allowed_origins]
        server: Server = await serve(
            self._handle,
            cfg.host,
            cfg.port,
            origins=origins,  # type: ignore[arg-type]
            compression=None,  # small JSON; binary frames are already compressed images; no zip bombs
            max_size=cfg.max_message_bytes,
            max_queue=16,
            ping_interval=cfg.ping_interval_s,
            ping_timeout=cfg.ping_timeout_s,
            close_timeout=cfg.close_timeout_s,
            open_timeout=cfg.hello_timeout_s,
            process_request=cfg.process_request,
            ssl=cfg.ssl_context,
        )
        try:
            self._port = int(server.sockets[0].getsockname()[1])
            if cfg.token is None:
                logger.warning("operator link: no token configured, v1 clients will be refused")
            if cfg.allow_legacy and cfg.host not in ("127.0.0.1", "::1", "localhost"):
                logger.warning("operator link: the token-less legacy protocol is enabled on %s", cfg.host)
            logger.info("operator link listening on %s:%d (legacy %s)", cfg.host, self._port, "on" if cfg.allow_legacy else "off")
            self._ready.set()
            if self._stopped:  # stop() raced start()
                return
            await self._stop_requested.wait()
        finally:
            server.close(close_connections=True)
            try:
                await asyncio.wait_for(server.wait_closed(), timeout=cfg.close_timeout_s + 1.0)
            except TimeoutError:
                logger.warning("operator link: connections did not close in time; abandoning them")

    # ------------------------------------------------------------ control-loop API

    def latest(self) -> OperatorSample | None:
        """The newest valid sample (any connection, any protocol), or None. Never blocks."""
        return self._latest

    def poll_events(self) -> list[OperatorEvent]:
        """The control events since the previous call, oldest first."""
        with self._events_lock:
            if not self._events:
                return []
            events, self._events = list(self._events), deque()
        return events

    def stats(self) -> OperatorLinkStats:
        """A consistent snapshot of the counters."""
        with self._stats_lock:
            return OperatorLinkStats(
                accepted=self._accepted,
                rejected=Counter(self._rejected),
                connections=self._connections,
                active=None if self._active is None else self._active.protocol,
                events_dropped=self._events_dropped,
                sent=Counter(self._sent),
                superseded=Counter(self._superseded),
                undeliverable=Counter(self._undeliverable),
                unserialisable=self._unserialisable,
            )

    def take_max_send_gap_ns(self) -> int | None:
        """The largest gap between the ``sent_ns`` of consecutive v1 samples that arrived since the last call (None: none).

        Tells a hold's cause: samples that arrive late or bunched still have
        their sender's regular spacing; an operator who stopped sending leaves
        a gap. Thread-safe; resets on each call (one consumer: the loop).
        """
        with self._stats_lock:
            gap, self._max_send_gap_ns = self._max_send_gap_ns, None
        return gap

    @property
    def active_protocol(self) -> Protocol | None:
        """Protocol of the connected operator, or None when nobody is connected."""
        client = self._active
        return None if client is None else client.protocol

    @property
    def active_client(self) -> tuple[Protocol, str] | None:
        """(protocol, address) of the connected operator, or None (the status panel shows it)."""
        client = self._active
        return None if client is None else (client.protocol, client.peer)

    def rejection_counts(self) -> dict[str, Any]:
        """``{"total": n, "by_reason": {reason: n}}``: what the status message's ``link_rejections`` carries."""
        with self._stats_lock:
            by_reason = dict(sorted(self._rejected.items()))
        return {"total": sum(by_reason.values()), "by_reason": by_reason}

    def publish_status(self, status: Mapping[str, Any]) -> bool:
        """Send ``{"type": "status", **status}`` to the v1 operator; newest wins, at most ``status_hz``.

        The link adds ``link_rejections`` (:meth:`rejection_counts`) so the
        operator sees what the link refused. Thread-safe and non-blocking (the
        dict is serialised here). Returns False (and counts it) if it will not
        be sent: no v1 operator is connected, the server is not running, or
        the dict is not JSON-serialisable (NaN and inf are refused).
        """
        try:
            text = _json({**status, "link_rejections": self.rejection_counts(), "type": "status"})
        except (TypeError, ValueError):
            with self._stats_lock:
                self._unserialisable += 1
            return False
        return self._post("status", text)

    def publish_robot_head(self, message: Mapping[str, Any]) -> bool:
        """Send a robot-head message (``video.head.robot_head_message``) to the v1 operator; newest wins.

        Its own slot, apart from status, so the head stream keeps its rate
        (tens of Hz) while status stays at ``status_hz``. Thread-safe,
        non-blocking; False (counted) when no v1 operator is connected or the
        dict is not JSON.
        """
        try:
            text = _json({**message, "type": "robot_head"})
        except (TypeError, ValueError):
            with self._stats_lock:
                self._unserialisable += 1
            return False
        return self._post("robot_head", text)

    def send_binary(self, data: bytes) -> bool:
        """Send one binary frame (a video frame) to the v1 operator; newest wins. Thread-safe, non-blocking.

        Returns False when no v1 operator is connected (skip encoding then).
        """
        return self._post("binary", bytes(data))

    def send_legacy_robot_frame(self, frame: Mapping[str, Any]) -> bool:
        """Send an autonomous-mode frame (from :func:`~teleop_rt.operator.legacy.legacy_robot_frame`) to the legacy app.

        Thread-safe, non-blocking, newest wins. Returns False if the frame is
        not JSON-serialisable, no legacy app is connected, or the server is not running.
        """
        try:
            text = _json(frame)
        except (TypeError, ValueError):
            with self._stats_lock:
                self._unserialisable += 1
            return False
        return self._post("robot", text)

    def pending_outbound(self) -> dict[int, dict[str, int]]:
        """Diagnostics: per connection, the pending messages per kind (0 or 1) and the socket's write buffer [bytes].

        Runs on the event loop; blocks the caller up to a second. Not for the control loop.
        """
        loop = self._loop
        if loop is None or not self.running:
            return {}

        async def snapshot() -> dict[int, dict[str, int]]:
            client = self._active
            if client is None:
                return {}
            row = {kind: int(kind in client.slots) for kind in _KINDS}
            transport = client.ws.transport
            row["write_buffer_bytes"] = transport.get_write_buffer_size() if transport is not None else 0
            return {client.number: row}

        return asyncio.run_coroutine_threadsafe(snapshot(), loop).result(timeout=1.0)

    # ------------------------------------------------------------ outbound (any thread -> loop)

    def _post(self, kind: str, payload: Payload) -> bool:
        loop = self._loop
        if loop is None or not self.running:
            return False
        client = self._active
        if client is None or client.protocol not in _KIND_PROTOCOLS[kind]:
            with self._stats_lock:
                self._undeliverable[kind] += 1
            return False
        with self._outbox_lock:
            if kind in self._outbox:
                with self._stats_lock:
                    self._superseded[kind] += 1
            self._outbox[kind] = payload
            schedule = kind not in self._flush_scheduled
            self._flush_scheduled.add(kind)
        if schedule:
            try:
                loop.call_soon_threadsafe(self._flush, kind)
            except RuntimeError:  # the loop closed under us
                return False
        return True

    def _flush(self, kind: str) -> None:
        with self._outbox_lock:
            self._flush_scheduled.discard(kind)
            payload = self._outbox.pop(kind, None)
        if payload is None:
            return
        client = self._active
        if client is None or client.protocol not in _KIND_PROTOCOLS[kind]:
            with self._stats_lock:
                self._undeliverable[kind] += 1
            return
        self._put(client, kind, payload)

    def _put(self, client: _Client, kind: str, payload: Payload) -> None:
        if kind in client.slots:
            with self._stats_lock:
                self._superseded[kind] += 1
        client.slots[kind] = payload
        client.wake.set()

    def _take(self, client: _Client, now_ns: int) -> tuple[str | None, Payload | None, float | None]:
        """The next (kind, payload) to send, or (None, None, seconds until a throttled status is due)."""
        due_s: float | None = None
        for kind in _KINDS:
            if kind not in client.slots:
                continue
            if kind == "status" and self.config.status_hz > 0 and client.last_status_ns is not None:
                period_ns = int(1e9 / self.config.status_hz)
                wait_ns = client.last_status_ns + period_ns - now_ns
                if wait_ns > 0:
                    due_s = wait_ns / 1e9
                    continue
            payload = client.slots.pop(kind)
            if kind == "status":
                client.last_status_ns = now_ns
            return kind, payload, None
        return None, None, due_s

    async def _writer(self, client: _Client) -> None:
        try:
            while True:
                client.wake.clear()
                while True:
                    kind, payload, due_s = self._take(client, time.monotonic_ns())
                    if kind is None:
                        break
                    message = payload() if callable(payload) else payload
                    try:
                        await asyncio.wait_for(client.ws.send(message), timeout=self.config.write_timeout_s)
                    except TimeoutError:  # the peer stopped reading: drop it (a close handshake would wait behind the same buffer)
                        self._count(R.STALLED)
                        self._log.warning(R.STALLED, "operator link %s: dropped, a send waited over %g s (peer not reading)", client.describe(), self.config.write_timeout_s)
                        client.stalled = True
                        if client.ws.transport is not None:
                            client.ws.transport.abort()
                        return
                    with self._stats_lock:
                        self._sent[kind] += 1
                if due_s is None:
                    await client.wake.wait()
                else:
                    try:
                        await asyncio.wait_for(client.wake.wait(), timeout=due_s)
                    except TimeoutError:
                        pass
        except ConnectionClosed:
            return

    # ------------------------------------------------------------ connections (event loop thread)

    def _count(self, reason: str) -> None:
        with self._stats_lock:
            self._rejected[reason] += 1

    def _emit(self, kind: EventKind, client: _Client, receive_ns: int, mood: str | None = None, detail: str = "") -> None:
        event = OperatorEvent(kind, receive_ns, client.protocol, client.number, mood, detail)
        with self._events_lock:
            if len(self._events) >= self.config.event_capacity:
                self._events.popleft()
                with self._stats_lock:
                    self._events_dropped += 1
            self._events.append(event)

    def _reject(self, client: _Client, rejection: RejectedMessage) -> None:
        self._count(rejection.reason)
        self._log.warning(rejection.reason, "operator link %s: rejected (%s) %s", client.describe(), rejection.reason, rejection.detail)
        if client.protocol == "v1":
            self._put(client, "reply", _json({"type": "error", "reason": rejection.reason, "detail": rejection.detail}))

    async def _refuse(self, ws: ServerConnection, protocol: Protocol | None, reason: str, detail: str) -> None:
        """Refuse an unidentified connection: an error message, then close 1008."""
        self._count(reason)
        self._log.warning("refused:" + reason, "operator link: refused %s (%s) %s", _peer(ws), reason, detail)
        try:
            if protocol == "legacy":
                await ws.send(f"error: {reason}: {detail}")
            else:
                await ws.send(_json({"type": "error", "reason": reason, "detail": detail}))
            await ws.close(CloseCode.POLICY_VIOLATION, reason)
        except ConnectionClosed:
            pass

    async def _identify(self, ws: ServerConnection, first: str | bytes, receive_ns: int) -> _Client | None:
        """Decide the protocol from the first message; refuse (and return None) if it does not qualify."""
        cfg = self.config
        number = next(self._numbers)
        peer = _peer(ws)
        legacy_first = is_legacy_control_text(first)
        obj: Any = None
        if not legacy_first:
            try:
                obj = decode_json(first)
            except RejectedMessage as exc:
                await self._refuse(ws, None, R.NO_HELLO, f"first message is not a hello ({exc})")
                return None
        if legacy_first or (isinstance(obj, dict) and "type" not in obj):
            if not cfg.allow_legacy:
                await self._refuse(ws, "legacy", R.LEGACY_DISABLED, "the token-less app protocol is disabled on this server; use protocol v1")
                return None
            return _Client(ws, number, "legacy", "legacy app", peer)
        if not (isinstance(obj, dict) and obj.get("type") == "hello"):
            await self._refuse(ws, "v1", R.NO_HELLO, 'the first message must be {"type": "hello", "version": 1, "token": ...}')
            return None
        if isinstance(first, bytes):
            await self._refuse(ws, "v1", R.BINARY_MESSAGE, "v1 messages are text")
            return None
        try:
            hello = parse_v1(obj, receive_ns)
        except RejectedMessage as exc:
            await self._refuse(ws, "v1", exc.reason, exc.detail)
            return None
        assert isinstance(hello, Hello)
        if cfg.token is None:
            await self._refuse(ws, "v1", R.NO_TOKEN_CONFIGURED, "this server has no token configured")
            return None
        if not hmac.compare_digest(hello.token.encode("utf-8"), cfg.token.encode("utf-8")):
            await self._refuse(ws, "v1", R.BAD_TOKEN, "token does not match")
            return None
        return _Client(ws, number, "v1", hello.client, peer)

    def _activate(self, client: _Client, receive_ns: int) -> None:
        previous = self._active
        self._active = client
        with self._stats_lock:
            self._connections += 1
        if previous is not None:
            previous.replaced = True
            task = asyncio.get_running_loop().create_task(previous.ws.close(CLOSE_REPLACED, "replaced by a newer operator connection"))
            self._background.add(task)
            task.add_done_callback(self._background.discard)
        logger.info("operator link: %s connected%s", client.describe(), f" (replaces #{previous.number})" if previous else "")
        self._emit("connected", client, receive_ns, detail=f"{client.name} from {client.peer}")

    async def _handle(self, ws: ServerConnection) -> None:
        client: _Client | None = None
        writer: asyncio.Task[None] | None = None
        end = "closed"
        try:
            try:
                first = await asyncio.wait_for(ws.recv(), timeout=self.config.hello_timeout_s)
            except TimeoutError:
                await self._refuse(ws, None, R.NO_HELLO, f"nothing received within {self.config.hello_timeout_s:g} s")
                return
            receive_ns = time.monotonic_ns()
            client = await self._identify(ws, first, receive_ns)
            if client is None:
                return
            active = self._active
            if client.protocol == "legacy" and active is not None and active.protocol == "v1":
                await self._refuse(ws, "legacy", R.OPERATOR_ACTIVE, f"an authenticated operator ({active.describe()}) is connected; a token-less peer cannot replace it")
                client = None  # never a session: no connected / disconnected events
                return
            self._activate(client, receive_ns)  # before the welcome: a client that has it is the active one
            if client.protocol == "v1":
                welcome = {"type": "welcome", "version": PROTOCOL_VERSION, "server": f"teleop-rt {teleop_rt.__version__}",
                           "connection": client.number, "max_message_bytes": self.config.max_message_bytes}
                await ws.send(_json(welcome))  # first, before the writer starts
            writer = asyncio.get_running_loop().create_task(self._writer(client))
            if client.protocol == "legacy":
                self._on_legacy(client, first, receive_ns)
            async for message in ws:
                receive_ns = time.monotonic_ns()
                if client.protocol == "legacy":
                    self._on_legacy(client, message, receive_ns)
                else:
                    self._on_v1(client, message, receive_ns)
        except ConnectionClosed as exc:
            sent = exc.sent
            if sent is not None and sent.code in _CLOSE_REASONS:
                reason = _CLOSE_REASONS[sent.code]
            elif sent is not None and sent.code == CloseCode.PROTOCOL_ERROR:
                reason = R.PROTOCOL_ERROR
            else:
                reason = None
            if reason is not None:
                self._count(reason)
                who = client.describe() if client else _peer(ws)
                self._log.warning(reason, "operator link %s: closed by websockets (%s) %s", who, reason, sent.reason if sent else "")
                end = reason
            elif isinstance(exc, ConnectionClosedError):
                end = f"connection lost ({exc.rcvd.code if exc.rcvd else 'no close frame'})"
            else:
                end = f"closed ({exc.rcvd.code if exc.rcvd else exc.sent.code if exc.sent else '?'})"
        finally:
            if writer is not None:
                writer.cancel()
            if client is not None:
                if client.replaced:
                    end = "replaced"
                elif client.stalled:
                    end = R.STALLED
                if self._active is client:
                    self._active = None
                logger.info("operator link: %s disconnected (%s)", client.describe(), end)
                self._emit("disconnected", client, time.monotonic_ns(), detail=end)

    def _accept(self, client: _Client, sample: OperatorSample) -> None:
        if client is not self._active:
            self._count(R.INACTIVE_CONNECTION)
            return
        with self._stats_lock:
            self._accepted += 1  # counted first: whoever sees the sample sees it counted
        self._latest = sample

    def _on_legacy(self, client: _Client, message: str | bytes, receive_ns: int) -> None:
        if client is not self._active:  # replaced: nothing it sends counts any more
            self._count(R.INACTIVE_CONNECTION)
            return
        try:
            parsed = parse_legacy(message, receive_ns, self._legacy_seq)
        except RejectedMessage as exc:
            self._reject(client, exc)
            return
        if isinstance(parsed, LegacyControl):
            if parsed.kind == "start_transmit":
                self._emit("episode_start", client, receive_ns, mood=client.mood)
            elif parsed.kind == "stop_transmit":
                self._emit("episode_stop", client, receive_ns, mood=client.mood)
            return
        self._legacy_seq += 1
        if parsed.mood is not None:
            client.mood = parsed.mood
        self._accept(client, parsed)

    def _on_v1(self, client: _Client, message: str | bytes, receive_ns: int) -> None:
        if client is not self._active:  # replaced: nothing it sends counts any more
            self._count(R.INACTIVE_CONNECTION)
            return
        if isinstance(message, bytes):
            self._reject(client, RejectedMessage(R.BINARY_MESSAGE, "v1 messages are text"))
            return
        try:
            parsed = parse_v1(decode_json(message), receive_ns)
        except RejectedMessage as exc:
            self._reject(client, exc)
            return
        if isinstance(parsed, OperatorSample):
            if parsed.seq <= client.last_seq:
                self._reject(client, RejectedMessage(R.SEQ_NOT_INCREASING, f"seq {parsed.seq} after {client.last_seq}"))
                return
            client.last_seq = parsed.seq
            if client.last_sent_ns is not None:  # the sender's own spacing: did it keep sending? (hold causes)
                with self._stats_lock:
                    gap = parsed.sent_ns - client.last_sent_ns
                    self._max_send_gap_ns = gap if self._max_send_gap_ns is None else max(self._max_send_gap_ns, gap)
            client.last_sent_ns = parsed.sent_ns
            if parsed.recentre and not client.recentre_held:
                self._emit("recentre", client, receive_ns)
            client.recentre_held = parsed.recentre
            self._accept(client, parsed)
        elif isinstance(parsed, Episode):
            self._emit("episode_start" if parsed.action == "start" else "episode_stop", client, receive_ns, mood=parsed.mood)
        elif isinstance(parsed, Ping):
            t = parsed.t
            server_receive_ns = time.time_ns()
            self._put(client, "reply", lambda: _json({"type": "pong", "t": t, "server_receive_ns": server_receive_ns, "server_send_ns": time.time_ns()}))
        elif isinstance(parsed, Hello):
            self._reject(client, RejectedMessage(R.UNEXPECTED_HELLO, "this connection already said hello"))
