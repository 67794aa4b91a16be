"""A thread that owns one asyncio event loop: started, told to stop, joined with a bound.

The server's coroutine ``main(ready, stop)`` runs on it: it calls ``ready()`` once it serves and returns
when the ``stop`` event is set. :meth:`EventLoopThread.start` returns once ``ready()`` was called (or raises
what ``main`` raised before it); :meth:`EventLoopThread.stop` sets ``stop`` from any thread and joins.
A stopped thread is not restarted (make a new one).

While it serves, the loop stamps :attr:`EventLoopThread.beat_ns` every :data:`BEAT_PERIOD_S`: a loop that stops
turning (a handler that blocks it, a deadlock) shows as a stamp that ages although the thread is alive.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections.abc import Awaitable, Callable

logger = logging.getLogger(__name__)

Main = Callable[[Callable[[], None], asyncio.Event], Awaitable[None]]
BEAT_PERIOD_S = 0.1  # how often a turning loop stamps beat_ns


class EventLoopThread:
    """The thread and loop of one server (see the module docstring)."""

    def __init__(self, name: str, main: Main, join_timeout_s: float) -> None:
        self._name = name
        self._main = main
        self._join_timeout_s = join_timeout_s
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop_requested: asyncio.Event | None = None
        self._ready = threading.Event()
        self._served = False  # main called ready()
        self._startup_error: BaseException | None = None
        self._stopped = False
        self._beat_ns: int | None = None  # time.monotonic_ns() of the loop's newest beat

    @property
    def beat_ns(self) -> int | None:
        """``time.monotonic_ns()`` when the loop last turned (stamped every :data:`BEAT_PERIOD_S`); None before it ran."""
        return self._beat_ns

    @property
    def loop(self) -> asyncio.AbstractEventLoop | None:
        """The running loop (None before it started)."""
        return self._loop

    @property
    def stopped(self) -> bool:
        return self._stopped

    @property
    def alive(self) -> bool:
        thread = self._thread
        return thread is not None and thread.is_alive() and not self._stopped

    def start(self, ready_timeout_s: float) -> None:
        """Start the thread (idempotent while running) and wait until ``main`` is ready.

        Raises:
            RuntimeError: stopped already, or not ready within ``ready_timeout_s`` (then stopped).
            BaseException: what ``main`` raised before it was ready (then stopped).
        """
        with self._lock:
            if self._stopped:
                raise RuntimeError(f"{self._name} cannot be restarted; make a new one")
            if self._thread is not None:
                return
            self._thread = threading.Thread(target=self._run, name=self._name, daemon=True)
            self._thread.start()
        if not self._ready.wait(timeout=ready_timeout_s):
            self.stop()
            raise RuntimeError(f"{self._name} did not start in time")
        if self._startup_error is not None:
            self.stop()
            raise self._startup_error

    def stop(self) -> bool:
        """Ask ``main`` to return and join the thread (bounded). Idempotent.

        Returns:
            True if the thread ended (or never ran), False if the join timed out.
        """
        with self._lock:
            self._stopped = True
            thread = self._thread
        if thread is None:
            return True
        loop, stop_requested = self._loop, self._stop_requested
        if loop is not None and stop_requested is not None:
            try:
                loop.call_soon_threadsafe(stop_requested.set)
            except RuntimeError:  # loop already closed
                pass
        if thread is not threading.current_thread():
            thread.join(timeout=self._join_timeout_s)
        if thread.is_alive():
            logger.error("%s thread did not stop within %.1f s", self._name, self._join_timeout_s)
            return False
        return True

    def _run(self) -> None:
        try:
            asyncio.run(self._serve())
        except BaseException as exc:  # noqa: BLE001 - reported to start() or logged
            if not self._served:
                self._startup_error = exc
            else:
                logger.exception("%s event loop failed", self._name)
        finally:
            self._ready.set()

    async def _serve(self) -> None:
        self._loop = asyncio.get_running_loop()
        stop = self._stop_requested = asyncio.Event()
        if self._stopped:  # stop() raced start() before the event existed
            stop.set()

        def ready() -> None:
            self._served = True
            self._ready.set()

        beat = asyncio.get_running_loop().create_task(self._beat())
        try:
            await self._main(ready, stop)
        finally:
            beat.cancel()

    async def _beat(self) -> None:
        while True:
            self._beat_ns = time.monotonic_ns()
            await asyncio.sleep(BEAT_PERIOD_S)
