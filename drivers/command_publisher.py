"""The runtime's command puts, off the control loop's thread.

A tick's command is one Float64MultiArray per joint group (the keys and
types the hardware drivers expect), five puts that cost 0.3-0.7 ms of the
tick when made in it. :class:`CommandPublisher` takes the command in a
single slot (newest wins: a command not yet put when the next one comes is
superseded and counted, never queued) and a thread of its own encodes and
puts it. The tick only copies references and sets an event.

:meth:`CommandPublisher.publish_now` puts synchronously (a brake on
disconnect must be on the wire before the publishers go).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class OutgoingCommand:
    """One tick's command, in canonical joint order, with its wire attachment fields."""

    seq: int
    position: FloatArray
    velocity: FloatArray
    effective_wire_ns: int | None  # realtime clock; None: on arrival
    handed_ns: int = 0  # monotonic time send_command handed it over (0: not recorded)


PutCommand = Callable[[OutgoingCommand], None]


class CommandPublisher:
    """A single-slot outbox and the thread that empties it with ``put``."""

    def __init__(self, put: PutCommand, name: str = "zenoh-commands") -> None:
        self._put = put
        self._name = name
        self._cond = threading.Condition()
        self._pending: OutgoingCommand | None = None
        self._put_lock = threading.Lock()  # one put sequence at a time (thread vs publish_now)
        self._stop = False
        self._thread: threading.Thread | None = None
        self.superseded = 0  # commands replaced in the slot before they were put
        self.put_errors = 0
        self.handoff_ns: deque[int] = deque(maxlen=1 << 16)  # handed over -> every group put, per command (benchmarks)

    def start(self) -> None:
        """Start the publishing thread (idempotent)."""
        if self._thread is not None:
            return
        self._stop = False
        self._thread = threading.Thread(target=self._run, name=self._name, daemon=True)
        self._thread.start()

    def offer(self, command: OutgoingCommand) -> None:
        """Hand a command to the thread; returns at once."""
        with self._cond:
            if self._pending is not None:
                self.superseded += 1
            self._pending = command
            self._cond.notify()

    def publish_now(self, command: OutgoingCommand) -> None:
        """Put ``command`` in the caller's thread, superseding anything pending."""
        with self._cond:
            self._pending = None
        self._put_one(command)

    def stop(self, timeout_s: float = 1.0) -> None:
        """Put what is pending, then stop the thread (bounded)."""
        thread = self._thread
        if thread is None:
            return
        with self._cond:
            self._stop = True
            self._cond.notify()
        thread.join(timeout_s)
        if thread.is_alive():
            log.error("%s did not stop within %.1f s", self._name, timeout_s)
        self._thread = None

    def _run(self) -> None:
        while True:
            with self._cond:
                while self._pending is None and not self._stop:
                    self._cond.wait()
                command, self._pending = self._pending, None
                stopping = self._stop
            if command is not None:
                self._put_one(command)
            if stopping:
                return

    def _put_one(self, command: OutgoingCommand) -> None:
        with self._put_lock:
            try:
                self._put(command)
            except Exception as exc:  # a closed session, a dropped publisher: counted, the next tick tries again
                self.put_errors += 1
                if self.put_errors == 1 or self.put_errors % 1000 == 0:
                    log.warning("command put failed (%d so far): %s", self.put_errors, exc)
                return
            if command.handed_ns:
                self.handoff_ns.append(time.monotonic_ns() - command.handed_ns)
