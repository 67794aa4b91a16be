"""Outbound messages, any thread -> the active client: one slot per kind, the newest wins.

The control loop (or the video thread) serialises in its own thread and posts the payload here; the event
loop is woken at most once per kind in flight (one ``call_soon_threadsafe``) and moves the newest payload
into the active client's slot (:mod:`~teleop_rt.operator.writer`). A payload replaced before it was sent
is *superseded*, one posted while no client of its protocol is active *undeliverable*; both are counted.
Commands and state are latest-wins: never a growing queue.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable

from teleop_rt.operator.connection import Client, Payload
from teleop_rt.operator.events import LinkProtocol
from teleop_rt.operator.stats import LinkCounters
from teleop_rt.operator.writer import put

#: Which protocols each posted kind is for.
KIND_PROTOCOLS: dict[str, tuple[LinkProtocol, ...]] = {"robot": ("legacy",), "robot_head": ("v1",), "status": ("v1",), "binary": ("v1",)}


class Outbox:
    """The cross-thread mailbox: newest payload per kind, and which kinds have a flush scheduled. Thread-safe."""

    def __init__(self, counters: LinkCounters, active: Callable[[], Client | None]) -> None:
        """Args:
        counters: where superseded and undeliverable messages are counted.
        active: the active client (read on either thread; a reference read).
        """
        self._counters = counters
        self._active = active
        self._lock = threading.Lock()
        self._slots: dict[str, Payload] = {}
        self._scheduled: set[str] = set()

    def _deliverable(self, kind: str) -> Client | None:
        client = self._active()
        if client is None or client.protocol not in KIND_PROTOCOLS[kind]:
            self._counters.undeliverable(kind)
            return None
        return client

    def post(self, loop: asyncio.AbstractEventLoop, kind: str, payload: Payload) -> bool:
        """Any thread: hand ``payload`` to ``loop``; False when it will not be sent (no client of its protocol)."""
        if self._deliverable(kind) is None:
            return False
        with self._lock:
            if kind in self._slots:
                self._counters.superseded(kind)
            self._slots[kind] = payload
            schedule = kind not in self._scheduled
            self._scheduled.add(kind)
        if schedule:
            try:
                loop.call_soon_threadsafe(self._flush, kind)
            except RuntimeError:  # the loop closed under us
                return False
        return True

    def _flush(self, kind: str) -> None:
        """On the loop: the newest payload of ``kind`` to the active client's slot."""
        with self._lock:
            self._scheduled.discard(kind)
            payload = self._slots.pop(kind, None)
        if payload is None:
            return
        client = self._deliverable(kind)
        if client is not None and put(client, kind, payload):
            self._counters.superseded(kind)
