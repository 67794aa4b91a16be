"""The wire clock: process-monotonic stamps <-> the realtime stamps every message carries.

Inside a process every stamp is ``time.monotonic_ns()`` (DESIGN.md, "Conventions"); on the wire (Zenoh
messages, video frames, the operator link) times are nanoseconds of the realtime clock, as ROS
``header.stamp``. :class:`WireClock` converts with **one offset sampled when it is built**
(``realtime - monotonic``, the tightest of a few bracketed readings), so a difference of two wire stamps
of one process is a true monotonic duration even if NTP steps the realtime clock later. The price: a
later step of the realtime clock is not followed (restart the process after a large clock step).
Machines on one robot are expected to be time synchronised (chrony/PTP) when drivers run on several.

Pure apart from reading the clocks once at construction (no I/O, no thread).
"""

from __future__ import annotations

import time


def sample_realtime_offset(tries: int = 5) -> int:
    """``time.time_ns() - time.monotonic_ns()`` [ns], from the tightest of ``tries`` bracketed readings."""
    best_width: int | None = None
    best = 0
    for _ in range(max(1, tries)):
        m0 = time.monotonic_ns()
        r = time.time_ns()
        m1 = time.monotonic_ns()
        width = m1 - m0
        if best_width is None or width < best_width:
            best_width = width
            best = r - (m0 + m1) // 2
    return best


class WireClock:
    """Converts process-monotonic stamps to realtime-clock (wire) stamps and back, with a fixed offset."""

    def __init__(self, offset_ns: int | None = None) -> None:
        """Args:
        offset_ns: realtime - monotonic [ns]; None samples it now (:func:`sample_realtime_offset`).
        """
        self.offset_ns = sample_realtime_offset() if offset_ns is None else int(offset_ns)

    def to_wire(self, monotonic_ns: int) -> int:
        """A monotonic stamp as realtime-clock ns."""
        return int(monotonic_ns) + self.offset_ns

    def from_wire(self, wire_ns: int) -> int:
        """A realtime-clock stamp (of this machine, or of a synchronised one) as monotonic ns of this process."""
        return int(wire_ns) - self.offset_ns
