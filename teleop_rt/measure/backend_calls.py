"""The Zenoh backend's loop-side calls per tick, beside the implementation they replaced (part of ``measure zenoh``).

The control loop calls :meth:`~drivers.backend.ZenohBackend.health`,
``send_command`` and ``command_ack`` every tick. This measures each, in
that order, against the sim driver in its own process, two ways:

- back to back (warm caches: what a microbenchmark shows);
- paced: ``time.sleep(1 / 120)`` before each tick's three calls, as the
  loop sleeps between ticks (cold caches: on the 2-core VM everything runs
  several times slower, and that is what a tick pays).

The baseline is :class:`ReferenceBackend`: the same backend with the
pre-issue-13 ``health``/``send_command``/``command_ack``, command encoding
(rosbags per group) and outbox (a condition-variable slot), kept here only
as the yardstick. Both are connected to the same driver and measured in
the same run, interleaved tick by tick (the ordering alternates, so neither
always follows the other).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from drivers.backend import ZenohBackend, ZenohBackendConfig
from drivers.command_publisher import CommandPublisher
from drivers.protocol import Attachment, encode_command
from kinematics.description import RobotDescription
from kinematics.robot_interface import BackendError, CommandAck, ComponentHealth, JointCommand

CALLS = ("health", "send_command", "command_ack")
TICK = "health + send_command + command_ack"  # the three together: where the cold-cache cost of a tick's first call lands differs
MODES = ("back-to-back", "paced")
PACED_SLEEP_S = 1 / 120


@dataclass(frozen=True)
class _RefOutgoing:  # the old OutgoingCommand: a frozen dataclass
    seq: int
    position: np.ndarray
    velocity: np.ndarray
    effective_wire_ns: int | None
    handed_ns: int = 0


class _RefOutbox(CommandPublisher):
    """The old single slot: a condition variable, the tick sets it and notifies."""

    def __init__(self, put: Any) -> None:
        super().__init__(put, name="zenoh-commands-ref")
        self._cond = threading.Condition()
        self._pending: Any = None

    def offer(self, command: Any) -> None:
        with self._cond:
            self._pending = command
            self._cond.notify()

    def publish_now(self, command: Any) -> None:
        with self._cond:
            self._pending = None
        self._put(command)

    def stop(self, timeout_s: float = 1.0) -> None:
        thread = self._thread
        if thread is None:
            return
        with self._cond:
            self._stop = True
            self._cond.notify()
        thread.join(timeout_s)
        self._thread = None

    def _run(self) -> None:
        while True:
            with self._cond:
                while self._pending is None and not self._stop:
                    self._cond.wait()
                command, self._pending = self._pending, None
                stopping = self._stop
            if command is not None:
                try:
                    self._put(command)
                except Exception:  # a closed session at the end of the run
                    self.put_errors += 1
            if stopping:
                return


class ReferenceBackend(ZenohBackend):
    """:class:`ZenohBackend` with the loop-side calls as they were before issue 13 (the benchmark's baseline)."""

    def connect(self) -> None:
        super().connect()
        if self._outbox is not None:
            self._outbox.stop()
        self._ref_outbox = _RefOutbox(self._put_command)
        self._ref_outbox.start()
        self._outbox = self._ref_outbox  # disconnect's brake and stop go through it too

    def send_command(self, command: JointCommand) -> JointCommand:
        if not self._connected:
            raise BackendError("send_command: zenoh backend is not connected")
        d = self.description
        try:
            q = np.asarray(command.position, dtype=np.float64)
            v = np.asarray(command.velocity, dtype=np.float64)
        except (TypeError, ValueError, AttributeError) as exc:
            raise BackendError(f"malformed command: {exc}") from None
        if q.shape != (d.n_joints,) or v.shape != (d.n_joints,) or not (np.all(np.isfinite(q)) and np.all(np.isfinite(v))):
            raise BackendError(f"malformed command: expected {d.n_joints} finite positions and velocities")
        q = np.clip(q, d.lower, d.upper)
        v = np.clip(v, -d.velocity, d.velocity)
        q.setflags(write=False)
        v.setflags(write=False)
        self._seq += 1
        effective = command.effective_ns
        outgoing = _RefOutgoing(self._seq, q, v, None if effective is None else self.clock.to_wire(int(effective)), time.monotonic_ns())
        if self._outbox is not None and self.config.threaded_commands:
            self._ref_outbox.offer(outgoing)
        else:
            self._put_command(outgoing)
        self._counts["commands"] += 1
        return JointCommand(stamp_ns=int(command.stamp_ns), position=q, velocity=v, effective_ns=effective)

    def _put_command(self, command: Any) -> None:
        attachment = Attachment(command.seq, time.time_ns(), effective_time_ns=command.effective_wire_ns).encode()
        for group, idx in self._groups.items():
            payload = encode_command(group, command.position[idx], command.velocity[idx] if self._feedforward[group] else None)
            self._publishers[group].put(payload, attachment=attachment)

    def command_ack(self) -> CommandAck:
        acked = self._acked
        return CommandAck(self._seq, acked[0], acked[1], acked[2])

    def health(self) -> list[ComponentHealth]:
        return reference_health(self)


def reference_health(b: ZenohBackend) -> list[ComponentHealth]:
    """``health()`` as it was before issue 13 (every list, mask and message rebuilt on every call)."""
    now = time.monotonic_ns()
    return reference_health_components(
        b.description.joint_names,
        b._groups,
        b._alive,
        b.config.driver_groups or {},
        b._connected,
        b._states.heard_ns(),
        now,
        b.config.state_timeout_s,
        lambda: b.counters["states"],
    )


def reference_health_components(
    joint_names: tuple[str, ...],
    groups: Mapping[str, np.ndarray],
    alive_by_driver: Mapping[str, bool],
    served: Mapping[str, tuple[str, ...]],
    connected: bool,
    heard: np.ndarray,
    now: int,
    state_timeout_s: float,
    states_count: Callable[[], int],
) -> list[ComponentHealth]:
    """The pre-#13 computation from its inputs (also the oracle of tests/test_backend_health.py)."""
    never = heard == 0
    stale = (now - heard) > int(state_timeout_s * 1e9)
    out = []
    for name, alive in alive_by_driver.items():
        idx = [i for g in served.get(name, ()) if g in groups for i in groups[g]]
        if alive and idx and bool(np.all(stale[idx] & ~never[idx])):
            out.append(
                ComponentHealth(
                    f"driver.{name}", False, f"frozen: liveliness token present but no joint state within {state_timeout_s * 1e3:.0f} ms"
                )
            )
        else:
            out.append(
                ComponentHealth(
                    f"driver.{name}", alive, "liveliness token present" if alive else "driver not present (no liveliness token)"
                )
            )
    if not connected:
        out.append(ComponentHealth("zenoh.joint_states", False, "not connected"))
    elif np.any(never | stale):
        names = [joint_names[i] for i in np.flatnonzero(never | stale)]
        shown = ", ".join(names[:4]) + (f" (+{len(names) - 4})" if len(names) > 4 else "")
        out.append(ComponentHealth("zenoh.joint_states", False, f"no joint state within {state_timeout_s * 1e3:.0f} ms for {shown}"))
    else:
        out.append(ComponentHealth("zenoh.joint_states", True, f"{states_count()} states"))
    return out


@dataclass
class BackendCallsResult:
    """Wall time of every call [us]: ``samples[(implementation, call, mode)]``, implementation ``new`` or ``old``."""

    samples: dict[tuple[str, str, str], np.ndarray] = field(default_factory=dict)
    ticks: dict[str, int] = field(default_factory=dict)  # mode -> ticks per implementation


def _tick_calls(b: ZenohBackend, hold: np.ndarray, zeros: np.ndarray, out: dict[str, list[int]]) -> None:
    clock = time.perf_counter_ns
    t0 = clock()
    b.health()
    t1 = clock()
    now = time.monotonic_ns()
    b.send_command(JointCommand(now, hold, zeros, now + 8_333_333))
    t2 = clock()
    b.command_ack()
    t3 = clock()
    out["health"].append(t1 - t0)
    out["send_command"].append(t2 - t1)
    out["command_ack"].append(t3 - t2)
    out[TICK].append(t3 - t0)


def measure_backend_calls(
    description: RobotDescription, connect: tuple[str, ...], back_to_back: int = 2000, paced: int = 500
) -> BackendCallsResult:
    """Both implementations against the driver at ``connect`` (which must be serving ``description``), interleaved.

    Raises:
        RuntimeError: a backend hears no state from the driver.
    """
    cfg = ZenohBackendConfig(connect=connect, velocity_feedforward=True, images=False, driver_groups={"sim": tuple(description.groups)})
    impls = {"new": ZenohBackend(description, cfg), "old": ReferenceBackend(description, cfg)}
    result = BackendCallsResult(ticks={"back-to-back": back_to_back, "paced": paced})
    try:
        for b in impls.values():
            b.connect()
        deadline = time.monotonic() + 30.0
        while not all(b.read_state() is not None and all(h.alive for h in b.health()) for b in impls.values()):
            if time.monotonic() > deadline:
                raise RuntimeError(f"the backends never heard the driver: {[b.health() for b in impls.values()]}")
            time.sleep(0.01)
        state = impls["new"].read_state()
        if state is None:
            raise RuntimeError("no joint state")
        hold = np.array(state.position)
        zeros = np.zeros_like(hold)
        for mode, ticks in (("back-to-back", back_to_back), ("paced", paced)):
            raw: dict[str, dict[str, list[int]]] = {k: {c: [] for c in (*CALLS, TICK)} for k in impls}
            order = list(impls)
            for i in range(2 * ticks):
                name = order[(i + i // 2) % 2]  # new, old, old, new, new, old, ...
                if mode == "paced":
                    time.sleep(PACED_SLEEP_S)
                _tick_calls(impls[name], hold, zeros, raw[name])
            for name, calls in raw.items():
                for call, values in calls.items():
                    result.samples[(name, call, mode)] = np.asarray(values[len(values) // 20 :], dtype=np.float64) / 1e3  # 5 % warm-up
    finally:
        for b in impls.values():
            b.disconnect()
    return result


def figure_name(call: str, mode: str, old: bool = False) -> str:
    """The report's name of one call's figure (``old``: the baseline's)."""
    return f"backend {call} per tick, {mode}" + (" (pre-#13 implementation, same run)" if old else "")


def add_backend_call_figures(report: Any, result: BackendCallsResult, samples: dict[str, Any]) -> None:
    """Put every call's figure (new), its baseline (old) and their median and p99 ratios into a StageReport."""
    from teleop_rt.measure.report import Figure

    for mode in MODES:
        for call in (*CALLS, TICK):
            new, old = result.samples.get(("new", call, mode)), result.samples.get(("old", call, mode))
            if new is None or old is None or not new.size or not old.size:
                continue
            name, base = figure_name(call, mode), figure_name(call, mode, old=True)
            report.figures[name], report.baselines[base] = Figure.of(new, "us"), Figure.of(old, "us")
            samples[name], samples[base] = new, old
            report.add_ratio(name, base, "median")
            report.ratios[f"{name}/{base} (p99)"] = report.figures[name].p99 / report.baselines[base].p99
    ticks = ", ".join(f"{n} {mode}" for mode, n in result.ticks.items())
    report.notes.append(
        f"backend calls per tick: {ticks} ticks per implementation, interleaved, against the same driver process; "
        f"paced = time.sleep({PACED_SLEEP_S:.4f}) before each tick's health, send_command, command_ack (the loop's cold caches)"
    )
