"""The runtime's command puts, off the control loop's thread.

A tick's command is one Float64MultiArray per joint group (the keys and
types the hardware drivers expect), five puts that cost 0.3-0.7 ms of the
tick when made in it. :class:`CommandPublisher` hands the command to a
thread of its own that encodes and puts it; newest wins: a command not yet
put when the next one comes is superseded and counted, never put. The tick
pays one ``SimpleQueue.put`` (C, no Python-level lock or condition); the
thread takes everything waiting and puts only the newest, so at most the
commands of one put's duration wait (bounded by ``MAX_WAITING`` whatever
happens to the thread).

:meth:`CommandPublisher.publish_now` puts synchronously (a brake on
disconnect must be on the wire before the publishers go).

The eye display's message goes the same way (:meth:`CommandPublisher.offer_expression`,
newest wins too): encoding and putting it in the tick cost 0.1-0.25 ms of
every tick that carried a new operator sample.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]


class OutgoingCommand(NamedTuple):
    """One tick's command, in canonical joint order, with its wire attachment fields (a NamedTuple: built every tick)."""

    seq: int
    position: FloatArray
    velocity: FloatArray
    effective_wire_ns: int | None  # realtime clock; None: on arrival
    handed_ns: int = 0  # monotonic time send_command handed it over (0: not recorded)


class OutgoingExpression(NamedTuple):
    """The eye display's message, encoded (it carries no sequence number: the newest handed over wins)."""

    payload: bytes


PutCommand = Callable[[OutgoingCommand], None]
PutExpression = Callable[[bytes], None]
_Item = OutgoingCommand | OutgoingExpression | None  # None: wake up and check _stop

MAX_WAITING = 64  # commands handed over and not yet taken by the thread; beyond, the oldest is dropped (superseded)


class CommandPublisher:
    """An outbox (newest wins) and the thread that empties it with ``put``."""

    def __init__(self, put: PutCommand, name: str = "zenoh-commands", put_expression: PutExpression | None = None) -> None:
        """Args:
        put: puts one command (every group's message), on this publisher's thread or in ``publish_now``'s caller.
        name: the thread's name.
        put_expression: puts one eye-display message (None: :meth:`offer_expression` refuses).
        """
        self._put = put
        self._put_expression = put_expression
        self._name = name
        self._waiting: queue.SimpleQueue[_Item] = queue.SimpleQueue()
        self._put_lock = threading.Lock()  # one put sequence at a time (thread vs publish_now)
        self._last_put_seq = -1  # never put an older command after a newer one (a brake put while the thread held one)
        self._stop = False
        self._thread: threading.Thread | None = None
        # commands replaced by a newer one before they were put, counted where it happens (one writer each):
        self._superseded_taken = 0  # the thread took a newer one with it
        self._superseded_order = 0  # a newer one was put first (under the put lock)
        self._superseded_dropped = 0  # the queue was full (the offering thread)
        self.put_errors = 0
        self.handoff_ns: deque[int] = deque(maxlen=1 << 16)  # handed over -> every group put, per command (benchmarks)

    @property
    def superseded(self) -> int:
        """Commands replaced by a newer one before they were put."""
        return self._superseded_taken + self._superseded_order + self._superseded_dropped

    def start(self) -> None:
        """Start the publishing thread (idempotent)."""
        if self._thread is not None:
            return
        self._stop = False
        self._thread = threading.Thread(target=self._run, name=self._name, daemon=True)
        self._thread.start()

    def offer(self, command: OutgoingCommand) -> None:
        """Hand a command to the thread; returns at once."""
        self._hand_over(command)

    def offer_expression(self, payload: bytes) -> None:
        """Hand an encoded eye-display message to the thread; returns at once (newest wins, like commands).

        Raises:
            RuntimeError: made without ``put_expression``.
        """
        if self._put_expression is None:
            raise RuntimeError("this command publisher puts no expressions (no put_expression given)")
        self._hand_over(OutgoingExpression(payload))

    def _hand_over(self, item: OutgoingCommand | OutgoingExpression) -> None:
        waiting = self._waiting
        waiting.put(item)
        if waiting.qsize() > MAX_WAITING:  # the thread is stuck or not started: keep the newest only, counted
            self._drop_waiting(count=True)

    def publish_now(self, command: OutgoingCommand) -> None:
        """Put ``command`` in the caller's thread, superseding anything pending."""
        self._drop_waiting(count=False)
        self._put_one(command)

    def stop(self, timeout_s: float = 1.0) -> None:
        """Put what is pending, then stop the thread (bounded)."""
        thread = self._thread
        if thread is None:
            return
        self._stop = True
        self._waiting.put(None)
        thread.join(timeout_s)
        if thread.is_alive():
            log.error("%s did not stop within %.1f s", self._name, timeout_s)
        self._thread = None

    def _drop_waiting(self, count: bool) -> None:
        """Empty the queue but for its newest command and expression (``count=False``: drop all, uncounted)."""
        command, expression, superseded = self._take_newest(self._waiting.get_nowait)
        if count:
            self._superseded_dropped += superseded
            for item in (command, expression):
                if item is not None:
                    self._waiting.put(item)

    def _take_newest(self, first: Callable[[], _Item]) -> tuple[OutgoingCommand | None, OutgoingExpression | None, int]:
        """Everything waiting (starting with ``first()``): the newest command, the newest expression, and how many
        older commands they replaced."""
        command: OutgoingCommand | None = None
        expression: OutgoingExpression | None = None
        superseded = 0
        take = first
        while True:
            try:
                item = take()
            except queue.Empty:
                break
            take = self._waiting.get_nowait
            if isinstance(item, OutgoingExpression):
                expression = item  # an older one is simply stale: eyes carry no sequence to count
            elif item is not None:
                superseded += command is not None
                command = item
        return command, expression, superseded

    def _run(self) -> None:
        waiting = self._waiting
        while True:
            # block for the first item, then everything that came meanwhile: only the newest of each is put
            command, expression, superseded = self._take_newest(waiting.get)
            self._superseded_taken += superseded
            if command is not None:
                self._put_one(command)
            if expression is not None:
                self._put_one_expression(expression.payload)
            if self._stop and waiting.empty():  # stop() puts what was pending first
                return

    def _put_one(self, command: OutgoingCommand) -> None:
        with self._put_lock:
            if command.seq <= self._last_put_seq:  # a newer one (publish_now) went first: this one is superseded
                self._superseded_order += 1
                return
            self._last_put_seq = command.seq
            try:
                self._put(command)
            except Exception as exc:  # a closed session, a dropped publisher: counted, the next tick tries again
                self.put_errors += 1
                if self.put_errors == 1 or self.put_errors % 1000 == 0:
                    log.warning("command put failed (%d so far): %s", self.put_errors, exc)
                return
            if command.handed_ns:
                self.handoff_ns.append(time.monotonic_ns() - command.handed_ns)

    def _put_one_expression(self, payload: bytes) -> None:
        put = self._put_expression
        if put is None:
            return
        with self._put_lock:
            try:
                put(payload)
            except Exception as exc:  # as a command's put: counted, the next one tries again
                self.put_errors += 1
                if self.put_errors == 1 or self.put_errors % 1000 == 0:
                    log.warning("expression put failed (%d so far): %s", self.put_errors, exc)
