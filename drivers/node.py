"""The driver-node framework every teleop-rt driver runs on.

A :class:`DriverNode` owns one Zenoh session's driver side:

- a liveliness token ``<ns>/drivers/<name>`` for as long as it runs (its
  loss, including a killed process, is the runtime's fault signal);
- for a :class:`JointDevice`: a subscriber per joint group on
  ``<ns>/<group>_controller/commands``, the joint states on
  ``<ns>/joint_states`` at the driver's rate and right after every applied
  command (the first new reading after it, published from the command's
  callback when the device has one at once: one hop each way), one
  message per new device reading (stamps strictly increase, nothing
  repeats), and a watchdog per group: no fresh command within
  ``watchdog_s`` (default 50 ms) -> the device holds that group and brakes
  within its limits, until the next valid command; with
  ``watchdog="hold-last"`` a plain ros2_control command (no attachment) is
  latched for ``hold_last_s`` instead;
- commands only from a put on the exact key (a wildcard put is rejected),
  in the layout the message states (``protocol.decode_command``);
- limits: a command outside the position limits (beyond ``tolerance``) is
  rejected (``out_of_limits="reject"``, the default) or clipped
  (``"clamp"``); a malformed one (does not decode, wrong size, non-finite)
  is always rejected. Rejected commands are counted and never executed;
- a queryable ``<ns>/drivers/<name>/status`` answering JSON counters;
- a queryable ``<ns>/drivers/<name>/clock`` answering NTP-style clock
  exchanges (:mod:`drivers.clock_sync`: 8-byte request, 24-byte reply) on
  the node's wire clock, so a runtime can measure its offset;
- periodic tasks (:meth:`every`) and extra subscriptions for non-joint
  drivers (camera, eye display);
- clean shutdown: :func:`run_until_signal` stops on SIGINT/SIGTERM; stop
  holds every group, undeclares the token and closes the session.

It holds no control logic beyond that safety layer.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import zenoh
from numpy.typing import NDArray

from drivers.clock_sync import serve_clock_query, wire_clock_status
from drivers.protocol import Attachment, Keys, ProtocolError, sample_attachment
from drivers.realtime import process_realtime
from drivers.signals import stop_on_signals
from drivers.wire_states import CommandDecoder, JointStateEncoder
from kinematics.command_follower import clip_float
from kinematics.support.clock import WireClock

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]


class CommandRejected(Exception):
    """Raised by a handler: the message is counted as rejected and not executed."""

    def __init__(self, kind: str, reason: str) -> None:
        super().__init__(reason)
        self.kind = kind  # "malformed" or "limits"
        self.reason = reason


@dataclass(frozen=True)
class DeviceState:
    """What a joint device measured: positions/velocities in ``JointDevice.joint_names`` order."""

    stamp_ns: int  # monotonic
    position: FloatArray
    velocity: FloatArray


class JointDevice(Protocol):
    """The hardware (or simulation) side of a joint driver.

    ``command``/``hold`` are called from Zenoh callback threads and the node's
    thread, serialised by the node's lock; they must return quickly.
    """

    joint_names: tuple[str, ...]  # order of its joint state
    groups: Mapping[str, tuple[str, ...]]  # command group -> joints, in command order
    lower: FloatArray  # [rad], joint_names order
    upper: FloatArray
    velocity_limit: FloatArray  # [rad/s]

    def start(self) -> None: ...

    def stop(self) -> None: ...

    def read(self) -> DeviceState | None: ...

    def command(self, group: str, position: FloatArray, velocity: FloatArray, effective_ns: int | None = None) -> None:
        """Command ``group`` (clipped to its limits). ``effective_ns``: this process's monotonic time at which the
        joints should be there (from the command's attachment), None: on arrival; the device follows commands in
        time and within its velocity and acceleration limits (kinematics.command_follower)."""
        ...

    def hold(self, groups: Sequence[str]) -> None:
        """Brake ``groups`` within their limits and hold the measured position."""

    def health(self) -> tuple[bool, str]: ...


WATCHDOG_MODES = ("brake", "hold-last")


@dataclass(frozen=True)
class NodeConfig:
    """Settings shared by every driver."""

    name: str
    namespace: str = "robot"
    rate_hz: float = 250.0  # joint states published at least this often
    watchdog_s: float = 0.050  # no fresh command for this long -> hold and brake
    out_of_limits: str = "reject"  # or "clamp"
    tolerance: float = 1e-6  # [rad] a command this far outside the limits still passes (clipped)
    state_on_command: bool = True  # publish the state right after applying a command (once per command seq)
    # What a command without the teleop-rt attachment (a plain ros2_control publisher, a bridge) gets:
    # "brake" -- the same watchdog_s brake as the runtime's; "hold-last" -- latched like a stock
    # forward_command_controller, braking only after hold_last_s without one. The runtime's own
    # commands (with the attachment) always get the watchdog_s brake.
    watchdog: str = "brake"
    hold_last_s: float = 1.0

    def __post_init__(self) -> None:
        if self.out_of_limits not in ("reject", "clamp"):
            raise ValueError(f"out_of_limits must be 'reject' or 'clamp', got {self.out_of_limits!r}")
        if self.watchdog not in WATCHDOG_MODES:
            raise ValueError(f"watchdog must be one of {', '.join(WATCHDOG_MODES)}, got {self.watchdog!r}")
        if not (self.rate_hz > 0 and self.watchdog_s > 0 and self.hold_last_s > 0 and self.tolerance >= 0):
            raise ValueError("rate_hz, watchdog_s and hold_last_s must be > 0, tolerance >= 0")
        if not self.name or any(c in self.name for c in "/*$?#@ "):
            raise ValueError(f"driver name must be one key chunk, got {self.name!r}")


@dataclass
class NodeCounters:
    received: int = 0
    applied: int = 0
    clamped: int = 0
    rejected_malformed: int = 0
    rejected_limits: int = 0
    watchdog_trips: int = 0
    rejected_key: int = 0  # a put on a wildcard key that matched a command key: never executed
    states_published: int = 0
    last_reject: str = ""
    extra: dict[str, int] = field(default_factory=dict)


class DriverNode:
    """Command in, state out, watchdog, limits, liveliness, status, shutdown."""

    def __init__(self, session: zenoh.Session, config: NodeConfig, device: JointDevice | None = None, own_session: bool = True) -> None:
        """Args:
        session: an open session (closed by :meth:`stop` when ``own_session``).
        config: name, namespace, rates, limits policy.
        device: the joints this driver serves (None for camera/eye drivers).
        """
        self.session = session
        self.config = config
        self.keys = Keys(config.namespace)
        self.device = device
        self.own_session = own_session
        self.counters = NodeCounters()
        self.clock = WireClock()
        self._lock = threading.Lock()  # device calls, counters, watchdog bookkeeping
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._entities: list[Any] = []
        self._token: Any = None
        self._state_pub: Any = None
        self._state_seq = 0
        self._ack = 0
        self._last_state_ns = 0
        self._last_stamp_ns: int | None = None  # device stamp of the last published state: states only for new readings
        self._pub_lock = threading.Lock()  # one state at a time, read to put: stamps leave in order
        self._ack_pending = threading.Event()  # a command applied since the last published reading
        self._deadline_ns: dict[str, int] = {}  # group -> monotonic time its watchdog trips
        self._held: set[str] = set()
        self._periodic: list[tuple[float, Callable[[], None], str]] = []
        self._health: Callable[[], tuple[bool, str]] | None = None
        self._status_fields: list[Callable[[], Mapping[str, Any]]] = []
        self._on_start: list[Callable[[], None]] = []
        self._on_stop: list[Callable[[], None]] = []
        self._started = False
        if device is not None:
            self._names = device.joint_names
            self._state_encoder = JointStateEncoder(device.joint_names)  # the serializer's bytes, ~10x faster
            self._group_idx = {
                g: np.array([device.joint_names.index(j) for j in joints], dtype=np.intp) for g, joints in device.groups.items()
            }
            self._held = set(device.groups)  # nothing commanded yet: holding

    # --- building ---------------------------------------------------------------------------

    def subscribe(self, key: str, handler: Callable[[bytes, Attachment | None], None], direct: bool = False) -> None:
        """Call ``handler(payload, attachment)`` for every sample on ``key``.

        A handler raising :class:`CommandRejected` counts a rejection; any other exception is
        counted as malformed and logged. ``direct``: call it on the Zenoh thread that received the
        sample (``zenoh.handlers.Callback(indirect=False)``), not on a Python thread of this
        subscriber's own (zenoh-python's default): no thread hand-over per sample, and samples of
        one connection are handled one after the other in arrival order. Only for short handlers:
        while one runs, that connection's next samples wait.
        """

        exact = not any(c in key for c in "*$?#")

        def on_sample(sample: zenoh.Sample) -> None:
            if exact and str(sample.key_expr) != key:
                # A put on a wildcard (robot/**) reaches every subscriber it intersects: one put must not move every group.
                with self._lock:
                    self.counters.rejected_key += 1
                self._count_reject("malformed", f"{key}: put on {sample.key_expr}, not on the exact key")
                return
            try:
                handler(sample.payload.to_bytes(), sample_attachment(sample, command=True))
            except CommandRejected as rej:
                self._count_reject(rej.kind, f"{key}: {rej.reason}")
            except Exception as exc:  # never let a callback die silently
                self._count_reject("malformed", f"{key}: {type(exc).__name__}: {exc}")
                log.exception("handler for %s failed", key)

        self._entities.append(self.session.declare_subscriber(key, zenoh.handlers.Callback(on_sample, indirect=not direct)))

    def publisher(self, key: str, express: bool = True, priority: zenoh.Priority = zenoh.Priority.DATA) -> zenoh.Publisher:
        """Declare a publisher (undeclared by :meth:`stop`)."""
        pub = self.session.declare_publisher(key, express=express, priority=priority, congestion_control=zenoh.CongestionControl.DROP)
        self._entities.append(pub)
        return pub

    def every(self, period_s: float, fn: Callable[[], None], name: str = "task") -> None:
        """Run ``fn`` every ``period_s`` on its own thread from :meth:`start` to :meth:`stop` (exceptions are logged)."""
        self._periodic.append((period_s, fn, name))

    def set_health(self, fn: Callable[[], tuple[bool, str]]) -> None:
        """``fn() -> (ok, detail)`` reported as ``device_ok``/``device`` in the status (drivers without a JointDevice)."""
        self._health = fn

    def add_status(self, fn: Callable[[], Mapping[str, Any]]) -> None:
        """``fn()`` returns more JSON fields for the status (e.g. a camera's timings); a failing one is logged and left out."""
        self._status_fields.append(fn)

    def on_start(self, fn: Callable[[], None]) -> None:
        """Call ``fn`` in :meth:`start` after the periodic threads started, before the liveliness token (e.g. a capture thread)."""
        self._on_start.append(fn)

    def on_stop(self, fn: Callable[[], None]) -> None:
        """Call ``fn`` in :meth:`stop` after the periodic threads ended, before undeclaring (e.g. to stop a capture thread)."""
        self._on_stop.append(fn)

    def count(self, what: str, n: int = 1) -> None:
        """A driver-specific counter in the status."""
        with self._lock:
            self.counters.extra[what] = self.counters.extra.get(what, 0) + n

    # --- life cycle -------------------------------------------------------------------------

    def start(self) -> DriverNode:
        if self._started:
            return self
        cfg = self.config
        if self.device is not None:
            self.device.start()
            self._state_pub = self.publisher(self.keys.joint_states)
            for group in self.device.groups:
                # Direct: a tick's five group messages arrive together; on five subscriber threads they
                # contended for the interpreter lock and the node's lock, and the acknowledging state
                # waited for them (command callback -> ack on the wire 1030 -> 470 us median, measure zenoh).
                self.subscribe(self.keys.commands(group), self._command_handler(group), direct=True)
            self.every(1.0 / cfg.rate_hz, self._joint_tick, "joints")
            ack = threading.Thread(target=self._run_ack, name=f"{cfg.name}-ack", daemon=True)
            self._threads.append(ack)
            ack.start()
        self._entities.append(self.session.declare_queryable(self.keys.status(cfg.name), self._on_status_query))
        self._entities.append(self.session.declare_queryable(self.keys.clock(cfg.name), self._on_clock_query))
        for period, fn, name in self._periodic:
            t = threading.Thread(target=self._run_periodic, args=(period, fn), name=f"{cfg.name}-{name}", daemon=True)
            self._threads.append(t)
            t.start()
        for fn in self._on_start:
            fn()
        # The token last: when the runtime sees the driver, it is ready.
        self._token = self.session.liveliness().declare_token(self.keys.liveliness(cfg.name))
        self._started = True
        log.info("driver %s up on %s", cfg.name, self.keys.liveliness(cfg.name))
        return self

    def stop(self) -> None:
        """Hold every group, stop the threads, undeclare everything, close the session (if owned); idempotent."""
        if self._stop.is_set():
            return
        self._stop.set()
        for t in self._threads:
            t.join(2.0)
        for fn in self._on_stop:
            try:
                fn()
            except Exception:
                log.exception("on-stop hook failed")
        if self.device is not None and self._started:
            with self._lock:
                try:
                    self.device.hold(list(self.device.groups))
                except Exception:
                    log.exception("hold on stop failed")
        try:
            if self._token is not None:
                self._token.undeclare()
            for e in reversed(self._entities):
                e.undeclare()
        except Exception:
            log.exception("undeclare failed")
        if self.device is not None and self._started:
            self.device.stop()
        if self.own_session and not self.session.is_closed():
            self.session.close()

    def __enter__(self) -> DriverNode:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --- status -----------------------------------------------------------------------------

    def status(self) -> dict[str, Any]:
        with self._lock:
            c = self.counters
            out: dict[str, Any] = {
                "name": self.config.name,
                "received": c.received,
                "applied": c.applied,
                "clamped": c.clamped,
                "rejected": c.rejected_malformed + c.rejected_limits,
                "rejected_malformed": c.rejected_malformed,
                "rejected_limits": c.rejected_limits,
                "watchdog_trips": c.watchdog_trips,
                "watchdog": self.config.watchdog,
                "rejected_key": c.rejected_key,
                "states_published": c.states_published,
                "held_groups": sorted(self._held),
                "last_reject": c.last_reject,
                "realtime": process_realtime(),  # the process's scheduling (drivers.realtime; None: not applied)
                "wire_clock": wire_clock_status(self.clock.offset_ns),  # a same-machine clock check's truth (clock_sync)
                **c.extra,
            }
        health = self.device.health if self.device is not None else self._health
        if health is not None:
            ok, detail = health()
            out["device_ok"], out["device"] = ok, detail
        for fields in self._status_fields:
            try:
                out.update(fields())
            except Exception:
                log.exception("status fields failed")
        return out

    def _on_status_query(self, query: zenoh.Query) -> None:
        # On this driver's own key (not the query's, which may be robot/drivers/*/status): the reply says who answered.
        query.reply(self.keys.status(self.config.name), json.dumps(self.status()))

    def _on_clock_query(self, query: zenoh.Query) -> None:
        # t2/t3 on the clock this node stamps with (WireClock), so the offset is the one its stamps carry.
        if not serve_clock_query(query, self.keys.clock(self.config.name), lambda: self.clock.to_wire(time.monotonic_ns())):
            self.count("clock_rejected")

    # --- joints -----------------------------------------------------------------------------

    def _count_reject(self, kind: str, reason: str) -> None:
        with self._lock:
            if kind == "limits":
                self.counters.rejected_limits += 1
            else:
                self.counters.rejected_malformed += 1
            self.counters.last_reject = reason[:300]
        log.warning("rejected command: %s", reason)

    def _joint_device(self) -> JointDevice:
        """The device behind the joint parts (subscribers, watchdog, state); a node built without one has none."""
        if self.device is None:
            raise RuntimeError(f"driver {self.config.name!r} has no joint device: it serves no joints")
        return self.device

    def _command_handler(self, group: str) -> Callable[[bytes, Attachment | None], None]:
        device = self._joint_device()
        idx = self._group_idx[group]
        lo, hi, vmax = device.lower[idx], device.upper[idx], device.velocity_limit[idx]
        n = idx.size
        decoder = CommandDecoder(group, n)  # decode_command's results, the runtime's layouts read straight from the values
        tol = self.config.tolerance
        clamp = self.config.out_of_limits == "clamp"
        brake_ns = int(self.config.watchdog_s * 1e9)
        foreign_ns = int(self.config.hold_last_s * 1e9) if self.config.watchdog == "hold-last" else brake_ns

        # The checks on Python floats: a group has a handful of joints, and each numpy call costs more than its
        # loop (~12 of them a group, five groups a tick, on the command -> acknowledging state path). The same
        # doubles as numpy's (lo - tol etc. computed by numpy once; clips as np.clip's).
        names = device.groups[group]
        lo_l, hi_l, vmax_l = lo.tolist(), hi.tolist(), vmax.tolist()
        nvmax_l = (-vmax).tolist()
        lo_tol, hi_tol, vmax_tol = (lo - tol).tolist(), (hi + tol).tolist(), (vmax + tol).tolist()
        zeros = [0.0] * n
        joints = range(n)

        def handle(payload: bytes, attachment: Attachment | None) -> None:
            with self._lock:
                self.counters.received += 1
            try:
                q_in, v_or_none = decoder.decode_values(payload)
            except ProtocolError as exc:
                raise CommandRejected("malformed", str(exc)) from None
            v_in = zeros if v_or_none is None else v_or_none
            outside = [i for i in joints if q_in[i] < lo_tol[i] or q_in[i] > hi_tol[i] or abs(v_in[i]) > vmax_tol[i]]
            clamped = bool(outside)
            if clamped and not clamp:
                raise CommandRejected("limits", f"{group}: outside the limits: {[names[i] for i in outside]}")
            q = np.array([clip_float(x, a, b) for x, a, b in zip(q_in, lo_l, hi_l)])
            v = np.array([clip_float(x, a, b) for x, a, b in zip(v_in, nvmax_l, vmax_l)])
            effective = (
                None if attachment is None or attachment.effective_time_ns is None else self.clock.from_wire(attachment.effective_time_ns)
            )
            with self._lock:
                device.command(group, q, v, effective)
                # The runtime's commands (attachment) brake after watchdog_s; a plain ros2_control one per `watchdog`.
                self._deadline_ns[group] = time.monotonic_ns() + (brake_ns if attachment is not None else foreign_ns)
                self._held.discard(group)
                self.counters.applied += 1
                self.counters.clamped += int(clamped)
                # One state per command seq: the runtime puts a tick's groups back to back with one seq,
                # so the first group of a tick triggers the state and the rest ride the periodic one.
                publish = attachment is None or attachment.seq > self._ack
                if attachment is not None:
                    self._ack = max(self._ack, attachment.seq)
            if publish and self.config.state_on_command and not self._publish_state():
                # The first new reading after this command carries its ack: most devices have one at once (a bus
                # read, the stand-in's reading on demand) and it left just now; else the ack thread polls for it.
                self._ack_pending.set()

        return handle

    def _joint_tick(self) -> None:
        device = self._joint_device()
        now = time.monotonic_ns()
        with self._lock:
            stale = [g for g in device.groups if g not in self._held and now > self._deadline_ns.get(g, 0)]
            if stale:
                device.hold(stale)
                self._held.update(stale)
                self.counters.watchdog_trips += len(stale)
        if stale:
            log.warning("watchdog: no fresh command on %s: holding", stale)
        if now - self._last_state_ns >= 0.5e9 / self.config.rate_hz:
            self._publish_state()

    def _run_ack(self) -> None:
        """Publish the first new device reading after an applied command (its ack), polling briefly for it."""
        while not self._stop.is_set():
            if not self._ack_pending.wait(0.1):
                continue
            self._ack_pending.clear()
            deadline = time.monotonic_ns() + int(2e9 / self.config.rate_hz)  # the periodic state takes over after that
            while not self._publish_state() and time.monotonic_ns() < deadline and not self._stop.is_set():
                time.sleep(0.0002)

    def _publish_state(self) -> bool:
        """Publish the device's reading if it is a new one (stamp later than the last published); True if sent."""
        with self._pub_lock:
            return self._publish_state_locked()

    def _publish_state_locked(self) -> bool:
        device = self._joint_device()
        if self._state_pub is None:
            raise RuntimeError(f"driver {self.config.name!r}: joint states before start()")
        with self._lock:
            state = device.read()
            if state is None or (self._last_stamp_ns is not None and state.stamp_ns <= self._last_stamp_ns):
                return False  # the same reading again: never repeat a message, stamps strictly increase
            self._last_stamp_ns = state.stamp_ns
            self._state_seq += 1
            seq, ack = self._state_seq, self._ack
            self._last_state_ns = time.monotonic_ns()
            self.counters.states_published += 1
        stamp = self.clock.to_wire(state.stamp_ns)
        payload = self._state_encoder.encode(stamp, state.position, state.velocity)
        self._state_pub.put(payload, attachment=Attachment(seq, time.time_ns(), ack).encode())
        return True

    def _run_periodic(self, period_s: float, fn: Callable[[], None]) -> None:
        period_ns = int(period_s * 1e9)
        next_ns = time.monotonic_ns()
        while not self._stop.is_set():
            try:
                fn()
            except Exception:
                log.exception("periodic task %s failed", getattr(fn, "__name__", fn))
            next_ns += period_ns
            now = time.monotonic_ns()
            if next_ns < now:
                next_ns = now + period_ns  # late: skip, never run back to back
            if self._stop.wait((next_ns - now) * 1e-9):
                break


def run_until_signal(node: DriverNode, duration_s: float | None = None, ready: Callable[[], None] | None = None) -> None:
    """Start ``node``, serve until SIGINT/SIGTERM (or ``duration_s``), then stop it cleanly."""
    stop = threading.Event()
    restore = stop_on_signals(stop)
    try:
        node.start()
        if ready is not None:
            ready()
        stop.wait(duration_s)
    finally:
        node.stop()
        restore()
