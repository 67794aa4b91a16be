"""One identified connection (:class:`Client`) and how a connection's end is named."""

from __future__ import annotations

import asyncio
from collections.abc import Callable

from websockets.asyncio.server import ServerConnection
from websockets.exceptions import ConnectionClosed, ConnectionClosedError
from websockets.frames import CloseCode

from teleop_rt.operator import errors as R
from teleop_rt.operator.events import LinkProtocol

#: A message ready to send: text, binary, or a text built at send time (a pong stamps its send time).
Payload = str | bytes | Callable[[], str]

# Close codes websockets sends for what the peer did wrong, as rejection reasons.
_CLOSE_REASONS: dict[int, str] = {
    CloseCode.MESSAGE_TOO_BIG: R.OVERSIZED,
    CloseCode.INVALID_DATA: R.INVALID_UTF8,
    CloseCode.PROTOCOL_ERROR: R.PROTOCOL_ERROR,
}


class Client:
    """One identified connection; lives on the event loop thread (nothing here is locked)."""

    def __init__(self, ws: ServerConnection, number: int, protocol: LinkProtocol, name: str, peer: str) -> None:
        self.ws = ws
        self.number = number
        self.protocol: LinkProtocol = protocol
        self.name = name
        self.peer = peer
        self.last_seq = -1  # v1: the newest accepted seq (seq must increase)
        self.recentre_held = False  # v1: buttons.recentre of the previous sample (an event on the press only)
        self.mood: str | None = None  # legacy: the last ActionName (episode events carry it)
        self.replaced = False
        self.stalled = False
        self.slots: dict[str, Payload] = {}  # the writer's pending message per kind (newest wins)
        self.wake = asyncio.Event()
        self.last_status_ns: int | None = None  # when the writer last sent a status (status_hz)
        self.last_sent_ns: int | None = None  # v1: the previous sample's sent_ns

    def describe(self) -> str:
        return f"#{self.number} {self.protocol} {self.name or '?'} from {self.peer}"


def peer_of(ws: ServerConnection) -> str:
    """``host:port`` of the peer, ``?`` when the socket cannot say."""
    try:
        address = ws.remote_address
        return f"{address[0]}:{address[1]}"
    except (TypeError, IndexError, AttributeError):
        return "?"


def close_rejection(exc: ConnectionClosed) -> str | None:
    """The rejection reason when websockets itself closed the connection over the peer's frames (else None)."""
    sent = exc.sent
    return None if sent is None else _CLOSE_REASONS.get(sent.code)  # CloseCode is an IntEnum: plain ints find it


def close_description(exc: ConnectionClosed) -> str:
    """How a connection ended, for the ``disconnected`` event: lost (no clean close) or closed, with the code."""
    if isinstance(exc, ConnectionClosedError):
        return f"connection lost ({exc.rcvd.code if exc.rcvd else 'no close frame'})"
    return f"closed ({exc.rcvd.code if exc.rcvd else exc.sent.code if exc.sent else '?'})"
