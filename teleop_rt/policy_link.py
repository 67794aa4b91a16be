"""The runtime's end of its inference process: start, watch and stop the child; the loop's side of its keys.

:class:`PolicyProcess` owns ``python -m teleop_rt.policy_process`` (a :class:`~drivers.testing.DriverProcess`:
SIGTERM if the runtime dies, so no orphan) and one Zenoh session of its own connected to the child's endpoint. It is
the :class:`~teleop_rt.policy_chunks.ChunkService` of the source's :class:`~teleop_rt.policy_chunks.ChunkExecutor`:

- :meth:`request` (the loop's thread, a few times a second): encodes and puts one request (``express``, congestion
  control ``DROP``: a put never waits for the child);
- each chunk (a Zenoh callback thread): decoded and checked against the horizon the child reported
  (:meth:`ChunkReply.decode`), refused ones counted by reason in ``rejected`` (the robot keeps its last good
  target), good ones appended to a bounded deque the loop's thread pops from (:meth:`take`): no lock the loop waits
  on, nothing the child can hold;
- each status message: the child's counters and its heartbeat;
- a watch thread (``policy-watch``, 20 Hz) that sets :meth:`failure` when the child has exited (its exit code) or
  has been silent for ``silent_after_s``: the executor then gives no step, the source goes stale, the loop holds and
  brakes, and the status (:meth:`status_fields`) says why;
- a :class:`~teleop_rt.child_restart.ChildWatcher` (``restart``) that starts a dead child again on the same endpoint,
  after a backoff and within a budget, and kills one silent for ``restart.hang_s`` first. The new child's first
  status clears the failure; chunks flow again and the policy goes on from the robot's pose as after any hold.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drivers.realtime import RealtimeSettings
from drivers.session import undeclare_all
from drivers.testing import DriverProcess, free_port
from teleop_rt.child_restart import ChildWatcher, RestartPolicy
from teleop_rt.policy_wire import ChunkReply, ChunkRequest, PolicyKeys, PolicyShape, PolicyWireError, decode_status

log = logging.getLogger(__name__)

DEFAULT_REALTIME = RealtimeSettings("nice", nice=1)  # below the stand-in (0), above the video process (2)


class PolicyProcessError(RuntimeError):
    """The inference process did not start (its message says why; a bad checkpoint is a CheckpointError instead)."""


class PolicyProcess:
    """``python -m teleop_rt.policy_process`` on a free loopback port, and the runtime's end of its keys."""

    def __init__(
        self,
        checkpoint: Path | None = None,
        keys: PolicyKeys | None = None,
        seed: int | None = 0,
        threads: int = 1,
        silent_after_s: float = 2.0,
        realtime: RealtimeSettings | None = None,
        ready_timeout_s: float = 120.0,
        restart: RestartPolicy | None = None,
    ) -> None:
        """Args:
        checkpoint: the policy checkpoint (None: the bundled one), loaded by the child.
        keys: the key prefix.
        seed: noise seed of the first chunk (+1 a chunk; None: random).
        threads: the child's torch threads.
        silent_after_s: no status for this long is a failure (the child sends 5 a second).
        realtime: the child's own scheduling, applied by it (None: nice 1).
        ready_timeout_s: how long start() waits for the child (torch import, checkpoint, warm-up) and its first status.
        restart: when a dead (or hung) child is started again (None: the defaults; ``max_restarts=0``: never).
        """
        if not 0.2 <= silent_after_s <= 60:
            raise ValueError(f"silent_after_s must be in [0.2, 60], got {silent_after_s!r}")
        self.keys = keys or PolicyKeys()
        self.silent_after_ns = int(silent_after_s * 1e9)
        self.ready_timeout_s = ready_timeout_s
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        realtime = DEFAULT_REALTIME if realtime is None else realtime
        args = ["--realtime", realtime.spec(), "--listen", self.endpoint, "--prefix", self.keys.prefix, "--threads", str(threads)]
        args += ["--seed", str(-1 if seed is None else seed)]
        if checkpoint is not None:
            args += ["--checkpoint", str(Path(checkpoint).resolve())]  # the child runs in the repository root, not our cwd
        self.process = DriverProcess(args, module="teleop_rt.policy_process", ready_timeout_s=ready_timeout_s)
        self.shape: PolicyShape = PolicyShape(16, 8, 1)  # replaced by the child's own in start()
        self.action_std: NDArray[np.float64] | None = None
        self._session: Any = None
        self._entities: list[Any] = []
        self._request_pub: Any = None
        self._replies: deque[ChunkReply] = deque(maxlen=4)  # append (Zenoh thread) / popleft (loop): atomic, no lock
        self._shape_known = False
        self._status: dict[str, Any] = {}
        self._heard_ns = 0
        self._failure: str | None = None
        self._lock = threading.Lock()  # counters only (Zenoh threads and the watch thread; the loop never takes it)
        self._counts = {"requests": 0, "put_errors": 0, "chunks": 0, "bad_status": 0}
        self.rejected: dict[str, int] = {}  # refused chunks by reason class
        self.last_rejection: str | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._started_s = 0.0  # time.monotonic() when the current child got ready
        self._death: str | None = None  # how the last child ended (the failure while it is restarted)
        self.watcher = ChildWatcher(
            "policy", restart or RestartPolicy(), self._exit_code, self._respawn, self._died, self._silent_s, self.process.kill
        )

    # --- lifecycle ---------------------------------------------------------------------------

    def start(self) -> PolicyProcess:
        """Start the child, connect to it, wait for its first status (the chunking), start the watch thread.

        Raises:
            CheckpointError: the child could not load the checkpoint (its message).
            PolicyProcessError: it did not start or report (its last output in the message); nothing is left running.
        """
        import zenoh

        from drivers.session import session_config
        from policy.flow.errors import CheckpointError
        from teleop_rt.policy_process import ERROR_PREFIX

        try:
            self.process.start()
        except RuntimeError as exc:
            errors = [line.strip()[len(ERROR_PREFIX) :] for line in self.process.output if line.strip().startswith(ERROR_PREFIX)]
            if errors:
                raise CheckpointError(f"the inference process could not load the checkpoint: {errors[-1]}") from None
            raise PolicyProcessError(f"the inference process did not start: {exc}") from None
        try:
            self._session = zenoh.open(session_config(connect=[self.endpoint]))
            k = self.keys
            self._request_pub = self._session.declare_publisher(k.request, express=True, congestion_control=zenoh.CongestionControl.DROP)
            self._entities = [
                self._request_pub,
                self._session.declare_subscriber(k.chunk, self._on_chunk),
                self._session.declare_subscriber(k.status, self._on_status),
            ]
            self._await_status(0)
        except BaseException:
            self.stop()
            raise
        self._stop.clear()
        self._thread = threading.Thread(target=self._watch, name="policy-watch", daemon=True)
        self._thread.start()
        self.watcher.start()
        return self

    def _await_status(self, after_ns: int) -> None:
        """Wait for a status heard after ``after_ns`` (the current child's first).

        Raises:
            PolicyProcessError: the child died or sent none within ``ready_timeout_s``.
        """
        deadline = time.monotonic() + self.ready_timeout_s
        while not (self._shape_known and self._heard_ns > after_ns):
            if not self.process.alive or time.monotonic() > deadline or (after_ns and self._stop.is_set()):
                raise PolicyProcessError("the inference process sent no status:\n" + "".join(self.process.output[-20:]))
            time.sleep(0.02)
        self._started_s = time.monotonic()

    def stop(self) -> None:
        """Stop the watchers, close the session, SIGTERM the child (SIGKILL if it does not stop); idempotent."""
        self._stop.set()
        self.watcher.stop(timeout_s=self.ready_timeout_s + 15.0)  # a restart in progress ends: _respawn sees the stop
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        undeclare_all(self._entities)
        self._entities, self._request_pub = [], None
        if self._session is not None:
            try:
                self._session.close()
            except Exception as exc:  # noqa: BLE001 - tidying up only
                log.debug("policy session close: %s", exc)
            self._session = None
        self.process.terminate()
        if self._failure is None:
            self._failure = "the inference process was stopped"

    @property
    def alive(self) -> bool:
        return self.process.alive

    # --- ChunkService ---------------------------------------------------------------------------

    def request(self, request: ChunkRequest) -> None:
        pub = self._request_pub
        with self._lock:
            self._counts["requests"] += 1
        if pub is None:
            return
        try:
            pub.put(request.encode())
        except Exception as exc:  # noqa: BLE001 - a closing session: no chunk comes, the source goes stale
            with self._lock:
                self._counts["put_errors"] += 1
            log.debug("policy request put: %s", exc)

    def take(self) -> ChunkReply | None:
        try:
            return self._replies.popleft()
        except IndexError:
            return None

    def failure(self) -> str | None:
        return self._failure

    # --- the child's keys ---------------------------------------------------------------------

    def _on_chunk(self, sample: Any) -> None:
        try:
            reply = ChunkReply.decode(sample.payload.to_bytes(), rows=self.shape.horizon)
        except PolicyWireError as exc:
            key = _reason_class(str(exc))
            with self._lock:
                self.rejected[key] = self.rejected.get(key, 0) + 1
                first = self.last_rejection is None
                self.last_rejection = str(exc)
            if first:
                log.warning("policy link: chunk refused (%s): %s", key, exc)
            return
        self._replies.append(reply)
        with self._lock:
            self._counts["chunks"] += 1

    def _on_status(self, sample: Any) -> None:
        try:
            shape, obj = decode_status(sample.payload.to_bytes())
            std = obj.get("action_std")
            if std is not None:
                arr = np.asarray(std, dtype=np.float64)
                if arr.shape != (38,) or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
                    raise PolicyWireError("status: action_std must be 38 finite positive numbers")
                self.action_std = arr
        except (PolicyWireError, TypeError, ValueError):
            with self._lock:
                self._counts["bad_status"] += 1
            return
        if not self._shape_known:
            self.shape, self._shape_known = shape, True
        self._status, self._heard_ns = obj, time.monotonic_ns()

    # --- the restart watcher's side (its thread; teleop_rt/child_restart.py) ---------------------------

    def _exit_code(self) -> int | None:
        proc = self.process.proc
        return None if proc is None else proc.poll()

    def _silent_s(self) -> float | None:
        """How long the running child has sent no status (it sends 5 a second); None: none yet."""
        heard = self._heard_ns
        return None if not heard else (time.monotonic_ns() - heard) / 1e9

    def _died(self, code: int) -> float:
        """The child is gone: how long it ran (the watch thread has set the failure: the robot holds)."""
        self._death = f"the inference process exited (code {code})"
        return time.monotonic() - self._started_s

    def _respawn(self) -> bool:
        """A new child on the same endpoint, ready and heard from; False: stopping.

        Raises:
            RuntimeError: it did not start or report (a failed restart: the watcher waits the next backoff).
        """
        if self._stop.is_set():
            return False
        heard = self._heard_ns
        self.process.start()  # the same arguments and port: this side's session reconnects to it
        try:
            self._await_status(heard)
        except PolicyProcessError:
            self.process.kill()
            raise
        if self._stop.is_set():  # stop() raced the restart: it terminates what runs now
            return False
        log.info("policy: the inference process was restarted; the policy goes on")
        return True

    def _watch(self) -> None:
        while not self._stop.wait(0.05):
            proc = self.process.proc
            code = None if proc is None else proc.poll()
            watcher = self.watcher
            if watcher.gave_up or watcher.restarting:  # the death stays the cause until a new child speaks
                then = self._death or "the inference process exited"
                failure: str | None = f"{then}; {'not restarted again: restart the runtime' if watcher.gave_up else 'restarting it'}"
            elif code is not None:
                failure = f"the inference process exited (code {code})"
            elif time.monotonic_ns() - self._heard_ns > self.silent_after_ns:
                failure = f"the inference process has been silent for over {self.silent_after_ns / 1e9:g} s"
            else:
                failure = None
            if failure != self._failure:
                if failure is not None:
                    log.error("policy: %s; the robot holds", failure)
                self._failure = failure

    def counts(self) -> dict[str, int]:
        """This side's counters (requests put, put errors, chunks accepted, bad status messages): a copy."""
        with self._lock:
            return dict(self._counts)

    def status_fields(self) -> dict[str, Any]:
        """``{"policy": {...}}``: the child's newest status with this side's view of it."""
        proc = self.process.proc
        with self._lock:
            link = {**self._counts, "rejected": dict(self.rejected), "last_rejection": self.last_rejection}
        child = {k: v for k, v in self._status.items() if k != "action_std"}
        return {
            "policy": {
                "process": {
                    "alive": self.alive,
                    "pid": None if proc is None else proc.pid,
                    "exit_code": None if proc is None else proc.poll(),
                    **self.watcher.status(),  # restarts, failed_restarts, hangs, gave_up, restarting, last_restart
                },
                "failure": self._failure,
                "link": link,
                "child": child,
            }
        }


def _reason_class(message: str) -> str:
    """A short counter name for a refused chunk's reason."""
    m = message.lower()
    for key, words in (
        ("oversized", ("over the",)),
        ("non_finite", ("nan", "inf")),
        ("out_of_range", ("beyond",)),
        ("wrong_shape", ("rows", "values a row", "does not match")),
        ("version", ("version",)),
    ):
        if any(w in m for w in words):
            return key
    return "malformed"
