"""When a dead child process of the runtime is started again: backoff, a budget per window, giving up.

The runtime supervises its children as ``systemd`` (``Restart=on-failure``, ``StartLimitBurst``) and
``ros2 launch`` (``respawn=True``) do: a child that dies is started again after ``backoff_s``, doubling
with every restart up to ``backoff_max_s``; more than ``max_restarts`` restarts within ``window_s`` and it
gives up, which the status reports as a permanent fault (docs/operator_link.md, "The link process").
Pure: it is given times, it keeps no clock.
"""

from __future__ import annotations

import logging
import math
import signal
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RestartPolicy:
    """How a dead child is restarted. ``max_restarts=0``: never (the child's death is final)."""

    backoff_s: float = 0.5  # before the first restart
    backoff_max_s: float = 8.0  # the doubling stops here
    max_restarts: int = 5  # at most this many restarts within ``window_s``; one more and it gives up
    window_s: float = 60.0
    check_period_s: float = 0.1  # how often the watcher looks at the child (one waitpid; never in the loop's tick)
    # a child that runs but has not shown a sign of life (its heartbeat) for this long is hung: killed, then restarted
    # like a dead one; None: a hung child is only reported (where the owner gives no sign of life, always so)
    hang_s: float | None = 10.0

    def __post_init__(self) -> None:
        for name in ("backoff_s", "backoff_max_s", "window_s", "check_period_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"restart {name} must be a finite number of seconds, got {value!r}")
        if not 0.05 <= self.backoff_s <= 600:
            raise ValueError(f"restart backoff_s must be within [0.05, 600] s, got {self.backoff_s}")
        if not self.backoff_s <= self.backoff_max_s <= 3600:
            raise ValueError(f"restart backoff_max_s must be within [backoff_s={self.backoff_s}, 3600] s, got {self.backoff_max_s}")
        if not 1 <= self.window_s <= 86400:
            raise ValueError(f"restart window_s must be within [1, 86400] s, got {self.window_s}")
        if not 0.01 <= self.check_period_s <= 5:
            raise ValueError(f"restart check_period_s must be within [0.01, 5] s, got {self.check_period_s}")
        if self.hang_s is not None and (
            isinstance(self.hang_s, bool) or not isinstance(self.hang_s, (int, float)) or not 1.0 <= self.hang_s <= 3600
        ):
            raise ValueError(f"restart hang_s must be None or within [1, 3600] s, got {self.hang_s!r}")
        if isinstance(self.max_restarts, bool) or not isinstance(self.max_restarts, int) or not 0 <= self.max_restarts <= 1000:
            raise ValueError(f"restart max_restarts must be an integer within [0, 1000], got {self.max_restarts!r}")


class RestartBudget:
    """The restarts so far and the delay before the next (one per supervised child; one thread uses it)."""

    def __init__(self, policy: RestartPolicy) -> None:
        self.policy = policy
        self._recent: deque[float] = deque()  # times of the restarts attempted within the window
        self._streak = 0  # consecutive restarts without the child staying up a window: the backoff's exponent

    def next_delay(self, now_s: float, ran_s: float | None = None) -> float | None:
        """The delay before the next restart attempt, counting it; None: the budget is spent (give up).

        Args:
            now_s: now (any monotonic clock, the same every call).
            ran_s: how long the child that died had run (one that ran a whole window resets the backoff).
        """
        p = self.policy
        while self._recent and now_s - self._recent[0] > p.window_s:
            self._recent.popleft()
        if ran_s is not None and ran_s >= p.window_s:
            self._streak = 0
        if len(self._recent) >= p.max_restarts:
            return None
        self._recent.append(now_s)
        delay = min(p.backoff_max_s, p.backoff_s * 2.0 ** min(self._streak, 30))
        self._streak += 1
        return delay


def describe_exit(code: int | None) -> str:
    """``exit code 3`` / ``killed by SIGKILL`` (``Popen.returncode``: negative for a signal)."""
    if code is None:
        return "still running"
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


class ChildWatcher:
    """A low-rate thread that sees a child die, reports it and starts it again by its :class:`RestartPolicy`.

    The owner gives three callables: ``exit_code()`` (the current child's ``Popen.poll()``: None while it
    runs), ``died(code)`` (the owner's reaction, e.g. ending the session; returns how long the child ran [s])
    and ``respawn()`` (a new child, ready; False: the owner is stopping; raises ``OSError`` / ``RuntimeError``
    when the new one fails, which counts as a failed restart and waits the next backoff). One check is one
    ``waitpid`` every ``check_period_s``, in this thread: nothing of it runs in the control loop's tick.
    Optionally ``silent_s()`` (how long the running child has shown no sign of life, None: unknown) and
    ``kill()``: a child silent for ``policy.hang_s`` is killed, and then restarted as a dead one is.
    """

    def __init__(
        self,
        name: str,
        policy: RestartPolicy,
        exit_code: Callable[[], int | None],
        respawn: Callable[[], bool],
        died: Callable[[int], float],
        silent_s: Callable[[], float | None] | None = None,
        kill: Callable[[], None] | None = None,
    ) -> None:
        self.name = name
        self.policy = policy
        self._exit_code = exit_code
        self._respawn = respawn
        self._died = died
        self._silent_s = silent_s
        self._kill = kill
        self._hang: str | None = None  # why this watcher killed the current child (its death's cause then)
        self.hangs = 0  # children killed for being hung
        self._budget = RestartBudget(policy)
        self._halt = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()  # the fields below: this thread writes, the status path reads
        self.restarts = 0  # children started again
        self.failed_restarts = 0  # attempts whose child did not get ready (e.g. the port was taken meanwhile)
        self.gave_up = False
        self.restarting = False  # a child died and the next one is not up yet
        self._last: dict[str, Any] | None = None

    def start(self) -> None:
        """Start watching (once)."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=f"{self.name}-watcher", daemon=True)
            self._thread.start()

    def stop(self, timeout_s: float) -> None:
        """Stop watching; waits for a restart in progress to end (the owner makes it end: ``respawn`` sees it stopped)."""
        self._halt.set()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout_s)

    def status(self) -> dict[str, Any]:
        """``restarts``, ``failed_restarts``, ``hangs``, ``gave_up``, ``restarting``, ``last_restart`` (docs/operator_link.md)."""
        with self._lock:
            return {
                "restarts": self.restarts,
                "failed_restarts": self.failed_restarts,
                "hangs": self.hangs,
                "gave_up": self.gave_up,
                "restarting": self.restarting,
                "last_restart": None if self._last is None else dict(self._last),
            }

    def _run(self) -> None:
        while not self._halt.wait(self.policy.check_period_s):
            code = self._exit_code()
            if code is None:
                self._kill_if_hung()
                continue
            ran_s = self._died(code)
            hang, self._hang = self._hang, None
            with self._lock:
                self.restarting = True
                self._last = {
                    "cause": describe_exit(code) if hang is None else f"{hang}; {describe_exit(code)}",
                    "exit_code": code,
                    "ran_s": round(ran_s, 1),
                    "at_unix_s": round(time.time(), 3),
                    "error": None,
                }
            if not self._recover(code, ran_s):
                return

    def _kill_if_hung(self) -> None:
        """A running child silent for ``hang_s``: kill it (the next check sees it dead and restarts it)."""
        hang_s = self.policy.hang_s
        if hang_s is None or self._silent_s is None or self._kill is None or self._hang is not None:
            return
        silent = self._silent_s()
        if silent is None or silent < hang_s:
            return
        self._hang = f"hung: no sign of life for {silent:.1f} s"
        with self._lock:
            self.hangs += 1
        log.warning("the %s process is %s: killing it", self.name, self._hang)
        try:
            self._kill()
        except OSError as exc:  # gone meanwhile: the next check sees its exit code
            log.info("killing the hung %s process: %s", self.name, exc)

    def _recover(self, code: int, ran_s: float) -> bool:
        """Restart until a child is up (True) or the budget is spent or the owner stops (False)."""
        p = self.policy
        ran: float | None = ran_s
        while True:
            delay = self._budget.next_delay(time.monotonic(), ran)
            ran = None
            if delay is None:
                with self._lock:
                    self.gave_up, self.restarting = True, False
                log.error(
                    "the %s process is gone (%s)%s: not restarting it again; restart the runtime",
                    self.name,
                    describe_exit(code),
                    f" and was restarted {p.max_restarts} times within {p.window_s:g} s" if p.max_restarts else "",
                )
                return False
            log.warning("the %s process is gone (%s, after %.1f s): restarting it in %.2f s", self.name, describe_exit(code), ran_s, delay)
            if self._halt.wait(delay):
                return False
            try:
                if not self._respawn():
                    return False
            except (OSError, RuntimeError) as exc:
                with self._lock:
                    self.failed_restarts += 1
                    if self._last is not None:
                        self._last["error"] = str(exc).strip().splitlines()[-1][:300] if str(exc).strip() else type(exc).__name__
                log.warning("the %s process did not start again: %s", self.name, exc)
                if self._halt.is_set():
                    return False
                continue
            with self._lock:
                self.restarts += 1
                self.restarting = False
            log.info("the %s process was restarted (restart %d)", self.name, self.restarts)
            return True
