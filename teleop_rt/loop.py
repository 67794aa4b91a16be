"""The 120 Hz control loop: newest targets -> IK -> smoothing -> backend, every tick.

A small function of interfaces (a :class:`~teleop_rt.sources.TargetSource`,
a :class:`~kinematics.robot_interface.RobotBackend`), in the spirit of
LeRobot's ``teleop_loop``. The tick never waits on a socket, a render or a
lock held by slow work: sources and backends hand over their newest data by
reference. One :class:`~teleop_rt.timing.LoopTimer` owns the pacing.

The loop is given its parts: the IK, the smoother and its tick observers
(telemetry, a benchmark's probes; :mod:`teleop_rt.observers`). Whoever runs
a loop composes them (:func:`teleop_rt.loop_factory.build_loop`, or the
runtime through it).
"""

from __future__ import annotations

import gc
import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from drivers.realtime import apply_realtime, scheduling
from kinematics.description import RobotDescription
from kinematics.ik import WholeBodyIK, hand_pose_of
from kinematics.robot_interface import BackendError, Expression, JointCommand, RobotBackend
from kinematics.smoothing import JointSmoother
from kinematics.support.samples import SampleRings, percentile
from teleop_rt.observers import TickObserver, TickRecord
from teleop_rt.process_realtime import loop_settings
from teleop_rt.sources import TargetSource
from teleop_rt.supervisor import Decision, Mode, SafetySupervisor, SupervisorConfig
from teleop_rt.timing import Clock, LoopTimer, LoopTimerConfig, MonotonicClock, SwitchIntervalClock, set_switch_interval

log = logging.getLogger(__name__)

STAGES = ("retarget", "ik", "smoothing", "backend_io", "tick")
STATUS_WINDOW = 1024  # ticks behind the status's tick_p99_us: the newest ~8.5 s at 120 Hz, like the latency hops
StatusSink = Callable[[dict[str, object]], None]


@dataclass(frozen=True)
class LoopConfig:
    """Settings of the control loop."""

    rate_hz: float = 120.0  # the paper's rate; IK velocity limits and smoothing use 1/rate
    spin_ns: int = 300_000  # see LoopTimerConfig
    status_hz: float = 4.0  # status messages to the headset: a few per second is enough to read
    realtime: bool = False  # SCHED_FIFO + affinity + mlockall where permitted (warns where not)
    realtime_cpus: frozenset[int] | None = None  # CPUs for the loop thread (None: leave as is)
    # Python hands the GIL to a waiting thread only every switch interval (5 ms
    # by default): a loop thread woken while the link parses JSON or the demo
    # composes video would start its tick that late. 0.2 ms bounds that wait;
    # the setting is process-wide, applied when the loop runs. None: leave it.
    gil_switch_interval_s: float | None = 0.0002
    # The switch interval while the loop's thread holds the lock, from its wake-up to the end of its tick (the interval
    # is what a *waiting* thread waits before it forces the holder to drop the lock): another thread that asks for the
    # lock in the loop's last 0.3 ms of spinning or during its tick gets it when the loop sleeps again, instead of
    # forcing the loop out after 0.2 ms and delaying its tick start or stretching the tick. gil_switch_interval_s
    # still bounds how long the waking loop waits for another thread's lock. None: one interval throughout.
    gil_hold_interval_s: float | None = 0.005
    # Collect once and freeze every object alive when the loop starts (gc.freeze; unfrozen when it stops): the
    # collector then scans only what was made since. Without it a collection the tick's allocations trigger walks
    # the start-up's ~66k objects too (1.7 ms for a generation-1 pass measured in the demo's tick, 12 ms for a full one).
    freeze_gc: bool = True
    history: int = 1 << 16  # per-stage timing samples kept (~9 min at 120 Hz)
    supervisor: SupervisorConfig = field(default_factory=SupervisorConfig)


@dataclass
class LoopCounters:
    """What happened since the loop started."""

    ticks: int = 0
    ik_failures: int = 0  # ticks the IK held its last solution
    smoother_rejections: int = 0
    backend_errors: int = 0
    engagements: int = 0
    last_ik_reason: str | None = None
    last_backend_error: str | None = None


class ControlLoop:
    """Runs the tick at a fixed rate with the IK and smoother it is given; owns supervisor and timer."""

    scheduling: dict[str, object] | None = None  # what the loop's thread runs with, set by run() (drivers.realtime)

    def __init__(
        self,
        description: RobotDescription,
        backend: RobotBackend,
        source: TargetSource,
        ik: WholeBodyIK,
        smoother: JointSmoother,
        config: LoopConfig | None = None,
        clock: Clock | None = None,
        status_sink: StatusSink | None = None,
        observers: Sequence[TickObserver] = (),
    ) -> None:
        """Args:
        description: the robot.
        backend: where commands go and state comes from (connected by the caller).
        source: the active target source.
        ik: the whole-body IK of ``description``, stepping one period (``IKConfig.dt == 1 / rate_hz``).
        smoother: the joint smoother of ``description``, stepping one period (``SmootherConfig.dt``).
        config: loop settings.
        clock: time source (default: the monotonic clock; tests pass a synthetic one).
        status_sink: called with a status dict at ``status_hz`` (must not block).
        observers: hear every tick, in this order (telemetry, probes); each adds its status fields.

        Raises:
            ValueError: ``ik`` or ``smoother`` is of another robot (joint names) or steps another period than the loop's.
        """
        self.config = config or LoopConfig()
        dt = 1.0 / self.config.rate_hz
        for name, part in (("ik", ik), ("smoother", smoother)):
            if part.description.joint_names != description.joint_names:
                raise ValueError(f"the {name} is of another robot than the loop's (joint names differ)")
            if not math.isclose(part.config.dt, dt, rel_tol=1e-9):
                raise ValueError(f"the {name} steps {part.config.dt!r} s, the loop {dt!r} s (1 / rate_hz)")
        self.description = description
        self.backend = backend
        self.source = source
        self.clock: Clock = clock or MonotonicClock()
        self.ik = ik
        self.smoother = smoother
        self.observers: tuple[TickObserver, ...] = tuple(observers)
        self._tick_record = TickRecord()  # rewritten every tick, handed to the observers
        self.supervisor = SafetySupervisor(self.config.supervisor)
        self.timer = LoopTimer(LoopTimerConfig(rate_hz=self.config.rate_hz, spin_ns=self.config.spin_ns), self.clock)
        self.times = SampleRings(self.config.history)  # per-stage durations [ns]
        self.counters = LoopCounters()
        self.status_sink = status_sink
        self.last_command: JointCommand | None = None
        self.last_decision: Decision | None = None
        self._last_expression: Expression | None = None
        self._status_every = max(1, round(self.config.rate_hz / self.config.status_hz))
        self._period_ns = int(round(1e9 / self.config.rate_hz))
        self._last_tick_ns: int | None = None  # the smoother steps by the time between ticks, not by their count
        self._started = False

    @property
    def last_expression(self) -> Expression | None:
        """The eye parameters last sent to the backend."""
        return self._last_expression

    # -- start-up -------------------------------------------------------------

    def sync_to_robot(self) -> None:
        """Start IK and smoother where the robot is (clipped into the limits), at rest, braked."""
        d = self.description
        state = self.backend.read_state()
        q = d.rest if state is None else np.clip(state.position, d.lower, d.upper)
        self.ik.reset(q)
        self.smoother.reset(q)
        self.smoother.brake()
        self._last_tick_ns = None
        self._started = True

    # -- the tick ---------------------------------------------------------------

    def tick(self, now_ns: int) -> Decision:
        """One tick's work; returns the supervisor's decision. Never waits."""
        if not self._started:
            self.sync_to_robot()
        clock = self.clock
        t0 = clock.now_ns()
        update = self.source.poll(now_ns)
        t1 = clock.now_ns()
        self.times.add("retarget", t1 - t0)

        health = self.backend.health()
        dead = [h for h in health if not h.alive]
        decision = self.supervisor.update(
            now_ns,
            update.sample_ns,
            update.engage_requested,
            backend_ok=not dead,
            fault_detail=", ".join(f"{h.name}: {h.detail or 'dead'}" for h in dead),
            stale_after_s=update.stale_after_s,
            send_gap_ns=update.send_gap_ns,
        )
        if decision.engaged_now:
            self._engage()
        elif decision.resumed:
            self._resume()

        step_s = (now_ns - self._last_tick_ns) * 1e-9 if self._last_tick_ns is not None else None
        self._last_tick_ns = now_ns
        t2 = clock.now_ns()
        if decision.mode is Mode.ACTIVE and update.targets is not None:
            cpu0 = time.thread_time_ns()  # the IK's CPU time beside its wall time: equal unless the solve waited
            result = self.ik.solve(update.targets)
            self.times.add("ik_cpu", time.thread_time_ns() - cpu0)
            if not result.ok:
                self.counters.ik_failures += 1
                self.counters.last_ik_reason = result.reason
            t3 = clock.now_ns()
            out = self.smoother.update(result.q, dt=step_s)
            expression = Expression(update.targets.left_eye, update.targets.right_eye)
        else:
            t3 = clock.now_ns()
            self.smoother.brake()  # stale, faulted or not engaged: stop within limits and hold
            out = self.smoother.update(dt=step_s)
            expression = None
        if out.rejected:
            self.counters.smoother_rejections += 1
        t4 = clock.now_ns()
        self.times.add("ik", t3 - t2)
        self.times.add("smoothing", t4 - t3)

        # The smoother's output is where the joints should be one period after this tick.
        command = JointCommand(stamp_ns=t4, position=out.position, velocity=out.velocity, effective_ns=now_ns + self._period_ns)
        observers = self.observers
        record = self._tick_record
        record.command_ns = record.ack = None
        try:
            self.last_command = self.backend.send_command(command)
            if observers:
                record.command_ns = clock.now_ns()
                record.ack = self.backend.command_ack()
            if expression is not None and expression != self._last_expression:
                self.backend.set_expression(expression)
                self._last_expression = expression
        except BackendError as exc:
            self.counters.backend_errors += 1
            self.counters.last_backend_error = str(exc)
        if observers:
            record.tick_ns, record.update, record.decision, record.tracking = now_ns, update, decision, expression is not None
            for observer in observers:
                observer.on_tick(record)
        t5 = clock.now_ns()
        self.times.add("backend_io", t5 - t4)
        self.times.add("tick", t5 - t0)

        self.counters.ticks += 1
        self.last_decision = decision
        if self.status_sink is not None and self.counters.ticks % self._status_every == 0:
            self.status_sink(self.status())
        return decision

    def _engage(self) -> None:
        """(Re-)engage: continue from the commanded pose, no jump."""
        self.counters.engagements += 1
        q = self.smoother.position
        self.ik.reset(q)
        self.smoother.release()
        self.source.anchor({side: hand_pose_of(self.ik, side) for side in ("left", "right")})
        log.info("engaged: %s drives the robot", self.source.name)

    def _resume(self) -> None:
        """Resume after a hold the runtime caused: the mapping continues as it was (no re-anchoring, no re-centre)."""
        self.ik.reset(self.smoother.position)
        self.smoother.release()
        log.info("resumed: the hold was the runtime's (%s)", self.supervisor.hold_causes.most_common(1))

    # -- status -------------------------------------------------------------------

    def status(self) -> dict[str, object]:
        """What the headset's status message carries."""
        # cheap reads only: the loop builds this inside a tick, status_hz times a second (no copy of the long rings)
        timer = self.timer
        tick_ns = self.times.newest("tick", STATUS_WINDOW)
        decision = self.last_decision
        status: dict[str, object] = {
            "mode": decision.mode.value if decision else "starting",
            "reason": decision.reason if decision else "",
            "source": self.source.name,
            "rate_hz": round(timer.achieved_rate_hz, 2),
            "ticks": self.counters.ticks,
            "overruns": timer.overruns,
            "tick_p99_us": percentile(tick_ns, 99) / 1e3 if tick_ns.size else None,
            "ik_failures": self.counters.ik_failures,
            "backend_errors": self.counters.backend_errors,
            "holds": self.supervisor.holds,
            "hold_cause": self.supervisor.hold_cause,
            "hold_causes": dict(self.supervisor.hold_causes),
            "auto_resumes": self.supervisor.auto_resumes,
            "faults": [h.name for h in self.backend.health() if not h.alive],
        }
        for observer in self.observers:
            status.update(observer.status_fields())
        return status

    # -- running ------------------------------------------------------------------

    def run(self, duration_s: float | None = None, stop: threading.Event | None = None) -> None:
        """Tick at the configured rate until ``duration_s`` passes or ``stop`` is set; brakes on exit."""
        cfg = self.config
        if cfg.gil_switch_interval_s is not None:
            set_switch_interval(cfg.gil_switch_interval_s)
        if cfg.realtime:
            apply_realtime(loop_settings(cfg.realtime_cpus))
        self.scheduling = scheduling()
        self.sync_to_robot()
        if cfg.freeze_gc:
            gc.collect()
            gc.freeze()
        timer_clock = self.timer.clock
        if cfg.gil_switch_interval_s is not None and cfg.gil_hold_interval_s is not None:
            self.timer.clock = SwitchIntervalClock(timer_clock, cfg.gil_switch_interval_s, cfg.gil_hold_interval_s)
        t_start = self.timer.start()
        end_ns = None if duration_s is None else t_start + int(duration_s * 1e9)
        try:
            while stop is None or not stop.is_set():
                now = self.timer.wait()
                if end_ns is not None and now >= end_ns:
                    break
                self.tick(now)
        finally:
            self.timer.clock = timer_clock
            if cfg.gil_switch_interval_s is not None:
                set_switch_interval(cfg.gil_switch_interval_s)
            if cfg.freeze_gc:
                gc.unfreeze()  # back to the oldest generation: the host process collects them as before
            self._brake_on_exit()

    def _brake_on_exit(self) -> None:
        try:
            self.backend.brake()
        except BackendError as exc:
            log.warning("brake on exit failed: %s", exc)
