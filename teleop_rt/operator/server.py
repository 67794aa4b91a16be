"""The operator link: the WebSocket server the headset connects to (public API, lifecycle, dispatch).

Its parts: :mod:`~teleop_rt.operator.config` (what it is configured with),
:mod:`~teleop_rt.operator.handshake` (the first message, the token),
:mod:`~teleop_rt.operator.outbox` (any thread -> the event loop, newest wins),
:mod:`~teleop_rt.operator.writer` (a client's slots, the status throttle),
:mod:`~teleop_rt.operator.events` and :mod:`~teleop_rt.operator.stats` (what the loop reads),
:mod:`~teleop_rt.operator.connection` (one identified connection),
:mod:`~teleop_rt.operator.loop_thread` (the thread that owns the event loop).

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
import itertools
import logging
import time
from collections.abc import Callable, Mapping
from typing import Any

from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from kinematics.support.throttle import LogThrottle, suppressed_note
from teleop_rt.operator import errors as R
from teleop_rt.operator.config import OperatorLinkConfig
from teleop_rt.operator.connection import Client, Payload, close_description, close_rejection, peer_of
from teleop_rt.operator.errors import RejectedMessage
from teleop_rt.operator.events import EventKind, EventQueue, LinkProtocol, OperatorEvent
from teleop_rt.operator.handshake import Identified, Refusal, error_message, identify, refuse, to_json, welcome
from teleop_rt.operator.legacy import LegacyControl, parse_legacy
from teleop_rt.operator.loop_thread import EventLoopThread
from teleop_rt.operator.outbox import Outbox
from teleop_rt.operator.sample import OperatorSample
from teleop_rt.operator.stats import LinkCounters, OperatorLinkStats
from teleop_rt.operator.v1 import Episode, Hello, Ping, parse_v1
from teleop_rt.operator.wire import decode_json
from teleop_rt.operator.writer import KINDS, put, write_loop

__all__ = ["CLOSE_REPLACED", "OperatorEvent", "OperatorLinkConfig", "OperatorLinkServer", "OperatorLinkStats"]

logger = logging.getLogger(__name__)

#: Close code for a connection replaced by a newer operator (application range 4000-4999).
CLOSE_REPLACED = 4001


class OperatorLinkServer:
    """The WebSocket server for the operator's headset (see the module docstring).

    Usage::

        with OperatorLinkServer(OperatorLinkConfig(host="0.0.0.0", token=secret)) as link:
            while running:
                sample = link.latest()
                for event in link.poll_events(): ...
                link.publish_status({"mode": "teleop"})
    """

    def __init__(
        self,
        config: OperatorLinkConfig | None = None,
        on_sample: Callable[[OperatorSample], None] | None = None,
        on_event: Callable[[OperatorEvent], None] | None = None,
        on_counters: Callable[[], None] | None = None,
    ) -> None:
        """Args:
        config: what to serve.
        on_sample, on_event: called on the event loop's thread with each accepted sample (after ``latest()``
            has it) and each event (after ``active_client`` reflects it); the link process
            (:mod:`teleop_rt.link_process`) hands them on. They must return quickly; what they raise is logged.
        on_counters: called after each count :meth:`stats` shows, on the counting thread (the link process
            writes its stats then, so whoever sees an effect sees it counted).
        """
        self.config = config or OperatorLinkConfig()
        self._on_sample = on_sample
        self._on_event = on_event
        self._latest: OperatorSample | None = None
        self._events = EventQueue(self.config.event_capacity)
        self._counters = LinkCounters(on_counters)
        self._outbox = Outbox(self._counters, lambda: self._active)  # cross-thread: newest payload per kind
        self._runner = EventLoopThread("operator-link", self._main, self.config.stop_timeout_s)
        self._port: int | None = None  # while listening
        # event-loop-thread state
        self._numbers = itertools.count(1)
        self._legacy_seq = 0
        self._active: Client | None = None
        self._background: set[asyncio.Task[Any]] = set()
        self._log_throttle = LogThrottle(self.config.log_interval_s)

    # ------------------------------------------------------------ lifecycle

    def start(self) -> OperatorLinkServer:
        """Bind and serve in the server's own thread; returns once listening.

        Idempotent while running.

        Raises:
            OSError: the address could not be bound.
            RuntimeError: the server was stopped (it cannot be restarted) or did not come up.
        """
        self._runner.start(ready_timeout_s=self.config.stop_timeout_s + 5.0)
        return self

    def stop(self) -> bool:
        """Close every connection (1001), stop the loop and join the thread (bounded by ``stop_timeout_s``).

        Idempotent. Returns:
            True if the thread ended (or never ran), False if the join timed out.
        """
        return self._runner.stop()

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
        return self._runner.alive and self._port is not None

    @property
    def event_loop_beat_ns(self) -> int | None:
        """``time.monotonic_ns()`` when the server's event loop last turned (every 0.1 s while it serves); None before."""
        return self._runner.beat_ns

    async def _main(self, ready: Callable[[], None], stop: asyncio.Event) -> None:
        cfg = self.config
        server: Server = await serve(self._handle, cfg.host, cfg.port, **cfg.websockets_options())
        try:
            self._port = int(server.sockets[0].getsockname()[1])
            if cfg.token is None:
                logger.warning("operator link: no token configured, v1 clients will be refused")
            if cfg.allow_legacy and cfg.host not in ("127.0.0.1", "::1", "localhost"):
                logger.warning("operator link: the token-less legacy protocol is enabled on %s", cfg.host)
            logger.info("operator link listening on %s:%d (legacy %s)", cfg.host, self._port, "on" if cfg.allow_legacy else "off")
            ready()
            await stop.wait()
        finally:
            server.close(close_connections=True)
            try:
                await asyncio.wait_for(server.wait_closed(), timeout=cfg.close_timeout_s + 1.0)
            except TimeoutError:
                logger.warning("operator link: connections did not close in time; abandoning them")
            self._port = None

    # ------------------------------------------------------------ control-loop API

    def latest(self) -> OperatorSample | None:
        """The newest valid sample (any connection, any protocol), or None. Never blocks."""
        return self._latest

    def poll_events(self) -> list[OperatorEvent]:
        """The control events since the previous call, oldest first."""
        return self._events.drain()

    def stats(self) -> OperatorLinkStats:
        """A consistent snapshot of the counters."""
        return self._counters.snapshot(self.active_protocol, self._events.dropped)

    def take_max_send_gap_ns(self) -> int | None:
        """The largest gap between the ``sent_ns`` of consecutive v1 samples that arrived since the last call (None: none).

        Tells a hold's cause: samples that arrive late or bunched still have
        their sender's regular spacing; an operator who stopped sending leaves
        a gap. Thread-safe; resets on each call (one consumer: the loop).
        """
        return self._counters.take_max_send_gap_ns()

    @property
    def active_protocol(self) -> LinkProtocol | None:
        """Protocol of the connected operator, or None when nobody is connected."""
        client = self._active
        return None if client is None else client.protocol

    @property
    def active_client(self) -> tuple[LinkProtocol, str] | None:
        """(protocol, address) of the connected operator, or None (the status panel shows it)."""
        client = self._active
        return None if client is None else (client.protocol, client.peer)

    def rejection_counts(self) -> dict[str, Any]:
        """``{"total": n, "by_reason": {reason: n}}``: what the status message's ``link_rejections`` carries."""
        return self._counters.rejection_counts()

    def publish_status(self, status: Mapping[str, Any]) -> bool:
        """Send ``{"type": "status", **status}`` to the v1 operator; newest wins, at most ``status_hz``.

        The link adds ``link_rejections`` (:meth:`rejection_counts`) so the
        operator sees what the link refused. Thread-safe and non-blocking (the
        dict is serialised here). Returns False (and counts it) if it will not
        be sent: no v1 operator is connected, the server is not running, or
        the dict is not JSON-serialisable (NaN and inf are refused).
        """
        return self._post_json("status", {**status, "link_rejections": self.rejection_counts(), "type": "status"})

    def publish_robot_head(self, message: Mapping[str, Any]) -> bool:
        """Send a robot-head message (``video.head.robot_head_message``) to the v1 operator; newest wins.

        Its own slot, apart from status, so the head stream keeps its rate
        (tens of Hz) while status stays at ``status_hz``. Thread-safe,
        non-blocking; False (counted) when no v1 operator is connected or the
        dict is not JSON.
        """
        return self._post_json("robot_head", {**message, "type": "robot_head"})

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
        return self._post_json("robot", frame)

    def pending_outbound(self) -> dict[int, dict[str, int]]:
        """Diagnostics: per connection, the pending messages per kind (0 or 1) and the socket's write buffer [bytes].

        Runs on the event loop; blocks the caller up to a second. Not for the control loop.
        """
        loop = self._runner.loop
        if loop is None or not self.running:
            return {}

        async def snapshot() -> dict[int, dict[str, int]]:
            client = self._active
            if client is None:
                return {}
            row = {kind: int(kind in client.slots) for kind in KINDS}
            transport = client.ws.transport
            row["write_buffer_bytes"] = transport.get_write_buffer_size() if transport is not None else 0
            return {client.number: row}

        return asyncio.run_coroutine_threadsafe(snapshot(), loop).result(timeout=1.0)

    # ------------------------------------------------------------ outbound (any thread -> loop)

    def _post_json(self, kind: str, message: Mapping[str, Any]) -> bool:
        """Serialise here, in the caller's thread; a dict that is not JSON (NaN, an array) is counted and refused."""
        try:
            text = to_json(message)
        except (TypeError, ValueError):
            self._counters.unserialisable()
            return False
        return self._post(kind, text)

    def _post(self, kind: str, payload: Payload) -> bool:
        loop = self._runner.loop
        if loop is None or not self.running:
            return False
        return self._outbox.post(loop, kind, payload)

    def _put(self, client: Client, kind: str, payload: Payload) -> None:
        if put(client, kind, payload):
            self._counters.superseded(kind)

    async def _write(self, client: Client) -> None:
        await write_loop(client, self.config.status_hz, self.config.write_timeout_s, self._counters.sent)
        if client.stalled:
            self._counters.rejected(R.STALLED)
            self._warn(
                R.STALLED,
                "operator link %s: dropped, a send waited over %g s (peer not reading)",
                client.describe(),
                self.config.write_timeout_s,
            )

    # ------------------------------------------------------------ connections (event loop thread)

    def _warn(self, key: str, message: str, *args: object) -> None:
        """A warning, at most one per key per ``log_interval_s`` (the next one says how many were held back)."""
        verdict = self._log_throttle.admit(key)
        if verdict.log:
            logger.warning(message + "%s", *args, suppressed_note(verdict.suppressed))

    def _emit(self, kind: EventKind, client: Client, receive_ns: int, mood: str | None = None, detail: str = "") -> None:
        event = OperatorEvent(kind, receive_ns, client.protocol, client.number, mood, detail)
        self._events.push(event)
        if self._on_event is not None:
            try:
                self._on_event(event)
            except Exception:
                logger.exception("operator link: the event hook failed")

    def _reject(self, client: Client, rejection: RejectedMessage) -> None:
        self._counters.rejected(rejection.reason)
        self._warn(rejection.reason, "operator link %s: rejected (%s) %s", client.describe(), rejection.reason, rejection.detail)
        if client.protocol == "v1":
            self._put(client, "reply", error_message(rejection.reason, rejection.detail))

    async def _refuse(self, ws: ServerConnection, refusal: Refusal) -> None:
        """Refuse an unidentified connection: counted, logged, an error message, then close 1008."""
        self._counters.rejected(refusal.reason)
        self._warn("refused:" + refusal.reason, "operator link: refused %s (%s) %s", peer_of(ws), refusal.reason, refusal.detail)
        await refuse(ws, refusal)

    def _activate(self, client: Client, receive_ns: int) -> None:
        previous = self._active
        self._active = client
        self._counters.connection()
        if previous is not None:
            previous.replaced = True
            task = asyncio.get_running_loop().create_task(previous.ws.close(CLOSE_REPLACED, "replaced by a newer operator connection"))
            self._background.add(task)
            task.add_done_callback(self._background.discard)
        logger.info("operator link: %s connected%s", client.describe(), f" (replaces #{previous.number})" if previous else "")
        self._emit("connected", client, receive_ns, detail=f"{client.name} from {client.peer}")

    async def _handle(self, ws: ServerConnection) -> None:
        client: Client | None = None
        writer: asyncio.Task[None] | None = None
        end = "closed"
        try:
            try:
                first = await asyncio.wait_for(ws.recv(), timeout=self.config.hello_timeout_s)
            except TimeoutError:
                await self._refuse(ws, Refusal(None, R.NO_HELLO, f"nothing received within {self.config.hello_timeout_s:g} s"))
                return
            receive_ns = time.monotonic_ns()
            number = next(self._numbers)  # every connection gets one, identified or not
            decision = identify(first, receive_ns, self.config.token, self.config.allow_legacy)
            if not isinstance(decision, Identified):
                await self._refuse(ws, decision)
                return
            active = self._active
            if decision.protocol == "legacy" and active is not None and active.protocol == "v1":
                detail = f"an authenticated operator ({active.describe()}) is connected; a token-less peer cannot replace it"
                await self._refuse(ws, Refusal("legacy", R.OPERATOR_ACTIVE, detail))  # never a session: no connected / disconnected events
                return
            client = Client(ws, number, decision.protocol, decision.name, peer_of(ws))
            self._activate(client, receive_ns)  # before the welcome: a client that has it is the active one
            if client.protocol == "v1":
                await ws.send(welcome(client.number, self.config.max_message_bytes))  # first, before the writer starts
            writer = asyncio.get_running_loop().create_task(self._write(client))
            on_message = self._on_legacy if client.protocol == "legacy" else self._on_v1
            if client.protocol == "legacy":
                on_message(client, first, receive_ns)
            async for message in ws:
                on_message(client, message, time.monotonic_ns())
        except ConnectionClosed as exc:
            reason = close_rejection(exc)
            if reason is not None:
                self._counters.rejected(reason)
                who = client.describe() if client else peer_of(ws)
                self._warn(reason, "operator link %s: closed by websockets (%s) %s", who, reason, exc.sent.reason if exc.sent else "")
                end = reason
            else:
                end = close_description(exc)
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

    # ------------------------------------------------------------ dispatch (event loop thread)

    def _accept(self, client: Client, sample: OperatorSample) -> None:
        if client is not self._active:
            self._counters.rejected(R.INACTIVE_CONNECTION)
            return
        self._counters.accepted()  # counted first: whoever sees the sample sees it counted
        self._latest = sample
        if self._on_sample is not None:
            try:
                self._on_sample(sample)
            except Exception:
                logger.exception("operator link: the sample hook failed")

    def _on_legacy(self, client: Client, message: str | bytes, receive_ns: int) -> None:
        if client is not self._active:  # replaced: nothing it sends counts any more
            self._counters.rejected(R.INACTIVE_CONNECTION)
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

    def _on_v1(self, client: Client, message: str | bytes, receive_ns: int) -> None:
        if client is not self._active:  # replaced: nothing it sends counts any more
            self._counters.rejected(R.INACTIVE_CONNECTION)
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
            if (
                client.last_sent_ns is not None and parsed.sent_ns is not None
            ):  # the sender's own spacing: did it keep sending? (hold causes)
                self._counters.send_gap(parsed.sent_ns - client.last_sent_ns)
            client.last_sent_ns = parsed.sent_ns
            recentre = parsed.recentre and not client.recentre_held
            client.recentre_held = parsed.recentre
            self._accept(client, parsed)
            if recentre:  # after latest() has the sample: whoever sees the event re-centres on it (or a newer one)
                self._emit("recentre", client, receive_ns)
        elif isinstance(parsed, Episode):
            self._emit("episode_start" if parsed.action == "start" else "episode_stop", client, receive_ns, mood=parsed.mood)
        elif isinstance(parsed, Ping):
            t = parsed.t
            server_receive_ns = time.time_ns()
            self._put(
                client,
                "reply",
                lambda: to_json({"type": "pong", "t": t, "server_receive_ns": server_receive_ns, "server_send_ns": time.time_ns()}),
            )
        elif isinstance(parsed, Hello):
            self._reject(client, RejectedMessage(R.UNEXPECTED_HELLO, "this connection already said hello"))
