"""A built-in operator: plays an :class:`OperatorTrace` to the runtime over a real WebSocket.

Used by ``teleop-rt demo``, ``teleop-rt measure loop`` and the end-to-end
tests, so each of them goes through the same socket, parser and conversions
a headset does. It owns its thread: ``start()`` / ``stop()`` (bounded join).
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, Literal

from teleop_rt.demo.trace import OperatorState, OperatorTrace, legacy_frame, v1_sample
from video.packet import HEADER_SIZE

log = logging.getLogger(__name__)

StateHook = Callable[[float, OperatorState], OperatorState]


@dataclass(frozen=True)
class OperatorClientConfig:
    """What the built-in operator sends, and how fast."""

    url: str = "ws://127.0.0.1:20000"
    protocol: Literal["v1", "legacy"] = "v1"
    token: str = ""  # v1 only
    rate_hz: float = 72.0  # a Quest's rate, not a divisor of the loop's 120 Hz; the authors' app sends 10 Hz
    recentre_first: bool = True  # v1: the first sample asks to re-centre (engages the robot)
    ping_hz: float = 0.0  # v1: clock-offset pings per second (0: none); answers land in OperatorClient.pongs
    log_limit: int = 0  # v1: keep up to this many (seq, sent_ns) sends and received frame headers (0: none), for measurements

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and 0 < self.rate_hz <= 1000):
            raise ValueError(f"rate_hz must be in (0, 1000], got {self.rate_hz!r}")
        if not (math.isfinite(self.ping_hz) and 0 <= self.ping_hz <= 100):
            raise ValueError(f"ping_hz must be in [0, 100], got {self.ping_hz!r}")
        if isinstance(self.log_limit, bool) or not isinstance(self.log_limit, int) or not 0 <= self.log_limit <= 10_000_000:
            raise ValueError(f"log_limit must be an int in [0, 1e7], got {self.log_limit!r}")


@dataclass(frozen=True)
class Pong:
    """One ping / pong exchange, NTP-style: client send, server receive, server send, client receive [realtime ns]."""

    t1: int
    t2: int
    t3: int
    t4: int


@dataclass(frozen=True)
class ReceivedFrame:
    """A binary frame as the client got it: its client-clock receive time and its header bytes."""

    receive_ns: int  # the client's realtime clock
    header: bytes  # the first bytes of the frame (at most video.packet.HEADER_SIZE)


@dataclass
class OperatorClient:
    """Sends the trace at a fixed rate on absolute deadlines; collects what the server sends back."""

    config: OperatorClientConfig
    trace: OperatorTrace = field(default_factory=OperatorTrace)
    hook: StateHook | None = None  # lets a test or benchmark alter the state before sending

    def __post_init__(self) -> None:
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.sent = 0
        self.received_text: list[dict[str, object]] = []
        self.received_binary = 0
        self.error: str | None = None
        self._lock = threading.Lock()
        self.sends: list[tuple[int, int]] = []  # (seq, sent_ns) while config.log_limit allows
        self.frames: list[ReceivedFrame] = []  # while config.log_limit allows
        self.pongs: list[Pong] = []  # bounded by config.log_limit (or 1024)

    def start(self) -> None:
        """Connect and start sending in a background thread."""
        if self._thread is not None:
            return
        self._thread = threading.Thread(target=self._run, name="demo-operator", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop sending and close the connection (bounded join)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    def __enter__(self) -> OperatorClient:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def statuses(self) -> list[dict[str, object]]:
        """Status messages received so far."""
        with self._lock:
            return [m for m in self.received_text if m.get("type") == "status"]

    def _run(self) -> None:
        from websockets.sync.client import connect

        cfg = self.config
        try:
            with connect(cfg.url, open_timeout=5, close_timeout=1, max_size=2**24) as ws:
                if cfg.protocol == "v1":
                    ws.send(json.dumps({"type": "hello", "version": 1, "token": cfg.token, "client": "teleop-rt demo operator"}))
                else:
                    ws.send("Hello from Unity!")
                reader = threading.Thread(target=self._read, args=(ws,), name="demo-operator-rx", daemon=True)
                reader.start()
                period = 1.0 / cfg.rate_hz
                t0 = time.monotonic()
                k = 0
                next_ping = t0
                while not self._stop.is_set():
                    if cfg.ping_hz > 0 and cfg.protocol == "v1" and time.monotonic() >= next_ping:
                        ws.send(json.dumps({"type": "ping", "t": time.time_ns()}))
                        next_ping += 1.0 / cfg.ping_hz
                    t = k * period
                    state = self.trace.state_at(t)
                    if self.hook is not None:
                        state = self.hook(t, state)
                    if cfg.protocol == "v1":
                        sent_ns = time.time_ns()
                        ws.send(json.dumps(v1_sample(state, seq=k, sent_ns=sent_ns, recentre=cfg.recentre_first and k < 3)))
                        if len(self.sends) < cfg.log_limit:
                            self.sends.append((k, sent_ns))
                    else:
                        ws.send(json.dumps(legacy_frame(state)))
                    self.sent += 1
                    k += 1
                    delay = t0 + k * period - time.monotonic()
                    if delay > 0:
                        self._stop.wait(delay)
        except Exception as exc:  # report, never kill the process: the runtime judges the link
            self.error = f"{type(exc).__name__}: {exc}"
            log.warning("demo operator stopped: %s", self.error)

    def _read(self, ws: Iterable[str | bytes]) -> None:  # a websockets connection: its messages until it closes
        try:
            for message in ws:
                receive_ns = time.time_ns()
                if isinstance(message, bytes):
                    self.received_binary += 1
                    if len(self.frames) < self.config.log_limit:
                        self.frames.append(ReceivedFrame(receive_ns, bytes(message[:HEADER_SIZE])))
                    continue
                try:
                    parsed = json.loads(message)
                except json.JSONDecodeError:
                    parsed = {"type": "text", "text": message}
                if isinstance(parsed, dict) and parsed.get("type") == "pong":
                    self._note_pong(parsed, receive_ns)
                    continue
                with self._lock:
                    self.received_text.append(parsed if isinstance(parsed, dict) else {"type": "text", "text": message})
                    del self.received_text[:-200]  # bounded
        except Exception:  # the connection closed: reading ends with it
            return

    def _note_pong(self, pong: dict[str, Any], receive_ns: int) -> None:  # a parsed JSON object: its fields are checked here
        try:
            exchange = Pong(int(pong["t"]), int(pong["server_receive_ns"]), int(pong["server_send_ns"]), receive_ns)
        except (KeyError, TypeError, ValueError):
            log.warning("demo operator: malformed pong ignored: %r", pong)
            return
        with self._lock:
            if len(self.pongs) < max(self.config.log_limit, 1024):
                self.pongs.append(exchange)
