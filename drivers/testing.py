"""Helpers to run driver processes in tests and benchmarks: free loopback ports, a process handle that is always killed."""

from __future__ import annotations

import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import IO, TypeVar

REPO_ROOT = Path(__file__).resolve().parent.parent

T = TypeVar("T")


def wait_for(cond: Callable[[], T], timeout_s: float = 60.0, what: str = "condition", detail: Callable[[], object] | None = None) -> T:
    """Poll ``cond`` until it returns something truthy, and return that (``assert wait_for(...)`` reads well too).

    Raises ``AssertionError`` naming ``what``, the last value and ``detail()`` after ``timeout_s``. The deadline is
    a hang guard, not a measurement: generous, because on a loaded 2-core machine a condition that takes
    milliseconds alone can take seconds. The one wait of the tests: use it rather than writing another.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() > deadline:
            extra = f"; {detail()}" if detail is not None else ""
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what} (last: {repr(value)[:200]}){extra}")
        time.sleep(0.005)


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


PARENT_ENV = "TELEOP_RT_PARENT_PID"  # set for every child a DriverProcess starts


def exit_with_parent() -> None:
    """Called first thing by a child's main: SIGTERM when the parent process dies (Linux PR_SET_PDEATHSIG), so no
    child outlives a killed runtime. Done after exec, in the child (a preexec hook is unsafe in a threaded parent);
    a parent that died before this line is caught by comparing the parent pid."""
    expected = os.environ.get(PARENT_ENV)
    if not expected:
        return
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux: the parent's finally still stops it
        return
    if str(os.getppid()) != expected:
        os.kill(os.getpid(), signal.SIGTERM)


class DriverProcess:
    """``python -m drivers <args>`` (or another ``module``) as a child process; :meth:`start` waits for its ``ready`` line.

    Use as a context manager (or call :meth:`kill` in ``finally``): the child never outlives the test. It also gets
    SIGTERM if this process dies without a chance to stop it (its main calls :func:`exit_with_parent`).
    """

    def __init__(
        self,
        args: Sequence[str],
        ready_timeout_s: float = 30.0,
        module: str = "drivers",
        env: dict[str, str] | None = None,
        stdin: bool = False,
    ) -> None:
        self.args = list(args)
        self.ready_timeout_s = ready_timeout_s
        self.module = module
        self.env = env or {}
        self.stdin = stdin  # keep a pipe to the child's stdin (``send_line``)
        self.proc: subprocess.Popen[str] | None = None
        self.output: list[str] = []
        self._lines: queue.Queue[str | None] = queue.Queue()

    def start(self) -> DriverProcess:
        env = dict(os.environ, PYTHONUNBUFFERED="1", **{PARENT_ENV: str(os.getpid())}, **self.env)
        self.output = []
        self._lines = queue.Queue()
        prefix = ["--log-level", "WARNING"] if self.module == "drivers" else []
        self.proc = subprocess.Popen(
            [sys.executable, "-m", self.module, *prefix, *self.args],
            cwd=REPO_ROOT,
            env=env,
            stdin=subprocess.PIPE if self.stdin else subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        if self.proc.stdout is None:  # cannot happen with stdout=PIPE; a check rather than an assert
            raise RuntimeError(f"{self.module} {self.args}: started without a stdout pipe")
        threading.Thread(target=self._pump, args=(self.proc.stdout, self._lines), daemon=True).start()
        deadline = time.monotonic() + self.ready_timeout_s
        while True:
            try:
                line = self._lines.get(timeout=max(0.01, deadline - time.monotonic()))
            except queue.Empty:
                line = ""
            if line is None or time.monotonic() > deadline:
                self.kill()
                raise RuntimeError(f"driver {self.args} did not get ready:\n" + "".join(self.output[-40:]))
            if line.strip().endswith(": ready"):
                return self

    def _pump(self, stdout: IO[str], lines: queue.Queue[str | None]) -> None:
        for line in stdout:
            self.output.append(line)
            lines.put(line)
        lines.put(None)

    @property
    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def send_line(self, line: str) -> bool:
        """Write one line to the child's stdin (``stdin=True``); False if it is gone."""
        if self.proc is None or self.proc.stdin is None:
            return False
        try:
            self.proc.stdin.write(line.rstrip("\n") + "\n")
            self.proc.stdin.flush()
        except (BrokenPipeError, ValueError, OSError):
            return False
        return True

    def sigkill(self) -> None:
        """Kill without any chance to clean up (what a crash looks like)."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(10)

    def terminate(self, timeout_s: float = 10.0) -> int | None:
        """SIGTERM, then wait; SIGKILL if it does not stop. Returns the exit code."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        return self.proc.returncode

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)

    def __enter__(self) -> DriverProcess:
        # ``with DriverProcess(...).start():`` must not start a second process (and orphan the first)
        return self if self.alive else self.start()

    def __exit__(self, *exc: object) -> None:
        self.kill()


def make_test_certs(d: Path) -> None:
    """A throwaway CA (``ca.pem``) and a router certificate for localhost/127.0.0.1 (``router.key``, ``router.pem``) in ``d``; needs openssl."""

    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=d, check=True, capture_output=True)

    run(
        "req",
        "-x509",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        "ca.key",
        "-out",
        "ca.pem",
        "-days",
        "1",
        "-subj",
        "/CN=teleop-rt test CA",
    )
    run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "router.key", "-out", "router.csr", "-subj", "/CN=localhost")
    (d / "ext.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    run(
        "x509",
        "-req",
        "-in",
        "router.csr",
        "-CA",
        "ca.pem",
        "-CAkey",
        "ca.key",
        "-CAcreateserial",
        "-out",
        "router.pem",
        "-days",
        "1",
        "-extfile",
        "ext.cnf",
    )
