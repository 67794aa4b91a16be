"""The shared memory between the runtime and its link process: seqlock slots, an event ring and plain words.

Nothing here takes a lock or waits. One file in ``/dev/shm`` (``LinkArea``) is mapped by both processes;
every region in it has exactly one writing process (docs/operator_link.md, "The link process"):

- a **slot** (:class:`Slot`) holds the newest payload of one kind (the operator sample, the link's stats,
  a status message...). Its writer makes the 64-bit sequence odd, writes length, CRC-32 and payload, and
  makes it even again; a reader copies the payload between two reads of the sequence and keeps the copy only
  if the sequence was even and unchanged and the CRC matches; otherwise it tries again, a bounded number of
  times, then reports *busy* (the caller keeps what it had and looks again next tick). A writer that dies
  in the middle leaves the sequence odd: the readers see nothing new, which is what a stale source is.
  The CRC makes a torn copy impossible to take for a good one even where stores are not seen in order.
- the **event ring** (:class:`Ring`) keeps the last ``n`` records of a stream that must not lose entries
  between two reads (connects, episodes); its reader counts what it missed.
- **words** are single aligned 64-bit values (a heartbeat, the reader's acknowledgement): one store, one load.

The writer of a slot must be one thread at a time (the parent's side wraps its slots in a lock of its own).
"""

from __future__ import annotations

import mmap
import os
import secrets
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

SHM_DIR = Path("/dev/shm")
_SLOT_HEADER = struct.Struct("<II")  # length, CRC-32; after the 8-byte sequence
SLOT_OVERHEAD = 16
_TRIES = 4


class AreaError(RuntimeError):
    """The shared area could not be made or mapped, or is not one of ours."""


@dataclass(frozen=True)
class Region:
    """Where a slot, ring or word lives in the area: byte ``offset`` and ``size`` (8-aligned)."""

    offset: int
    size: int


class Slot:
    """The newest payload of one kind (module docstring). ``capacity``: the largest payload [bytes]."""

    def __init__(self, buf: mmap.mmap, region: Region) -> None:
        if region.offset % 8 or region.size <= SLOT_OVERHEAD:
            raise AreaError(f"a slot needs an 8-aligned offset and more than {SLOT_OVERHEAD} bytes, got {region}")
        self._buf = buf
        self._seq = np.frombuffer(buf, dtype=np.uint64, count=1, offset=region.offset)  # one aligned 8-byte store / load
        self._header = region.offset + 8
        self._data = region.offset + SLOT_OVERHEAD
        self.capacity = region.size - SLOT_OVERHEAD
        self.busy = 0  # reads that gave up (the writer was busy every time)

    @property
    def sequence(self) -> int:
        """The current sequence (even: a complete payload; 0: never written)."""
        return int(self._seq[0])

    def write(self, payload: bytes | bytearray | memoryview) -> int:
        """Publish ``payload`` (one writer at a time); returns the new, even sequence.

        Raises:
            ValueError: it is larger than the slot's capacity (nothing is written).
        """
        n = len(payload)
        if n > self.capacity:
            raise ValueError(f"{n} bytes is over the slot's {self.capacity}")
        s = int(self._seq[0])
        s += 1 if s % 2 == 0 else 0  # odd: being written (a writer that died mid-write left it odd; go on from there)
        self._seq[0] = s
        _SLOT_HEADER.pack_into(self._buf, self._header, n, zlib.crc32(payload))
        self._buf[self._data : self._data + n] = payload
        self._seq[0] = s + 1
        return s + 1

    def read(self, known: int) -> tuple[int, bytes] | None:
        """``(sequence, payload)`` if the slot holds a payload newer than sequence ``known``, else None. Never waits.

        None also when the writer was busy on every try (counted in :attr:`busy`): look again later.
        """
        buf = self._buf
        for _ in range(_TRIES):
            s1 = int(self._seq[0])
            if s1 == known or s1 == 0:
                return None
            if s1 % 2:
                continue
            n, crc = _SLOT_HEADER.unpack_from(buf, self._header)
            if n > self.capacity:
                continue
            data = buf[self._data : self._data + n]  # a copy (mmap slices are bytes)
            if int(self._seq[0]) != s1 or zlib.crc32(data) != crc:
                continue
            return s1, data
        self.busy += 1
        return None


_RING_RECORD = struct.Struct("<HI")  # length, CRC-32


class Ring:
    """The last ``records`` entries of a stream, each up to ``record_size - 6`` bytes; one writer, one reader."""

    def __init__(self, buf: mmap.mmap, region: Region, record_size: int) -> None:
        if region.offset % 8 or record_size < 16 or (region.size - 8) // record_size < 2:
            raise AreaError(f"a ring needs an 8-aligned offset and room for two records, got {region}, {record_size}")
        self._buf = buf
        self._count = np.frombuffer(buf, dtype=np.uint64, count=1, offset=region.offset)  # records ever written
        self._base = region.offset + 8
        self._record = record_size
        self.records = (region.size - 8) // record_size
        self.max_entry = record_size - _RING_RECORD.size
        self._read = 0  # the reader's position (records consumed or counted as lost)
        self.lost = 0  # records the reader missed: overwritten before it looked, or torn

    def append(self, entry: bytes) -> None:
        """Write one entry (the writer's side).

        Raises:
            ValueError: it is larger than :attr:`max_entry`.
        """
        if len(entry) > self.max_entry:
            raise ValueError(f"{len(entry)} bytes is over the ring's {self.max_entry}")
        w = int(self._count[0])
        at = self._base + (w % self.records) * self._record
        _RING_RECORD.pack_into(self._buf, at, len(entry), zlib.crc32(entry))
        self._buf[at + _RING_RECORD.size : at + _RING_RECORD.size + len(entry)] = entry
        self._count[0] = w + 1

    def take(self) -> list[bytes]:
        """The entries written since the previous call, oldest first (the reader's side). Never waits."""
        w = int(self._count[0])
        if w == self._read:
            return []
        start = max(self._read, w - self.records)
        self.lost += start - self._read
        copies = []
        for i in range(start, w):
            at = self._base + (i % self.records) * self._record
            n, crc = _RING_RECORD.unpack_from(self._buf, at)
            data = self._buf[at + _RING_RECORD.size : at + _RING_RECORD.size + min(n, self.max_entry)]
            copies.append((i, n, crc, data))
        oldest_intact = int(self._count[0]) - self.records  # records below this were overwritten while we copied
        out = []
        for i, n, crc, data in copies:
            if i < oldest_intact or n > self.max_entry or zlib.crc32(data) != crc:
                self.lost += 1
                continue
            out.append(data)
        self._read = w
        return out


class Word:
    """One aligned 64-bit value (a heartbeat, an acknowledgement)."""

    def __init__(self, buf: mmap.mmap, region: Region) -> None:
        if region.offset % 8 or region.size < 8:
            raise AreaError(f"a word needs 8 aligned bytes, got {region}")
        self._word = np.frombuffer(buf, dtype=np.int64, count=1, offset=region.offset)

    def get(self) -> int:
        return int(self._word[0])

    def set(self, value: int) -> None:
        self._word[0] = value


class MappedFile:
    """A file in ``/dev/shm`` mapped read-write; the creator removes the name, the mapping lives on in both processes."""

    def __init__(self, path: Path, buf: mmap.mmap, owner: bool) -> None:
        self.path = path
        self.buf = buf
        self._owner = owner

    @classmethod
    def create(cls, size: int, prefix: str = "teleop-rt-link-") -> MappedFile:
        """A new zero-filled file of ``size`` bytes (mode 0600; pages are only backed once written).

        Raises:
            AreaError: ``/dev/shm`` is missing or full.
        """
        path = SHM_DIR / f"{prefix}{os.getpid()}-{secrets.token_hex(4)}"
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
        except OSError as exc:
            raise AreaError(f"cannot create {path}: {exc}") from exc
        try:
            os.ftruncate(fd, size)
            buf = mmap.mmap(fd, size)
        except OSError as exc:
            path.unlink(missing_ok=True)
            raise AreaError(f"cannot map {path}: {exc}") from exc
        finally:
            os.close(fd)
        return cls(path, buf, owner=True)

    @classmethod
    def attach(cls, path: Path, size: int) -> MappedFile:
        """Map an existing file made by :meth:`create` (the child's side).

        Raises:
            AreaError: missing, or not ``size`` bytes.
        """
        try:
            fd = os.open(path, os.O_RDWR)
        except OSError as exc:
            raise AreaError(f"cannot open {path}: {exc}") from exc
        try:
            actual = os.fstat(fd).st_size
            if actual != size:
                raise AreaError(f"{path} is {actual} bytes, expected {size}")
            buf = mmap.mmap(fd, size)
        except OSError as exc:
            raise AreaError(f"cannot map {path}: {exc}") from exc
        finally:
            os.close(fd)
        return cls(path, buf, owner=False)

    def unlink(self) -> None:
        """Remove the name (the creator, once the child has mapped it: no file is left behind whoever dies)."""
        if self._owner:
            self.path.unlink(missing_ok=True)
