"""The link's counters (:class:`LinkCounters`, written from both threads) and their snapshot (:class:`OperatorLinkStats`)."""

from __future__ import annotations

import threading
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from teleop_rt.operator.events import LinkProtocol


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
    active: LinkProtocol | None
    events_dropped: int
    sent: Counter[str]
    superseded: Counter[str]
    undeliverable: Counter[str]
    unserialisable: int


class LinkCounters:
    """Every count the link keeps, behind one lock (the event loop and any publishing thread write them)."""

    def __init__(self, on_change: Callable[[], None] | None = None) -> None:
        """``on_change``: called (outside the lock, on the counting thread) after each count the snapshot shows."""
        self._on_change = on_change
        self._lock = threading.Lock()
        self._accepted = 0
        self._rejected: Counter[str] = Counter()
        self._connections = 0
        self._sent: Counter[str] = Counter()
        self._superseded: Counter[str] = Counter()
        self._undeliverable: Counter[str] = Counter()
        self._unserialisable = 0
        self._max_send_gap_ns: int | None = None  # see take_max_send_gap_ns

    def accepted(self) -> None:
        with self._lock:
            self._accepted += 1
        if self._on_change is not None:
            self._on_change()

    def rejected(self, reason: str) -> None:
        with self._lock:
            self._rejected[reason] += 1
        if self._on_change is not None:
            self._on_change()

    def connection(self) -> None:
        with self._lock:
            self._connections += 1
        if self._on_change is not None:
            self._on_change()

    def sent(self, kind: str) -> None:
        with self._lock:
            self._sent[kind] += 1
        if self._on_change is not None:
            self._on_change()

    def superseded(self, kind: str) -> None:
        with self._lock:
            self._superseded[kind] += 1
        if self._on_change is not None:
            self._on_change()

    def undeliverable(self, kind: str) -> None:
        with self._lock:
            self._undeliverable[kind] += 1
        if self._on_change is not None:
            self._on_change()

    def unserialisable(self) -> None:
        with self._lock:
            self._unserialisable += 1
        if self._on_change is not None:
            self._on_change()

    def send_gap(self, gap_ns: int) -> None:
        """One gap between the ``sent_ns`` of two consecutive v1 samples."""
        with self._lock:
            self._max_send_gap_ns = gap_ns if self._max_send_gap_ns is None else max(self._max_send_gap_ns, gap_ns)

    def take_max_send_gap_ns(self) -> int | None:
        """The largest gap since the previous call (None: none), and reset."""
        with self._lock:
            gap, self._max_send_gap_ns = self._max_send_gap_ns, None
        return gap

    def rejection_counts(self) -> dict[str, Any]:
        """``{"total": n, "by_reason": {reason: n}}``."""
        with self._lock:
            by_reason = dict(sorted(self._rejected.items()))
        return {"total": sum(by_reason.values()), "by_reason": by_reason}

    def snapshot(self, active: LinkProtocol | None, events_dropped: int) -> OperatorLinkStats:
        """A consistent copy of the counters (``active`` and ``events_dropped`` are kept elsewhere)."""
        with self._lock:
            return OperatorLinkStats(
                accepted=self._accepted,
                rejected=Counter(self._rejected),
                connections=self._connections,
                active=active,
                events_dropped=events_dropped,
                sent=Counter(self._sent),
                superseded=Counter(self._superseded),
                undeliverable=Counter(self._undeliverable),
                unserialisable=self._unserialisable,
            )
