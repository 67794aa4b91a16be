"""One writer per dataset folder: ``<root>/.recording/lock``, an advisory lock naming its owner.

Whoever writes a dataset (the recorder, ``dataset repair``, ``import-unity``)
holds an exclusive ``flock`` on the lock file for as long as it writes, and
keeps its owner (``{"pid", "host", "since_unix"}``) in it so a refusal can
say who holds it. The kernel drops an ``flock`` when its process dies (even
by ``kill -9``), so a lock file that names an owner but is not locked is
stale: the next writer takes it over and says so. The file is never
removed (removing a lock file races with the next writer opening it); an
empty file means "released".
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import time
from pathlib import Path
from typing import Any

from policy.dataset.lerobot import DatasetError

LOCK_NAME = "lock"


class DatasetLockedError(DatasetError):
    """Another live process writes this dataset (the message names it)."""


def lock_path(root: str | Path) -> Path:
    """Where a dataset's lock file lives (next to the journals)."""
    return Path(root) / ".recording" / LOCK_NAME


def read_owner(root: str | Path) -> dict[str, Any] | None:
    """The owner written in the lock file (None: no file, released, or unreadable)."""
    try:
        text = lock_path(root).read_text()
        owner = json.loads(text) if text.strip() else None
    except (OSError, ValueError):
        return None
    return owner if isinstance(owner, dict) else None


def is_locked(root: str | Path) -> dict[str, Any] | None:
    """The owner if a live process holds the lock now, else None (read-only: takes nothing)."""
    path = lock_path(root)
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return read_owner(root) or {"pid": None, "host": None}
    else:
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


def _describe(owner: dict[str, Any] | None) -> str:
    if not owner:
        return "another process"
    return f"pid {owner.get('pid')} on host {owner.get('host')!r} (since {time.strftime('%Y-%m-%d %H:%M:%S', time.localtime(float(owner.get('since_unix', 0))))})"


class DatasetLock:
    """The exclusive writer lock of one dataset folder; :meth:`acquire` refuses a second writer."""

    def __init__(self, root: str | Path, purpose: str = "recording") -> None:
        self.root = Path(root)
        self.path = lock_path(self.root)
        self.purpose = purpose
        self.took_over: dict[str, Any] | None = None  # the stale owner replaced, if any
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> DatasetLock:
        """Take the lock (a stale one is taken over, see :attr:`took_over`).

        Raises:
            DatasetLockedError: a live process holds it.
        """
        if self._fd is not None:
            return self
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise DatasetLockedError(
                f"{self.root}: dataset is in use by {_describe(read_owner(self.root))} (lock {self.path}); "
                "stop that recorder, or record into another folder"
            ) from None
        except OSError:
            os.close(fd)
            raise
        previous = read_owner(self.root)
        if previous is not None:
            self.took_over = previous  # it names an owner but nobody holds it: that owner died
        owner = {"pid": os.getpid(), "host": socket.gethostname(), "since_unix": time.time(), "purpose": self.purpose}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(owner).encode(), 0)
        os.fsync(fd)
        self._fd = fd
        return self

    def stale_message(self) -> str | None:
        """What :meth:`acquire` took over, as a sentence (None: the lock was free)."""
        if self.took_over is None:
            return None
        return f"took over a stale lock of {_describe(self.took_over)}: that writer is gone"

    def release(self) -> None:
        """Empty the file and unlock (the file stays, see the module docstring)."""
        fd, self._fd = self._fd, None
        if fd is None:
            return
        try:
            os.ftruncate(fd, 0)
        except OSError:
            pass  # a full disk cannot refuse a truncate, but never fail a release
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)

    def __enter__(self) -> DatasetLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()

    def __del__(self) -> None:
        self.release()
