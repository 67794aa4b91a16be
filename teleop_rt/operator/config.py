"""What an operator link server is configured with (:class:`OperatorLinkConfig`)."""

from __future__ import annotations

import ssl
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from websockets.typing import Origin


@dataclass(frozen=True)
class OperatorLinkConfig:
    """Configuration of :class:`~teleop_rt.operator.server.OperatorLinkServer`.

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
        event_capacity: events kept between two ``poll_events()``.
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
        stop_timeout_s: bound on the thread join in ``stop()``.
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
    ssl_context: ssl.SSLContext | None = field(default=None, repr=False, compare=False)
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
        if not self.log_interval_s >= 0:
            raise ValueError("log_interval_s must be >= 0")

    def websockets_options(self) -> dict[str, Any]:
        """The keyword arguments of ``websockets.asyncio.server.serve`` this configuration means."""
        return {
            "origins": None if self.allowed_origins is None else [None, *(Origin(o) for o in self.allowed_origins)],
            "compression": None,  # small JSON; binary frames are already compressed images; no zip bombs
            "max_size": self.max_message_bytes,
            "max_queue": 16,
            "ping_interval": self.ping_interval_s,
            "ping_timeout": self.ping_timeout_s,
            "close_timeout": self.close_timeout_s,
            "open_timeout": self.hello_timeout_s,
            "process_request": self.process_request,
            "ssl": self.ssl_context,
        }
