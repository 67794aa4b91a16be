"""Atomic, durable file writes: temp file in the same folder, fsync, ``os.replace``, fsync the folder.

A reader (or a process restarted after ``kill -9`` / power loss) sees either
the old file or the new one, never half of one. Temp names start with
``.tmp-`` so a validator can point out leftovers.
"""

from __future__ import annotations

import io
import json
import os
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

TMP_PREFIX = ".tmp-"


def fsync_dir(path: Path) -> None:
    """Make a rename or a new file in ``path`` durable (no-op where directories cannot be opened)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Replace ``path`` with ``data`` atomically and durably."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f"{TMP_PREFIX}{os.getpid()}-{path.name}"
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)  # a full disk (ENOSPC, EFBIG) leaves no temp file behind to fill it further
        raise
    fsync_dir(path.parent)


def atomic_write_json(path: Path, obj: Any) -> None:
    """``json.dumps(obj, indent=4)`` to ``path``, atomically (NaN refused)."""
    atomic_write_bytes(path, (json.dumps(obj, indent=4, allow_nan=False) + "\n").encode("utf-8"))


def atomic_write_parquet(path: Path, table: pa.Table) -> bytes:
    """Write ``table`` as parquet to ``path`` atomically; returns the file's bytes (for checksums)."""
    buf = io.BytesIO()
    pq.write_table(table, buf, compression="snappy")
    data = buf.getvalue()
    atomic_write_bytes(path, data)
    return data
