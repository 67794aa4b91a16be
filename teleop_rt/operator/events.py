"""The control events the link hands the loop (:class:`OperatorEvent`) and the bounded queue they wait in."""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass
from typing import Literal

LinkProtocol = Literal["legacy", "v1"]
EventKind = Literal["connected", "disconnected", "episode_start", "episode_stop", "recentre"]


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
    protocol: LinkProtocol
    connection: int
    mood: str | None = None
    detail: str = ""


class EventQueue:
    """Events between two drains, oldest first; a full queue drops its oldest event and counts it.

    Thread-safe: the event loop pushes, the control loop drains (the lock is held for a deque swap only).
    """

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError("capacity must be >= 1")
        self._capacity = capacity
        self._events: deque[OperatorEvent] = deque()
        self._lock = threading.Lock()
        self._dropped = 0

    def push(self, event: OperatorEvent) -> None:
        with self._lock:
            if len(self._events) >= self._capacity:
                self._events.popleft()
                self._dropped += 1
            self._events.append(event)

    def drain(self) -> list[OperatorEvent]:
        """The events since the previous drain, oldest first."""
        with self._lock:
            if not self._events:
                return []
            events, self._events = list(self._events), deque()
        return events

    @property
    def dropped(self) -> int:
        """Events lost to a full queue so far."""
        with self._lock:
            return self._dropped
