"""Per-hop latency telemetry the runtime measures about itself, for status messages and recording rows.

:class:`LatencyTelemetry` is one of the loop's tick observers
(:mod:`teleop_rt.observers`): fed once per tick (a few integer stores, no
allocation on the hot path beyond a bounded deque); whoever
publishes status reads :meth:`LatencyTelemetry.status_fields`, which a
headset can show as its own latency, and the recorder reads
:meth:`LatencyTelemetry.latest`.

Hops, all on the runtime's monotonic clock (one clock, no offset):

- ``link_to_tick``: operator sample received on the link -> the first tick
  that used it starts;
- ``tick_to_command``: that tick's start -> its command handed to the backend;
- ``arrival_to_command``: the two together (DESIGN.md's "operator sample
  arrival -> command on the wire");
- ``command_to_state``: a command handed to the backend -> the first joint
  state that acknowledges it received back (backends whose ``command_ack``
  reports acknowledgements, e.g. the Zenoh drivers; the in-process stand-in
  applies commands directly, reports None and has no such hop).

``last_sample`` in the status carries the stamps of the newest sample that
drove a command, as realtime-clock ns (the wire's clock), next to the
sender's own ``sent_ns``: a headset that estimated its clock offset with
``ping`` / ``pong`` computes its send -> receive -> command hops from it.
"""

from __future__ import annotations

import collections
import threading
from dataclasses import dataclass

from kinematics.support.clock import WireClock
from kinematics.support.samples import SampleRing, percentiles
from teleop_rt.observers import TickRecord

HOPS = ("link_to_tick", "tick_to_command", "arrival_to_command", "command_to_state")
DEFAULT_WINDOW = 1024  # per hop: about 8.5 s of ticks at 120 Hz
MAX_PENDING_COMMANDS = 256  # commands awaiting an acknowledgement (about 2 s at 120 Hz): older ones are dropped


@dataclass(frozen=True)
class HopSummary:
    """One hop over the telemetry window."""

    median_ms: float
    p99_ms: float
    max_ms: float
    n: int  # samples in the window
    total: int  # samples since start

    def as_dict(self) -> dict[str, float | int]:
        return {
            "median_ms": round(self.median_ms, 3),
            "p99_ms": round(self.p99_ms, 3),
            "max_ms": round(self.max_ms, 3),
            "n": self.n,
            "total": self.total,
        }


@dataclass(frozen=True)
class LatestHops:
    """The newest value of each hop [ns], None where not measured yet (for recording rows)."""

    arrival_to_command_ns: int | None
    command_to_state_ns: int | None


class LatencyTelemetry:
    """Bounded per-hop latency windows, fed by the loop thread, read by any thread."""

    def __init__(self, window: int = DEFAULT_WINDOW, wire_clock: WireClock | None = None) -> None:
        """Args:
        window: samples kept per hop (>= 1).
        wire_clock: monotonic -> realtime conversion for ``last_sample`` (default: sampled now).

        Raises:
            ValueError: ``window`` < 1.
        """
        if isinstance(window, bool) or not isinstance(window, int) or window < 1:
            raise ValueError(f"window must be an int >= 1, got {window!r}")
        self._rings = {hop: SampleRing(window) for hop in HOPS}
        self._latest: dict[str, int | None] = {hop: None for hop in HOPS}
        self._lock = threading.Lock()  # readers copy under it; the loop holds it for a few stores
        self._wire = wire_clock or WireClock()
        self._last_receive_ns: int | None = None
        self._last_sample: dict[str, int] | None = None
        self._pending: collections.deque[tuple[int, int]] = collections.deque(maxlen=MAX_PENDING_COMMANDS)
        self._acked_through = 0

    # -- the loop thread -----------------------------------------------------------------------

    def on_tick(self, tick: TickRecord) -> None:
        """The tick observer: the command just sent, the sample behind it (when it drove the command), the backend's ack."""
        command_ns = tick.command_ns
        if command_ns is None:  # send_command failed: no command, no hop
            return
        ack = tick.ack
        command_seq = None if ack is None else ack.sent_seq
        if tick.tracking:
            u = tick.update
            self.on_command(tick.tick_ns, command_ns, u.sample_ns, u.sample_seq, u.sample_sent_ns, command_seq)
        else:
            self.on_command(tick.tick_ns, command_ns, None, command_seq=command_seq)
        if ack is not None:
            self.on_ack(ack.acked_seq, ack.acked_ns)

    def on_command(
        self,
        tick_ns: int,
        command_ns: int,
        sample_receive_ns: int | None,
        sample_seq: int | None = None,
        sample_sent_ns: int | None = None,
        command_seq: int | None = None,
    ) -> None:
        """A tick handed a command to the backend.

        Args:
            tick_ns: the tick's start (monotonic).
            command_ns: when ``send_command`` returned (monotonic).
            sample_receive_ns: receive time of the operator sample behind the targets (None: no sample).
            sample_seq, sample_sent_ns: that sample's ``seq`` and sender clock ``sent_ns`` (v1; None otherwise).
            command_seq: the backend's sequence number of this command (acknowledging backends only).
        """
        with self._lock:
            if sample_receive_ns is not None and sample_receive_ns != self._last_receive_ns:
                # the first tick that used this sample: its hops
                self._last_receive_ns = sample_receive_ns
                self._add("link_to_tick", tick_ns - sample_receive_ns)
                self._add("tick_to_command", command_ns - tick_ns)
                self._add("arrival_to_command", command_ns - sample_receive_ns)
                self._last_sample = {
                    "seq": -1 if sample_seq is None else int(sample_seq),
                    "sent_ns": -1 if sample_sent_ns is None else int(sample_sent_ns),
                    "received_ns": self._wire.to_wire(sample_receive_ns),
                    "used_ns": self._wire.to_wire(tick_ns),
                    "commanded_ns": self._wire.to_wire(command_ns),
                }
            if command_seq is not None and command_seq > self._acked_through:
                self._pending.append((command_seq, command_ns))

    def on_ack(self, ack_seq: int, ack_ns: int) -> None:
        """The backend's highest acknowledged command is ``ack_seq``, received at ``ack_ns`` (monotonic).

        Every pending command up to ``ack_seq`` sent before ``ack_ns`` gets its
        ``command_to_state`` hop. Called by the loop with what the backend
        reports each tick: when the acknowledgement rose more than once
        between two ticks, the earlier commands are credited with the later
        receive time (an overestimate by less than the state period).
        """
        with self._lock:
            if ack_seq <= self._acked_through:
                return
            while self._pending and self._pending[0][0] <= ack_seq:
                seq, sent_ns = self._pending.popleft()
                if ack_ns >= sent_ns:
                    self._add("command_to_state", ack_ns - sent_ns)
            self._acked_through = ack_seq

    def _add(self, hop: str, value_ns: int) -> None:
        self._rings[hop].add(value_ns)
        self._latest[hop] = value_ns

    # -- readers ---------------------------------------------------------------------------------

    def summary(self, hop: str) -> HopSummary | None:
        """``hop`` over the window, None before its first sample.

        Raises:
            KeyError: not one of :data:`HOPS`.
        """
        with self._lock:
            ring = self._rings[hop]
            values, total = ring.values(), ring.count
        if values.size == 0:
            return None
        median, p99, top = percentiles(values, (50.0, 99.0, 100.0))
        return HopSummary(median / 1e6, p99 / 1e6, top / 1e6, int(values.size), total)

    def latest(self) -> LatestHops:
        """The newest value of the hops a recording row carries."""
        with self._lock:
            return LatestHops(self._latest["arrival_to_command"], self._latest["command_to_state"])

    def status_fields(self) -> dict[str, object]:
        """``latency`` (per hop: median, p99, max [ms] over the window) and ``last_sample`` for the status message."""
        hops = {hop: s.as_dict() for hop in HOPS if (s := self.summary(hop)) is not None}
        with self._lock:
            last = None if self._last_sample is None else dict(self._last_sample)
        return {"latency": hops, "last_sample": last}
