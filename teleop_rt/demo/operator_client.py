"""A built-in operator: plays an :class:`OperatorTrace` to the runtime over a real WebSocket.

Used by ``teleop-rt demo``, ``teleop-rt measure loop`` and the end-to-end
tests, so each of them goes through the same socket, parser and conversions
a headset does. It owns its thread: ``start()`` / ``stop()`` (bounded join).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Literal

from teleop_rt.demo.trace import OperatorState, OperatorTrace, legacy_frame, v1_sample

log = logging.getLogger(__name__)

StateHook = Callable[[float, OperatorState], OperatorState]


@dataclass(frozen=True)
class OperatorClientConfig:
    """What the built-in operator sends, and how fast."""

    url: str = "ws://127.0.0.1:20000"
    protocol: Literal["v1", "legacy"] = "v1"
    token: str = ""  # v1 only
    rate_hz: float = 60.0  # a headset's tracking rate; the authors' app sends 10 Hz
    recentre_first: bool = True  # v1: the first sample asks to re-centre (engages the robot)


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
                while not self._stop.is_set():
                    t = k * period
                    state = self.trace.state_at(t)
                    if self.hook is not None:
                        state = self.hook(t, state)
                    if cfg.protocol == "v1":
                        msg = v1_sample(state, seq=k, sent_ns=time.time_ns(), recentre=cfg.recentre_first and k < 3)
                    else:
                        msg = legacy_frame(state)
                    ws.send(json.dumps(msg))
                    self.sent += 1
                    k += 1
                    delay = t0 + k * period - time.monotonic()
                    if delay > 0:
                        self._stop.wait(delay)
        except Exception as exc:  # report, never kill the process: the runtime judges the link
            self.error = f"{type(exc).__name__}: {exc}"
            log.warning("demo operator stopped: %s", self.error)

    def _read(self, ws: object) -> None:
        try:
            for message in ws:  # type: ignore[attr-defined]
                if isinstance(message, bytes):
                    self.received_binary += 1
                    continue
                try:
                    parsed = json.loads(message)
                except json.JSONDecodeError:
                    parsed = {"type": "text", "text": message}
                with self._lock:
                    self.received_text.append(parsed if isinstance(parsed, dict) else {"type": "text", "text": message})
                    del self.received_text[:-200]  # bounded
        except Exception:  # the connection closed: reading ends with it
            return
