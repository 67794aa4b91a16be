"""SIGINT / SIGTERM -> a stop event, safely (drivers.signals), as every driver main and ``serve`` use it."""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
import threading

from drivers.signals import stop_on_signals

# The signal arrives while the main thread holds the event's internal lock (as inside Event.wait): a handler that
# called stop.set() itself would wait on that lock forever. Run in a child so a regression hangs only the child.
RACE = textwrap.dedent(
    """
    import signal, threading
    from drivers.signals import stop_on_signals
    stop = threading.Event()
    stop_on_signals(stop)
    with stop._cond:  # what Event.wait holds for a moment
        signal.raise_signal(signal.SIGTERM)
    print("set" if stop.wait(30) else "not set", flush=True)
    """
)


def test_a_signal_arriving_while_the_event_lock_is_held_still_stops() -> None:
    out = subprocess.run([sys.executable, "-c", RACE], capture_output=True, text=True, timeout=120)  # hang guard
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "set"


def test_handlers_set_the_event_call_then_and_are_restored() -> None:
    before = signal.getsignal(signal.SIGTERM)
    stop = threading.Event()
    seen: list[int] = []
    restore = stop_on_signals(stop, (signal.SIGTERM,), then=seen.append)
    try:
        signal.raise_signal(signal.SIGTERM)
        assert stop.wait(30)
        assert seen == [signal.SIGTERM]
    finally:
        restore()
    assert signal.getsignal(signal.SIGTERM) is before
