"""Bounded shutdown for the long-running commands (``serve``): Ctrl-C always ends the process.

The first SIGINT / SIGTERM asks for an orderly stop (the loop brakes, the
link closes, the recorder commits) and arms a watchdog; if the stop has not
finished after ``bound_s`` (a peer that will not close, a commit of a very
long take on a slow disk) the process exits with status 1 anyway, saying
so. A second signal exits at once. Nothing recorded is lost by that: a take
whose commit was cut is still in its journal and recovered at the next
start (or by ``teleop-rt dataset repair``).
"""

from __future__ import annotations

import os
import signal
import sys
import threading

from drivers.signals import set_later

#: Seconds an orderly stop may take after the first Ctrl-C.
SHUTDOWN_BOUND_S = 15.0


def _force_exit(why: str, code: int) -> None:
    try:
        print(
            f"teleop-rt: {why}; exiting now (a take whose commit was cut is recovered from its journal at the next start)",
            file=sys.stderr,
            flush=True,
        )
    finally:
        os._exit(code)


def install_stop_signals(stop: threading.Event, bound_s: float = SHUTDOWN_BOUND_S) -> None:
    """SIGINT / SIGTERM set ``stop``; the stop then has ``bound_s`` seconds; a second signal exits at once.

    Call from the main thread.
    """
    armed: list[threading.Timer] = []

    def on_signal(signum: int, _frame: object) -> None:
        if armed or stop.is_set():
            _force_exit(f"second {signal.Signals(signum).name}", 130)
        set_later(stop)  # not stop.set(): the handler may run while this thread holds the event's lock
        if not armed:
            timer = threading.Timer(bound_s, _force_exit, args=(f"shutdown did not finish within {bound_s:g} s", 1))
            timer.daemon = True
            timer.start()
            armed.append(timer)

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
