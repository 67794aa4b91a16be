"""NTP-style clock offset between two processes: a pure estimator, the wire layout, a Zenoh client.

Four timestamps per exchange, as in NTP (RFC 5905), all in nanoseconds:

- ``t1``: the client sends the request (client clock),
- ``t2``: the server receives it (server clock),
- ``t3``: the server sends its reply (server clock),
- ``t4``: the client receives the reply (client clock).

Then ``offset = ((t2 - t1) + (t3 - t4)) / 2`` (server - client) and
``delay = (t4 - t1) - (t3 - t2)`` (the round trip less the server's hold
time). Whatever the split of ``delay`` between the two directions, the true
offset lies within ``offset +- delay / 2`` (both one-way delays are >= 0):
that half delay is the uncertainty, and it is smallest for the exchange with
the smallest delay. :class:`ClockSyncEstimator` therefore takes its offset
from the minimum-delay exchange of its last ``filter_size`` exchanges (NTP's
clock filter), and the drift from a robust straight-line fit (Theil-Sen:
median of pairwise slopes) of offset against client time over the
lower-delay half of its window, once the window spans ``drift_min_span_ns``.

The estimator is pure (no I/O, no threads of its own, numpy only), so any
link with a ping/pong can use it (the operator link as well as the drivers).

The wire layout of the drivers' clock queryable ``<ns>/drivers/<name>/clock``
(every :class:`~drivers.node.DriverNode` declares one), little-endian:

- request payload: ``int64 t1`` (8 bytes): the client's wire clock at send;
- reply payload: ``int64 t1, int64 t2, int64 t3`` (24 bytes): ``t1`` echoed,
  the driver's wire clock when the query arrived and when it replied;
- any other request (missing, shorter, longer) gets an error reply (UTF-8
  text) and changes nothing but the driver's ``clock_rejected`` counter.

The wire clock is what the stamps are on: realtime nanoseconds, as
:class:`kinematics.support.clock.WireClock` gives them (realtime read at start-up,
advanced by the monotonic clock). :func:`measure_clock_offset` is the
client side over Zenoh (it imports ``zenoh`` only when called).
"""

from __future__ import annotations

import functools
import math
import numbers
import struct
import threading
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

CLOCK_REQUEST = struct.Struct("<q")  # t1
CLOCK_REPLY = struct.Struct("<qqq")  # t1 (echoed), t2, t3
_INT64 = (-(2**63), 2**63 - 1)
_THEIL_SEN_MAX = 400


class ClockSyncError(ValueError):
    """A rejected exchange or clock message (non-finite, out of order, negative delay, wrong size)."""


class ClockQueryError(RuntimeError):
    """No usable answer from a clock queryable (missing driver, timeout, error replies)."""


# --- one exchange ---------------------------------------------------------------------------


def _as_ns(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ClockSyncError(f"{name} must be a number of nanoseconds, got {value!r}")
    if isinstance(value, numbers.Integral):
        v = int(value)
    else:
        f = float(value)
        if not math.isfinite(f):
            raise ClockSyncError(f"{name} must be finite, got {f!r}")
        v = int(round(f))
    if not _INT64[0] <= v <= _INT64[1]:
        raise ClockSyncError(f"{name} does not fit an int64 of nanoseconds: {v}")
    return v


@dataclass(frozen=True)
class Exchange:
    """One request/reply: ``t1``/``t4`` on the client's clock, ``t2``/``t3`` on the server's [ns].

    Raises:
        ClockSyncError: a stamp that is not a finite number, ``t4 < t1`` or ``t3 < t2`` (out of
            order), or a server hold time longer than the client's wait (negative delay).
    """

    t1: int
    t2: int
    t3: int
    t4: int

    def __post_init__(self) -> None:
        stamps = {n: _as_ns(n, getattr(self, n)) for n in ("t1", "t2", "t3", "t4")}
        for n, v in stamps.items():
            object.__setattr__(self, n, v)  # floats normalised to int ns
        t1, t2, t3, t4 = stamps["t1"], stamps["t2"], stamps["t3"], stamps["t4"]
        if t4 < t1:
            raise ClockSyncError(f"out of order: the reply arrived (t4={t4}) before the request was sent (t1={t1})")
        if t3 < t2:
            raise ClockSyncError(f"out of order: the server replied (t3={t3}) before it received the request (t2={t2})")
        if (t3 - t2) > (t4 - t1):
            raise ClockSyncError(f"negative delay: the server held the request {t3 - t2} ns, longer than the client waited ({t4 - t1} ns)")

    @property
    def delay_ns(self) -> int:
        """Round trip less the server's hold time (>= 0)."""
        return (self.t4 - self.t1) - (self.t3 - self.t2)

    @property
    def hold_ns(self) -> int:
        """Time the server held the request (t3 - t2)."""
        return self.t3 - self.t2

    @property
    def offset_ns(self) -> float:
        """Server clock - client clock, if both directions took the same time."""
        return ((self.t2 - self.t1) + (self.t3 - self.t4)) / 2.0

    @property
    def midpoint_ns(self) -> int:
        """The client time the offset refers to (middle of t1 .. t4)."""
        return self.t1 + (self.t4 - self.t1) // 2


@dataclass(frozen=True)
class ClockOffset:
    """The estimate: ``server = client + offset_ns``, true offset within ``+- uncertainty_ns``.

    Attributes:
        offset_ns: server clock - client clock [ns], from the minimum-delay exchange.
        uncertainty_ns: half that exchange's delay (the classic NTP bound: exact for any split
            of the delay between the directions; it does not cover drift since ``at_ns``).
        rtt_ns: that exchange's round-trip delay (server hold time excluded) [ns].
        drift_ppm: how fast the server clock gains on the client's [ppm] (None: the window
            spans too little time or too few exchanges).
        n: exchanges in the estimator's window.
        at_ns: the client time the offset was measured at (midpoint of that exchange).
    """

    offset_ns: float
    uncertainty_ns: float
    rtt_ns: int
    drift_ppm: float | None
    n: int
    at_ns: int = 0

    def contains(self, offset_ns: float = 0.0) -> bool:
        """True when ``offset_ns`` lies within ``offset_ns +- uncertainty_ns`` (default: 0, the same clock)."""
        return abs(offset_ns - self.offset_ns) <= self.uncertainty_ns

    def offset_at(self, client_ns: int) -> float:
        """The offset at client time ``client_ns``, extrapolated with the drift when it is known."""
        if self.drift_ppm is None:
            return self.offset_ns
        return self.offset_ns + self.drift_ppm * 1e-6 * (client_ns - self.at_ns)

    def describe(self) -> str:
        """One line, e.g. ``offset +3.1 us +- 61.0 us, round trip 122 us, drift n/a, 16 exchanges``."""
        drift = "n/a" if self.drift_ppm is None else f"{self.drift_ppm:+.2f} ppm"
        return (
            f"offset {self.offset_ns / 1e3:+.1f} us +- {self.uncertainty_ns / 1e3:.1f} us, "
            f"round trip {self.rtt_ns / 1e3:.0f} us, drift {drift}, {self.n} exchanges"
        )

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly form."""
        return {
            "offset_ns": self.offset_ns,
            "uncertainty_ns": self.uncertainty_ns,
            "rtt_ns": self.rtt_ns,
            "drift_ppm": self.drift_ppm,
            "n": self.n,
            "at_ns": self.at_ns,
            "contains_zero": self.contains(0.0),
        }


# --- the estimator --------------------------------------------------------------------------


def theil_sen_slope(x: Sequence[float] | np.ndarray, y: Sequence[float] | np.ndarray) -> float:
    """Median of the pairwise slopes ``(y_j - y_i) / (x_j - x_i)`` over pairs with ``x_j != x_i``.

    Raises:
        ClockSyncError: fewer than two distinct ``x``.
    """
    xa = np.asarray(x, dtype=np.float64)
    ya = np.asarray(y, dtype=np.float64)
    if xa.size > _THEIL_SEN_MAX:  # n^2 / 2 pairs: thin evenly beyond a few hundred points
        pick = np.linspace(0, xa.size - 1, _THEIL_SEN_MAX).round().astype(np.intp)
        xa, ya = xa[pick], ya[pick]
    i, j = np.triu_indices(xa.size, k=1)
    dx = xa[j] - xa[i]
    keep = dx != 0
    if not np.any(keep):
        raise ClockSyncError("a slope needs at least two distinct x")
    return float(np.median((ya[j] - ya[i])[keep] / dx[keep]))


class ClockSyncEstimator:
    """Offset, uncertainty, round trip and drift from a window of exchanges (thread-safe).

    Args:
        window: exchanges kept (the oldest is dropped beyond it); the drift fit uses them all.
        filter_size: the offset comes from the minimum-delay exchange among the newest
            ``filter_size`` (NTP uses 8: old exchanges go stale when the clocks drift);
            ``None`` (or more than ``window``): the whole window (a short burst, where
            staleness does not matter).
        drift_min_span_ns: the drift is estimated only when the window spans at least this
            much client time (a short window cannot separate drift from delay noise).
        drift_min_samples: ... and holds at least this many exchanges.

    Raises:
        ValueError: a parameter out of range.
    """

    def __init__(
        self, window: int = 64, filter_size: int | None = 8, drift_min_span_ns: int = 10_000_000_000, drift_min_samples: int = 8
    ) -> None:
        if not (isinstance(window, int) and window >= 1):
            raise ValueError(f"window must be an int >= 1, got {window!r}")
        if filter_size is not None and not (isinstance(filter_size, int) and filter_size >= 1):
            raise ValueError(f"filter_size must be None or an int >= 1, got {filter_size!r}")
        if not (isinstance(drift_min_span_ns, int) and drift_min_span_ns > 0):
            raise ValueError(f"drift_min_span_ns must be an int > 0, got {drift_min_span_ns!r}")
        if not (isinstance(drift_min_samples, int) and drift_min_samples >= 3):
            raise ValueError(f"drift_min_samples must be an int >= 3, got {drift_min_samples!r}")
        self.window = window
        self.filter_size = filter_size
        self.drift_min_span_ns = drift_min_span_ns
        self.drift_min_samples = drift_min_samples
        self._exchanges: deque[Exchange] = deque(maxlen=window)
        self._lock = threading.Lock()

    def add(self, t1: int, t2: int, t3: int, t4: int) -> Exchange:
        """Validate and keep one exchange; returns it.

        Raises:
            ClockSyncError: (a ValueError) a non-finite or non-numeric stamp, an out-of-order
                exchange or a negative delay; the estimator is unchanged.
        """
        ex = Exchange(t1, t2, t3, t4)
        with self._lock:
            self._exchanges.append(ex)
        return ex

    def add_exchange(self, exchange: Exchange) -> None:
        """Keep an already validated :class:`Exchange`."""
        if not isinstance(exchange, Exchange):
            raise ClockSyncError(f"expected an Exchange, got {type(exchange).__name__}")
        with self._lock:
            self._exchanges.append(exchange)

    def reset(self) -> None:
        """Forget every exchange (e.g. after the peer restarted)."""
        with self._lock:
            self._exchanges.clear()

    @property
    def n(self) -> int:
        """Exchanges in the window."""
        return len(self._exchanges)

    @property
    def exchanges(self) -> tuple[Exchange, ...]:
        """The window, oldest first."""
        with self._lock:
            return tuple(self._exchanges)

    def estimate(self) -> ClockOffset:
        """The current estimate.

        Raises:
            ClockSyncError: no exchange yet.
        """
        window = self.exchanges
        if not window:
            raise ClockSyncError("no clock exchange yet: nothing to estimate from")
        recent = window if self.filter_size is None else window[-self.filter_size :]
        best = min(recent, key=lambda e: e.delay_ns)  # the first of equal delays: stable
        return ClockOffset(
            offset_ns=best.offset_ns,
            uncertainty_ns=best.delay_ns / 2.0,
            rtt_ns=best.delay_ns,
            drift_ppm=self._drift_ppm(window),
            n=len(window),
            at_ns=best.midpoint_ns,
        )

    def _drift_ppm(self, window: Sequence[Exchange]) -> float | None:
        if len(window) < self.drift_min_samples:
            return None
        t0 = min(e.midpoint_ns for e in window)
        x = np.array([e.midpoint_ns - t0 for e in window], dtype=np.float64)  # relative: float64 keeps ns
        if float(x.max()) < self.drift_min_span_ns:
            return None
        delay = np.array([e.delay_ns for e in window], dtype=np.float64)
        y = np.array([e.offset_ns for e in window], dtype=np.float64)
        # High-delay exchanges carry the most asymmetry noise: fit the lower-delay half only.
        keep = delay <= np.median(delay)
        if np.count_nonzero(keep) < 3 or float(np.ptp(x[keep])) < self.drift_min_span_ns / 2:
            keep = np.ones_like(keep)
        try:
            return theil_sen_slope(x[keep], y[keep]) * 1e6
        except ClockSyncError:
            return None


# --- wire layout ----------------------------------------------------------------------------


def encode_clock_request(t1: int) -> bytes:
    """The 8-byte request: ``int64 t1`` little-endian."""
    return CLOCK_REQUEST.pack(_as_ns("t1", t1))


def decode_clock_request(payload: bytes | None) -> int:
    """``t1`` of a request.

    Raises:
        ClockSyncError: no payload or not exactly 8 bytes.
    """
    if payload is None:
        raise ClockSyncError(f"clock request needs a payload: int64 t1 ({CLOCK_REQUEST.size} bytes, little-endian)")
    if len(payload) != CLOCK_REQUEST.size:
        raise ClockSyncError(f"clock request must be {CLOCK_REQUEST.size} bytes (int64 t1, little-endian), got {len(payload)}")
    return int(CLOCK_REQUEST.unpack(payload)[0])


def encode_clock_reply(t1: int, t2: int, t3: int) -> bytes:
    """The 24-byte reply: ``int64 t1, t2, t3`` little-endian."""
    return CLOCK_REPLY.pack(t1, t2, t3)


def decode_clock_reply(payload: bytes) -> tuple[int, int, int]:
    """``(t1, t2, t3)`` of a reply.

    Raises:
        ClockSyncError: not exactly 24 bytes.
    """
    if len(payload) != CLOCK_REPLY.size:
        raise ClockSyncError(f"clock reply must be {CLOCK_REPLY.size} bytes (int64 t1, t2, t3), got {len(payload)}")
    t1, t2, t3 = CLOCK_REPLY.unpack(payload)
    return int(t1), int(t2), int(t3)


def serve_clock_query(query: Any, reply_key: str, now_ns: Callable[[], int]) -> bool:
    """Answer one Zenoh clock query on ``reply_key``; returns False (after an error reply) for a bad request.

    ``t2`` is read first thing, ``t3`` as late as possible, so the hold time is what the server
    really held the request.
    """
    t2 = now_ns()
    payload = query.payload
    try:
        if payload is not None and len(payload) != CLOCK_REQUEST.size:  # no copy of an oversized payload
            raise ClockSyncError(f"clock request must be {CLOCK_REQUEST.size} bytes (int64 t1, little-endian), got {len(payload)}")
        t1 = decode_clock_request(None if payload is None else payload.to_bytes())
    except ClockSyncError as exc:
        query.reply_err(str(exc))
        return False
    query.reply(reply_key, encode_clock_reply(t1, t2, now_ns()))
    return True


# --- the Zenoh client -----------------------------------------------------------------------


def clock_exchanges(session: Any, key: str, exchanges: int, timeout_s: float, now_ns: Callable[[], int]) -> tuple[list[Exchange], int]:
    """Query ``key`` up to ``exchanges`` times, one after the other, within ``timeout_s`` in all.

    Returns:
        (the exchanges that came back, how many queries got no reply in time).

    Raises:
        ClockQueryError: nobody answers ``key`` (the first query ends without a reply: no such
            queryable), an error reply, or a reply that does not echo ``t1``.
        ValueError: ``exchanges`` < 1 or a non-positive / non-finite ``timeout_s``.
    """
    import time

    import zenoh

    if isinstance(exchanges, bool) or not isinstance(exchanges, int) or exchanges < 1:
        raise ValueError(f"exchanges must be an int >= 1, got {exchanges!r}")
    if not (isinstance(timeout_s, (int, float)) and math.isfinite(timeout_s) and timeout_s > 0):
        raise ValueError(f"timeout_s must be a finite number > 0, got {timeout_s!r}")
    deadline = time.monotonic() + timeout_s
    out: list[Exchange] = []
    lost = 0
    for _ in range(exchanges):
        left = deadline - time.monotonic()
        if left <= 0:
            break
        done = threading.Event()
        replies: list[tuple[int, Any]] = []

        def on_reply(reply: Any, replies: list[tuple[int, Any]] = replies) -> None:
            replies.append((now_ns(), reply))  # t4 first: this runs on Zenoh's own thread

        t1 = now_ns()
        request = encode_clock_request(t1)
        try:
            # indirect=False: the callback runs on Zenoh's thread, so t4 has no Python thread hop.
            handler = zenoh.handlers.Callback(on_reply, done.set, indirect=False)
        except TypeError:  # a zenoh without the (unstable) flag
            handler = zenoh.handlers.Callback(on_reply, done.set)
        # NONE consolidation: each reply is delivered at once, not held until the query ends.
        session.get(key, handler, payload=request, consolidation=zenoh.ConsolidationMode.NONE, timeout=left)
        if not done.wait(left + 1.0):  # zenoh ends every query at its timeout; this is a backstop
            lost += 1
            continue
        oks = [(t4, r.ok) for t4, r in replies if r.ok is not None]
        errs = [r.err for _, r in replies if r.err is not None]
        if errs and not oks:
            raise ClockQueryError(f"{key}: error reply: {errs[0].payload.to_bytes().decode('utf-8', 'replace')}")
        if not oks:
            if not out and not replies and time.monotonic() < deadline:
                raise ClockQueryError(f"nobody answers {key}: is the driver running and connected?")
            lost += 1
            continue
        t4, sample = oks[0]
        try:
            e1, t2, t3 = decode_clock_reply(sample.payload.to_bytes())
            if e1 != t1:
                raise ClockSyncError(f"the reply echoes t1={e1}, not ours ({t1})")
            out.append(Exchange(t1, t2, t3, t4))
        except ClockSyncError as exc:
            raise ClockQueryError(f"{key}: bad clock reply: {exc}") from None
    return out, lost


def measure_clock_offset(
    session: Any, key: str, exchanges: int = 16, timeout_s: float = 5.0, now_ns: Callable[[], int] | None = None
) -> ClockOffset:
    """The clock offset of the queryable at ``key`` against ``now_ns`` (default: realtime), over Zenoh.

    One burst of ``exchanges`` back-to-back exchanges; the offset comes from the minimum-delay
    one of them all (a burst of milliseconds: no drift to speak of, so ``drift_ppm`` is None
    unless the burst spans 10 s).

    Raises:
        ClockQueryError: nobody answers, an error reply, or no reply within ``timeout_s``.
        ValueError: bad ``exchanges`` or ``timeout_s``.
    """
    import time

    clock = now_ns or time.time_ns
    got, lost = clock_exchanges(session, key, exchanges, timeout_s, clock)
    if not got:
        raise ClockQueryError(f"no clock reply from {key} within {timeout_s:g} s ({lost} queries unanswered)")
    est = ClockSyncEstimator(window=len(got), filter_size=None, drift_min_samples=min(8, max(3, len(got))))
    for e in got:
        est.add_exchange(e)
    return est.estimate()


BOOT_ID_PATH = "/proc/sys/kernel/random/boot_id"


@functools.cache
def machine_boot_id() -> str | None:
    """This boot of this machine (Linux's ``boot_id``; None where there is none): processes that report the same one
    read the same ``CLOCK_MONOTONIC``."""
    try:
        with open(BOOT_ID_PATH, encoding="ascii") as f:
            return f.read().strip() or None
    except (OSError, UnicodeDecodeError):
        return None


def wire_clock_status(offset_ns: int) -> dict[str, Any]:
    """A driver status's ``wire_clock``: its :class:`~kinematics.support.clock.WireClock` start-up offset
    (realtime - monotonic, read once) and this machine's boot id."""
    return {"offset_ns": int(offset_ns), "boot_id": machine_boot_id()}


def same_machine_offset_ns(status: Any, own_offset_ns: int) -> int | None:
    """What a clock exchange with that driver must find (driver - runtime [ns]) when it runs on this machine and boot.

    Both processes' wire clocks are the one monotonic clock plus each one's realtime offset read at its start-up,
    so on one machine the true offset is the difference of the two start-up offsets: 0 while nothing moved the
    realtime clock between the start-ups, else how far a host's slew or step moved it. None: another machine (or
    boot), no boot id here, or a status without a well-formed ``wire_clock`` (an older driver, a bridge).
    """
    wire = status.get("wire_clock") if isinstance(status, dict) else None
    if not isinstance(wire, dict):
        return None
    offset, boot = wire.get("offset_ns"), wire.get("boot_id")
    here = machine_boot_id()
    if isinstance(offset, bool) or not isinstance(offset, int) or not isinstance(boot, str) or here is None or boot != here:
        return None
    return offset - int(own_offset_ns)


def clock_line(who: str, offset: ClockOffset, same_machine_ns: int | None = None) -> str:
    """``clock offset <who> (driver - runtime): ...; 0 within the uncertainty: yes`` and, for a driver on this machine
    (``same_machine_ns``: :func:`same_machine_offset_ns`), whether that truth is within it, which must be so."""
    line = (
        f"clock offset {who} (driver - runtime): {offset.describe()}; 0 within the uncertainty: {'yes' if offset.contains(0.0) else 'NO'}"
    )
    if same_machine_ns is not None:
        line += (
            f"; same machine: the start-up offsets differ by {same_machine_ns / 1e3:+.1f} us, "
            f"within the uncertainty: {'yes' if offset.contains(same_machine_ns) else 'NO'}"
        )
    return line


__all__ = [
    "CLOCK_REPLY",
    "CLOCK_REQUEST",
    "ClockOffset",
    "ClockQueryError",
    "ClockSyncError",
    "ClockSyncEstimator",
    "Exchange",
    "clock_exchanges",
    "clock_line",
    "machine_boot_id",
    "same_machine_offset_ns",
    "wire_clock_status",
    "decode_clock_reply",
    "decode_clock_request",
    "encode_clock_reply",
    "encode_clock_request",
    "measure_clock_offset",
    "serve_clock_query",
    "theil_sen_slope",
]
