"""SIGINT / SIGTERM -> a ``threading.Event``, without the deadlock of setting it from the handler itself.

A Python signal handler runs in the main thread between two bytecodes, possibly while that thread holds the
event's internal lock (inside ``Event.wait``'s ``with self._cond``). ``Event.set()`` called right there then waits
for a lock its own thread holds, forever: a driver told to stop by its dead runtime's parent-death signal stayed
alive, handler installed and nothing pending. The handler here only starts a thread that sets the event, so the
main thread returns from the handler, releases the lock, and the event is set a moment later.

One implementation for every process (drivers' mains, the runtime's ``serve`` and the children it starts): it
lives in ``drivers`` for the same reason as :mod:`drivers.realtime` (drivers may not import ``teleop_rt``).
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable, Iterable
from types import FrameType

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def set_later(event: threading.Event) -> None:
    """Set ``event`` from a short-lived thread: safe to call from a signal handler."""
    threading.Thread(target=event.set, name="signal-stop", daemon=True).start()


def stop_on_signals(
    stop: threading.Event, signals: Iterable[signal.Signals] = STOP_SIGNALS, then: Callable[[int], None] | None = None
) -> Callable[[], None]:
    """Install handlers that set ``stop`` (and call ``then(signum)`` from the handler); returns a function restoring the
    previous handlers. Call from the main thread."""

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        set_later(stop)
        if then is not None:
            then(signum)

    previous = {sig: signal.signal(sig, on_signal) for sig in signals}

    def restore() -> None:
        for sig, handler in previous.items():
            signal.signal(sig, handler)

    return restore
