"""``teleop-rt measure loop``: pacing and tick cost of the 120 Hz loop in the running runtime, beside a naive loop.

What runs is the real thing: a :class:`~teleop_rt.runtime.Runtime` (the
MuJoCo stand-in in real time, optionally rendering its head camera at 30 fps,
the operator link on a free port with a random token, the teleoperation
source and the control loop), driven for the whole run by the built-in
:class:`~teleop_rt.demo.operator_client.OperatorClient` (v1, 72 Hz) over a
real WebSocket.

Two phases in one invocation, one after the other, each for the full
``duration_s``, on the same thread, with the same runtime, operator and
rendering (two loops must not command one backend at the same time):

1. **ours**: ``ControlLoop.run`` paced by its :class:`~teleop_rt.timing.LoopTimer`
   (absolute deadlines, sleep then spin), exactly what ``Runtime.start``'s
   loop thread runs.
2. **naive**: ``while ...: loop.tick(time.monotonic_ns()); time.sleep(1/120)``
   on the same loop object, so the tick does the same work.

Ours runs first: ``ControlLoop.run`` re-syncs to the robot and brakes the
smoother when it starts, and the built-in operator asks to engage only with
its first samples, so a run after the naive phase would spend its whole time
braked (cheaper ticks, robot not tracking). Running first, ours also carries
the start-up transient (engagement, first solves), which only favours the
baseline. The thread's scheduling (SCHED_FIFO where permitted) and the
process's GIL switch interval, both set by ``ControlLoop.run``, stay in force
for the naive phase: the same conditions.

Definitions (``t_k``: the start of tick ``k`` as handed to the tick, ``T``: the period):

- ``wake_error`` (ours): the timer's tick start minus its absolute deadline.
- ``period_error``: ``|t_k - t_(k-1) - T|``, per tick, for both loops.
- ``*_wake_error_vs_grid``: ``t_k - (t_0 + k T)``, lateness against the ideal
  grid. With absolute deadlines it stays at the wake-up error; the naive
  loop adds its tick time and the OS oversleep every tick, so it grows without bound.
- drift: ``(t_last - t_first) - (n - 1) T`` (the last grid error). For ours
  the figure ``drift`` leaves out the whole periods the timer skipped after a
  tick longer than a period (each is an overrun, counted and budgeted as
  such; the schedule keeps its phase across it), so it measures what "no
  drift" is about: the time base walking away from the clock. The raw value
  is printed beside it.
- ``naive_sleep_overshoot``: how much longer ``time.sleep(T)`` slept than asked.
- ``arrival_to_command``: from the operator link's receive stamp of a sample
  to ``send_command`` returning in the first tick that used it (ticks with
  the robot engaged only).

Measuring probes: the loop's backend and source are wrapped by thin
delegating objects that note each tick's start, the sample it saw and when
its command was handed over (one clock read per tick, well under 1 us, inside
``backend_io``). Nothing else is altered.
"""

from __future__ import annotations

import logging
import math
import os
import secrets
import sys
import threading
import time
from collections.abc import Callable
from contextlib import AbstractContextManager, ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np
from numpy.typing import NDArray

from kinematics.robot_interface import JointCommand, RobotBackend
from kinematics.targets import Pose
from teleop_rt.measure.floor import MachineFloor, add_floor_to, measure_floor
from teleop_rt.measure.report import Figure, StageReport
from teleop_rt.sources import SourceUpdate, TargetSource

log = logging.getLogger(__name__)

RATE_HZ = 120.0  # the loop's rate (LoopConfig default, the paper's)
WAKE_P99_BUDGET_US = 250.0  # DESIGN.md: loop wake-up error p99 < 0.25 ms
TICK_P99_BUDGET_US = 1000.0  # DESIGN.md: one tick's compute (retarget + IK + smoothing + backend I/O) p99 < 1 ms
OVERRUN_BUDGET_PERCENT = 0.1  # DESIGN.md: < 0.1 % overruns
# DESIGN.md: "no drift over 10 min". Read here as: over the whole run the schedule
# moves by less than the wake-up budget (with absolute deadlines it moves by
# the difference of two wake-up errors; a skipped period moves it by T).
DRIFT_BUDGET_US = WAKE_P99_BUDGET_US
ARRIVAL_EXTRA_BUDGET_US = 1000.0  # DESIGN.md: operator sample arrival -> command on the wire p99 < one tick + 1 ms
STAGE_NAMES = ("retarget", "ik", "smoothing", "backend_io", "tick")  # teleop_rt.loop.STAGES, in print order
MIN_DURATION_S = 1.0  # both phases need ticks to summarise
MAX_DURATION_S = 1000.0  # the LoopTimer keeps 2**17 wake-ups (1092 s at 120 Hz): every one of them is summarised


@dataclass(frozen=True)
class LoopBenchConfig:
    """What ``measure loop`` runs."""

    duration_s: float = 30.0  # each phase (ours, then naive); the run takes about twice this
    render: bool = True  # the stand-in streams its head camera at 30 fps (the realistic condition)
    backend: str = "sim"  # "sim": the stand-in in this process; "zenoh": the stand-in as its own process (renders there)
    realtime: bool = True  # SCHED_FIFO + mlockall where permitted (LoopConfig.realtime; warns where not)
    seed: int = 0  # the mouse's path
    robot: Path | None = None  # robot description TOML; None: the bundled robot
    # the built-in operator's sample rate: a Quest's 72 Hz. Not 60: a divisor of the loop's 120 Hz would
    # phase-lock samples to ticks and measure arrival -> command at one phase only.
    operator_rate_hz: float = 72.0
    connect_timeout_s: float = 10.0  # for the operator's first sample to arrive
    # (upstream, downstream) teleop_rt.netem.LinkImpairment: the operator's WebSocket goes through
    # a loopback netem proxy (a degraded Wi-Fi); None: straight to the link
    netem: tuple[Any, Any] | None = None
    # [s] each machine-floor probe (teleop_rt.measure.floor) before the phases; None: min(2 s, duration_s); 0: none
    floor_s: float | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.duration_s) and MIN_DURATION_S <= self.duration_s <= MAX_DURATION_S):
            raise ValueError(f"duration_s must be in [{MIN_DURATION_S:g}, {MAX_DURATION_S:g}] s, got {self.duration_s!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative int, got {self.seed!r}")
        if self.backend not in ("sim", "zenoh"):
            raise ValueError(f"backend must be 'sim' or 'zenoh', got {self.backend!r}")
        if not (math.isfinite(self.operator_rate_hz) and 0 < self.operator_rate_hz <= 1000):
            raise ValueError(f"operator_rate_hz must be in (0, 1000], got {self.operator_rate_hz!r}")


# -- pure helpers -------------------------------------------------------------------------------


@dataclass(frozen=True)
class ScheduleErrors:
    """Timing errors of a sequence of tick starts against a fixed period [ns]."""

    period_error_ns: NDArray[np.int64]  # (n-1,) |t_k - t_(k-1) - T|
    grid_error_ns: NDArray[np.int64]  # (n,) t_k - (t_0 + k T): lateness against the ideal grid
    drift_ns: int  # (t_last - t_first) - (n - 1) T, the last grid error


def schedule_errors(starts_ns: NDArray[np.int64] | list[int], period_ns: int) -> ScheduleErrors:
    """Period error, error against the ideal grid and drift of tick starts ``starts_ns`` (in order).

    Raises:
        ValueError: fewer than two starts, a non-positive period, or starts out of order.
    """
    t = np.asarray(starts_ns, dtype=np.int64)
    if t.ndim != 1 or t.size < 2:
        raise ValueError(f"need at least two tick starts, got {t.size}")
    if period_ns <= 0:
        raise ValueError(f"period must be > 0, got {period_ns}")
    dt = np.diff(t)
    if np.any(dt < 0):
        raise ValueError("tick starts must be in time order")
    k = np.arange(t.size, dtype=np.int64)
    grid = t - (t[0] + k * int(period_ns))
    return ScheduleErrors(period_error_ns=np.abs(dt - int(period_ns)), grid_error_ns=grid, drift_ns=int(grid[-1]))


def percentile_999(samples: NDArray[Any]) -> float:
    """The 99.9th percentile (linear interpolation, as ``Figure``'s p99)."""
    return float(np.percentile(np.asarray(samples, dtype=np.float64), 99.9))


# -- probes: delegating wrappers around the loop's source and backend ---------------------------


class _Recorder:
    """Per-tick notes from the probes, for one phase at a time."""

    def __init__(self, active: Callable[[], bool]) -> None:
        self._active = active
        self._last_sample: int | None = None  # kept across phases: a sample counts once, in the tick that first sees it
        self._fresh: int | None = None
        self.begin()

    def begin(self) -> None:
        """Start a phase: clear the notes."""
        self.phase_start_ns = time.monotonic_ns()
        self.starts: list[int] = []
        self.arrival_to_command_ns: list[int] = []

    def on_poll(self, now_ns: int, sample_ns: int | None) -> None:
        self.starts.append(now_ns)
        fresh = sample_ns is not None and sample_ns != self._last_sample and sample_ns >= self.phase_start_ns
        self._fresh = sample_ns if fresh else None
        self._last_sample = sample_ns

    def on_command(self, done_ns: int) -> None:
        if self._fresh is not None and self._active():
            self.arrival_to_command_ns.append(done_ns - self._fresh)
        self._fresh = None


class _ProbeSource:
    """The loop's target source, unchanged, noting each tick's start and the sample it saw."""

    def __init__(self, inner: TargetSource, recorder: _Recorder) -> None:
        self._inner = inner
        self._recorder = recorder
        self.name = inner.name

    def poll(self, now_ns: int) -> SourceUpdate:
        update = self._inner.poll(now_ns)
        self._recorder.on_poll(now_ns, update.sample_ns)
        return update

    def anchor(self, hands: dict[str, Pose]) -> None:
        self._inner.anchor(hands)


class _ProbeBackend:
    """The loop's backend, unchanged, noting when each command was handed over."""

    def __init__(self, inner: RobotBackend, recorder: _Recorder) -> None:
        self._inner = inner
        self._recorder = recorder

    def send_command(self, command: JointCommand) -> JointCommand:
        applied = self._inner.send_command(command)
        self._recorder.on_command(time.monotonic_ns())
        return applied

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)


# -- the run ------------------------------------------------------------------------------------


@dataclass
class PhaseResult:
    """What one phase measured (times in ns)."""

    name: str
    starts_ns: NDArray[np.int64]
    stages_ns: dict[str, NDArray[np.int64]]
    arrival_to_command_ns: NDArray[np.int64]
    wall_s: float
    wake_errors_ns: NDArray[np.int64] | None = None  # ours: the LoopTimer's own record
    overruns: int = 0
    skipped: int = 0
    timer_ticks: int = 0
    sleep_overshoot_ns: NDArray[np.int64] | None = None  # naive: time.sleep's oversleep
    schedule: ScheduleErrors = field(init=False)

    def __post_init__(self) -> None:
        self.schedule = schedule_errors(self.starts_ns, round(1e9 / RATE_HZ))

    @property
    def phase_drift_ns(self) -> int:
        """Drift less the whole periods the timer skipped (0 for the naive loop, which skips none)."""
        return self.schedule.drift_ns - self.skipped * round(1e9 / RATE_HZ)

    @property
    def achieved_rate_hz(self) -> float:
        """Ticks per second between the first and the last tick start."""
        span = int(self.starts_ns[-1] - self.starts_ns[0])
        return (self.starts_ns.size - 1) / (span / 1e9) if span > 0 else 0.0


@dataclass
class LoopBenchResult:
    """The report plus the raw samples (for the histogram)."""

    report: StageReport
    ours: PhaseResult
    naive: PhaseResult
    config: LoopBenchConfig


class StatusLine:
    """One status line on stderr, rewritten about once a second (a plain line every 10 s when not a terminal)."""

    def __init__(self, out: TextIO | None) -> None:
        self.out = out
        self.tty = bool(out is not None and out.isatty())
        self._last = 0.0
        self._wrote = False

    def update(self, text: str) -> None:
        if self.out is None:
            return
        now = time.monotonic()
        if not self.tty and now - self._last < 10.0:
            return
        self._last = now
        self.out.write(f"\r{text:<78}" if self.tty else f"{text}\n")
        self.out.flush()
        self._wrote = True

    def done(self) -> None:
        if self.out is not None and self.tty and self._wrote:
            self.out.write("\n")
            self.out.flush()


def run_loop_stage(
    config: LoopBenchConfig | None = None, progress: TextIO | None = sys.stderr, observer: Callable[[Any], AbstractContextManager[object]] | None = None
) -> LoopBenchResult:
    """Run both phases against one live runtime and build the report.

    ``observer(runtime)``: a context entered around both phases (``measure loop --panel``: serve's status panel).

    Raises:
        RuntimeError: the operator never got through, or the loop died.
    """
    cfg = config or LoopBenchConfig()
    floor_s = min(2.0, cfg.duration_s) if cfg.floor_s is None else cfg.floor_s
    floor = measure_floor(floor_s) if floor_s > 0 else None  # before anything of ours runs
    if cfg.backend == "zenoh":
        from teleop_rt.measure.standin import standin_process

        with standin_process(cfg.seed, cfg.robot, render=cfg.render) as (_, backend):
            result = _run_phases(cfg, progress, backend, observer)
    else:
        result = _run_phases(cfg, progress, None, observer)
    if floor is not None:
        add_floor(result.report, floor)
    return result


def add_floor(report: StageReport, floor: MachineFloor) -> None:
    """Put the machine floor beside the loop's figures, with the wake-up ratio to it."""
    add_floor_to(report, floor)
    f, b = report.figures, report.baselines
    if "wake_error" in f and b["floor_sleep_wake_error"].p99 > 0:
        ratio = report.add_ratio("wake_error", "floor_sleep_wake_error", "p99")
        report.notes.append(f"wake-up error p99 / the bare sleep loop's: {ratio:.2f} (goal <= 1.5: {'holds' if ratio <= 1.5 else 'missed'})")


def _run_phases(cfg: LoopBenchConfig, progress: TextIO | None, backend: RobotBackend | None, observer: Callable[[Any], AbstractContextManager[object]] | None = None) -> LoopBenchResult:
    from teleop_rt.demo.operator_client import OperatorClient, OperatorClientConfig
    from teleop_rt.loop import STAGES, LoopConfig, StageTimes
    from teleop_rt.operator.server import OperatorLinkConfig
    from teleop_rt.runtime import Runtime, RuntimeConfig
    from teleop_rt.supervisor import Mode

    from teleop_rt.measure.standin import wait_alive

    token = secrets.token_urlsafe(16)
    history = int(cfg.duration_s * RATE_HZ * 1.05) + 1024  # every tick of a phase is kept
    loop_cfg = LoopConfig(rate_hz=RATE_HZ, realtime=cfg.realtime, history=history)
    runtime_cfg = RuntimeConfig(
        robot=cfg.robot,
        link=OperatorLinkConfig(host="127.0.0.1", port=0, token=token, allow_legacy=False),
        loop=loop_cfg,
        sim_seed=cfg.seed,
        stream_cameras=("head",) if cfg.render else (),
    )
    runtime = Runtime(runtime_cfg, backend=backend)
    loop = runtime.loop
    recorder = _Recorder(active=lambda: loop.supervisor.mode is Mode.ACTIVE)
    loop.source = _ProbeSource(loop.source, recorder)
    loop.backend = _ProbeBackend(loop.backend, recorder)  # type: ignore[assignment]
    period_ns = round(1e9 / RATE_HZ)
    bar = StatusLine(progress)

    # What Runtime.start does, minus its loop thread: the phases drive the loop themselves.
    runtime.backend.connect()
    client: OperatorClient | None = None
    results: dict[str, PhaseResult] = {}
    failure: list[BaseException] = []
    phase_name = ["ours"]
    phase_t0 = [time.monotonic()]
    scheduling: list[str] = []
    peaks: dict[str, NDArray[np.float64] | None] = {}
    stop = threading.Event()  # set when the caller is interrupted: both phases end at once
    worker: threading.Thread | None = None
    proxy: Any = None
    observers = ExitStack()
    try:
        wait_alive(runtime.backend, cfg.connect_timeout_s)  # the operator's first samples engage: the robot must be there
        runtime.link.start()
        operator_port = runtime.link.port
        if cfg.netem is not None:
            from teleop_rt.netem import NetemConfig, NetemProxy

            up, down = cfg.netem
            proxy = NetemProxy(
                NetemConfig(listen_port=0, target_port=runtime.link.port, upstream=up, downstream=down, duration_s=2 * cfg.duration_s + 120, seed=cfg.seed)
            )
            operator_port = proxy.start()
        client = OperatorClient(
            OperatorClientConfig(url=f"ws://127.0.0.1:{operator_port}", protocol="v1", token=token, rate_hz=cfg.operator_rate_hz)
        )
        client.start()
        deadline = time.monotonic() + cfg.connect_timeout_s
        while runtime.link.latest() is None:
            if client.error is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the built-in operator got no sample through the link: {client.error or 'timed out'}")
            time.sleep(0.01)

        def phases() -> None:
            try:
                recorder.begin()
                _reset_peak_speed(runtime.backend)
                t0 = phase_t0[0] = time.monotonic()
                loop.run(duration_s=cfg.duration_s, stop=stop)  # ours: LoopTimer pacing, as Runtime's loop thread runs it
                peaks["ours"] = _peak_speed(runtime.backend)
                wake = loop.timer.stats()
                results["ours"] = PhaseResult(
                    name="ours",
                    starts_ns=np.asarray(recorder.starts, dtype=np.int64),
                    stages_ns={s: loop.times.samples(s) for s in STAGES},
                    arrival_to_command_ns=np.asarray(recorder.arrival_to_command_ns, dtype=np.int64),
                    wall_s=time.monotonic() - t0,
                    wake_errors_ns=wake.wake_errors_ns,
                    overruns=wake.overruns,
                    skipped=wake.skipped,
                    timer_ticks=wake.ticks,
                )
                scheduling.append(_scheduling_of_this_thread())
                phase_name[0] = "naive"
                loop.times = StageTimes(history)  # the naive phase's stage times, apart from ours
                recorder.begin()
                _reset_peak_speed(runtime.backend)
                period_s = period_ns / 1e9
                overshoot: list[int] = []
                t0 = phase_t0[0] = time.monotonic()
                end_ns = time.monotonic_ns() + int(cfg.duration_s * 1e9)
                while (now := time.monotonic_ns()) < end_ns and not stop.is_set():  # the naive loop
                    loop.tick(now)
                    before = time.monotonic_ns()
                    time.sleep(period_s)
                    overshoot.append(time.monotonic_ns() - before - period_ns)
                peaks["naive"] = _peak_speed(runtime.backend)
                runtime.backend.brake()
                results["naive"] = PhaseResult(
                    name="naive",
                    starts_ns=np.asarray(recorder.starts, dtype=np.int64),
                    stages_ns={s: loop.times.samples(s) for s in STAGES},
                    arrival_to_command_ns=np.asarray(recorder.arrival_to_command_ns, dtype=np.int64),
                    wall_s=time.monotonic() - t0,
                    sleep_overshoot_ns=np.asarray(overshoot, dtype=np.int64),
                )
            except BaseException as exc:  # re-raised in the caller's thread
                failure.append(exc)
                try:
                    runtime.backend.brake()
                except Exception:  # noqa: BLE001 - braking is best effort here; the disconnect brakes again
                    pass

        if observer is not None:
            observers.enter_context(observer(runtime))
        worker = threading.Thread(target=phases, name="control-loop", daemon=True)
        worker.start()
        while worker.is_alive():
            worker.join(1.0)
            shown = min(time.monotonic() - phase_t0[0], cfg.duration_s)
            bar.update(
                f"measure loop: {phase_name[0]:5} {shown:5.1f}/{cfg.duration_s:g} s, "
                f"{len(recorder.starts)} ticks, operator sent {client.sent}"
            )
        bar.done()
        if failure:
            raise RuntimeError(f"the loop failed during the {phase_name[0]} phase: {failure[0]!r}") from failure[0]
        link_stats = runtime.link.stats()
        counts: dict[str, object] = {
            "samples_sent": client.sent,
            "samples_accepted": link_stats.accepted,
            "rejected": dict(link_stats.rejected),
            "engagements": loop.counters.engagements,
            "holds": loop.supervisor.holds,
            "ik_failures": loop.counters.ik_failures,
            "backend_errors": loop.counters.backend_errors,
            "operator_error": client.error,
        }
        if proxy is not None:
            counts["netem"] = proxy.summary()
        handoffs_of = getattr(runtime.backend, "command_handoffs_ns", None)  # before the disconnect drops the publisher
        handoffs = handoffs_of() if handoffs_of is not None else np.zeros(0, dtype=np.int64)
    finally:
        bar.done()
        observers.close()
        stop.set()
        if worker is not None:
            worker.join(5.0)  # normally done already; after an interrupt, the loop brakes and ends within a tick
        if client is not None:
            client.stop()
        if proxy is not None:
            proxy.stop()
        runtime.stop()  # no loop thread to join: stops the link, then the backend (which brakes)

    report = _build_report(results["ours"], results["naive"], cfg, counts, scheduling[0] if scheduling else "unknown")
    add_peak_speeds(report, runtime.description, peaks.get("ours"), peaks.get("naive"))
    if handoffs.size:  # Zenoh: send_command returns before the puts; this is the rest of the way
        report.figures["command_handoff_to_wire"] = Figure.of(_us(handoffs), "us")
        report.notes.append("command_handoff_to_wire: send_command's hand-over to the publisher thread -> its last group put (both phases)")
    return LoopBenchResult(report=report, ours=results["ours"], naive=results["naive"], config=cfg)


def _reset_peak_speed(backend: RobotBackend) -> None:
    reset = getattr(backend, "reset_peak_speed", None)  # the stand-in and the Zenoh backend keep it; other backends do not
    if reset is not None:
        reset()


def _peak_speed(backend: RobotBackend) -> NDArray[np.float64] | None:
    peak = getattr(backend, "peak_speed", None)
    return None if peak is None else np.asarray(peak(), dtype=np.float64)


def add_peak_speeds(report: StageReport, description: Any, ours: NDArray[np.float64] | None, naive: NDArray[np.float64] | None) -> None:
    """The highest joint speed measured at the robot, as a multiple of that joint's limit (budget: <= 1)."""
    if ours is None:
        return
    ratio = ours / description.velocity
    report.figures["peak_joint_speed"] = Figure.of([float(ratio.max())], "x limit")
    report.add_budget("peak_joint_speed", "max", 1.0)
    worst = int(np.argmax(ratio))
    text = f"peak joint speed measured at the robot: {description.joint_names[worst]} {ours[worst]:.3f} rad/s = {ratio[worst]:.3f} x its limit"
    if naive is not None:
        n_ratio = naive / description.velocity
        report.baselines["naive_peak_joint_speed"] = Figure.of([float(n_ratio.max())], "x limit")
        text += f"; naive loop: {description.joint_names[int(np.argmax(n_ratio))]} {n_ratio.max():.3f} x"
    report.notes.append(text)


def _scheduling_of_this_thread() -> str:
    try:
        policy = os.sched_getscheduler(0)
    except (AttributeError, OSError):
        return "unknown"
    return {getattr(os, "SCHED_FIFO", -1): "SCHED_FIFO", getattr(os, "SCHED_RR", -1): "SCHED_RR"}.get(policy, "normal (SCHED_OTHER)")


def _us(samples_ns: NDArray[Any]) -> NDArray[np.float64]:
    return np.asarray(samples_ns, dtype=np.float64) / 1e3


def _build_report(ours: PhaseResult, naive: PhaseResult, cfg: LoopBenchConfig, counts: dict[str, object], scheduling: str) -> StageReport:
    period_us = 1e6 / RATE_HZ
    report = StageReport(stage="loop")
    f, b = report.figures, report.baselines
    assert ours.wake_errors_ns is not None and naive.sleep_overshoot_ns is not None
    overrun_percent = 100.0 * ours.overruns / max(1, ours.timer_ticks)

    f["wake_error"] = Figure.of(_us(ours.wake_errors_ns), "us")
    f["period_error"] = Figure.of(_us(ours.schedule.period_error_ns), "us")
    f["tick_compute"] = Figure.of(_us(ours.stages_ns["tick"]), "us")
    for stage in ("retarget", "ik", "smoothing", "backend_io"):
        f[f"stage_{stage}"] = Figure.of(_us(ours.stages_ns[stage]), "us")
    if ours.arrival_to_command_ns.size:
        f["arrival_to_command"] = Figure.of(_us(ours.arrival_to_command_ns), "us")
    f["overrun_percent"] = Figure.of([overrun_percent], "%")
    f["drift"] = Figure.of([abs(ours.phase_drift_ns) / 1e3], "us")
    f["achieved_rate"] = Figure.of([ours.achieved_rate_hz], "Hz")
    if cfg.netem is not None:  # what the operator experiences on a degraded link
        f["stale_input_holds"] = Figure.of([float(counts.get("holds") or 0)], "count")

    b["naive_wake_error_vs_grid"] = Figure.of(_us(naive.schedule.grid_error_ns), "us")
    b["naive_period_error"] = Figure.of(_us(naive.schedule.period_error_ns), "us")
    b["naive_sleep_overshoot"] = Figure.of(_us(naive.sleep_overshoot_ns), "us")
    b["naive_tick_compute"] = Figure.of(_us(naive.stages_ns["tick"]), "us")
    if naive.arrival_to_command_ns.size:
        b["naive_arrival_to_command"] = Figure.of(_us(naive.arrival_to_command_ns), "us")
    b["naive_drift"] = Figure.of([abs(naive.schedule.drift_ns) / 1e3], "us")
    b["naive_achieved_rate"] = Figure.of([naive.achieved_rate_hz], "Hz")

    for figure, baseline, stat in (
        ("wake_error", "naive_wake_error_vs_grid", "p99"),
        ("wake_error", "naive_sleep_overshoot", "p99"),
        ("period_error", "naive_period_error", "p99"),
        ("drift", "naive_drift", "max"),
        ("tick_compute", "naive_tick_compute", "median"),
        ("arrival_to_command", "naive_arrival_to_command", "p99"),
    ):
        if figure in f and baseline in b:
            if b[baseline].stat(stat) > 0:
                report.add_ratio(figure, baseline, stat)
            else:
                report.notes.append(f"ratio {figure}/{baseline} left out: the baseline's {stat} is 0")

    report.add_budget("wake_error", "p99", WAKE_P99_BUDGET_US)
    report.add_budget("tick_compute", "p99", TICK_P99_BUDGET_US)
    report.add_budget("overrun_percent", "max", OVERRUN_BUDGET_PERCENT)
    report.add_budget("drift", "max", DRIFT_BUDGET_US)
    if "arrival_to_command" in f:
        report.add_budget("arrival_to_command", "p99", period_us + ARRIVAL_EXTRA_BUDGET_US)

    n = report.notes
    where = "in this process (the in-process stand-in)" if cfg.backend == "sim" else "in the stand-in's own process, over Zenoh"
    n.append(
        f"phases: ours (LoopTimer) then naive (tick + time.sleep(1/{RATE_HZ:g})), {cfg.duration_s:g} s each, one after the other on "
        f"one thread, same runtime, operator (v1, {cfg.operator_rate_hz:g} Hz) and rendering "
        f"({'head camera 30 fps' if cfg.render else 'off'}) "
        f"{where}; "
        f"loop thread scheduling: {scheduling}{'' if cfg.realtime else ' (--no-realtime)'}"
    )
    p999 = {"wake_error": ours.wake_errors_ns, "period_error": ours.schedule.period_error_ns, "tick_compute": ours.stages_ns["tick"]}
    p999 |= {"naive_sleep_overshoot": naive.sleep_overshoot_ns, "naive_period_error": naive.schedule.period_error_ns}
    p999 |= {"naive_wake_error_vs_grid": naive.schedule.grid_error_ns, "naive_tick_compute": naive.stages_ns["tick"]}
    n.append("p99.9 [us]: " + ", ".join(f"{k} {percentile_999(v) / 1e3:.1f}" for k, v in p999.items()))
    n.append(
        f"ours: {ours.starts_ns.size} ticks, {ours.achieved_rate_hz:.3f} Hz, overruns {ours.overruns} of {ours.timer_ticks} "
        f"({overrun_percent:.3f} %), periods skipped {ours.skipped}, drift {ours.phase_drift_ns / 1e3:+.1f} us over "
        f"{(ours.starts_ns[-1] - ours.starts_ns[0]) / 1e9:.1f} s (raw, skipped periods included: {ours.schedule.drift_ns / 1e3:+.1f} us)"
    )
    naive_span_s = (naive.starts_ns[-1] - naive.starts_ns[0]) / 1e9
    n.append(
        f"naive: {naive.starts_ns.size} ticks, {naive.achieved_rate_hz:.3f} Hz, drift {naive.schedule.drift_ns / 1e3:+.1f} us over "
        f"{naive_span_s:.1f} s ({naive.schedule.drift_ns / 1e3 / max(naive_span_s, 1e-9):+.0f} us/s: it never catches up)"
    )
    medians = [f"{s} {np.median(_us(ours.stages_ns[s])):.1f} / {np.median(_us(naive.stages_ns[s])):.1f}" for s in STAGE_NAMES]
    n.append("stage medians [us], ours / naive: " + ", ".join(medians))
    n.append("run: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    if not counts.get("engagements"):
        n.append("WARNING: the loop never engaged: IK did not run, tick_compute is not the real cost")
    n.append(
        "drift budget read as |drift| < the wake-up budget over the run; the 10-minute check is --duration 600"
        if cfg.duration_s < 600
        else f"drift over {cfg.duration_s / 60:.0f} min: |drift| < the wake-up budget"
    )
    return report


def budget_summary(report: StageReport) -> str:
    """One line: which budgets hold."""
    held = [k for k, b in report.budgets.items() if b.holds]
    missed = [k for k, b in report.budgets.items() if not b.holds]
    text = f"budgets: {len(held)} of {len(report.budgets)} hold"
    if held:
        text += f" ({', '.join(held)})"
    if missed:
        text += f"; MISSED: {', '.join(missed)}"
    return text


# -- the picture --------------------------------------------------------------------------------


def write_histogram(result: LoopBenchResult, path: str | Path) -> Path:
    """PNG: wake-up errors ours vs naive (log counts), lateness against the ideal grid over time, stage times."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ours, naive = result.ours, result.naive
    assert ours.wake_errors_ns is not None and naive.sleep_overshoot_ns is not None
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, 3, figsize=(18, 5.2))

    floor_us = 0.1  # log x axis: exact zeros are drawn at 0.1 us
    series = [
        ("ours: wake-up error (LoopTimer)", _us(ours.wake_errors_ns), "tab:blue"),
        ("naive: time.sleep oversleep", _us(naive.sleep_overshoot_ns), "tab:orange"),
        ("naive: period error |dt - T|", _us(naive.schedule.period_error_ns), "tab:red"),
    ]
    top = max(float(np.max(np.abs(s))) for _, s, _ in series)
    bins = np.logspace(math.log10(floor_us), math.log10(max(top, 10 * floor_us)) + 0.05, 80)
    ax = axes[0]
    for label, s, color in series:
        label = f"{label} (p99 {np.percentile(s, 99):.0f} us)"
        ax.hist(np.clip(np.abs(s), floor_us, None), bins=bins, histtype="step", linewidth=1.6, label=label, color=color)
    ax.axvline(WAKE_P99_BUDGET_US, color="k", linestyle="--", linewidth=1, label=f"budget p99 < {WAKE_P99_BUDGET_US:g} us")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("error per tick [us] (under 0.1 us drawn at 0.1)")
    ax.set_ylabel("ticks")
    ax.set_title("wake-up error, ours vs naive")
    ax.legend(fontsize=8)

    ax = axes[1]
    period_s = 1.0 / RATE_HZ
    t_ours = np.arange(ours.wake_errors_ns.size) * period_s
    label = f"ours (deadline grid): drift {ours.phase_drift_ns / 1e6:+.3f} ms"
    ax.plot(t_ours, ours.wake_errors_ns / 1e6, color="tab:blue", linewidth=1.2, label=label)
    t_naive = (naive.starts_ns - naive.starts_ns[0]) / 1e9
    label = f"naive: drift {naive.schedule.drift_ns / 1e6:+.1f} ms"
    ax.plot(t_naive, naive.schedule.grid_error_ns / 1e6, color="tab:red", linewidth=1.2, label=label)
    ax.set_xlabel("time into the phase [s]")
    ax.set_ylabel("lateness vs ideal grid t0 + k T [ms]")
    ax.set_title("error against the ideal 120 Hz grid (drift)")
    ax.legend(fontsize=8)

    ax = axes[2]
    stage_top = max(float(np.max(ours.stages_ns[s])) for s in STAGE_NAMES) / 1e3
    sbins = np.logspace(math.log10(floor_us), math.log10(max(stage_top, 10 * floor_us)) + 0.05, 80)
    for stage in STAGE_NAMES:
        s = _us(ours.stages_ns[stage])
        ax.hist(np.clip(s, floor_us, None), bins=sbins, histtype="step", linewidth=1.4, label=f"{stage} (median {np.median(s):.0f} us)")
    ax.axvline(TICK_P99_BUDGET_US, color="k", linestyle="--", linewidth=1, label=f"tick budget p99 < {TICK_P99_BUDGET_US:g} us")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("duration [us] (under 0.1 us drawn at 0.1)")
    ax.set_ylabel("ticks")
    ax.set_title("per-stage time, ours")
    ax.legend(fontsize=8)

    cfg = result.config
    fig.suptitle(
        f"teleop-rt measure loop: {cfg.duration_s:g} s per phase, render {'on' if cfg.render else 'off'}, "
        f"realtime {'on' if cfg.realtime else 'off'}, {os.cpu_count()} CPUs"
    )
    fig.tight_layout()
    fig.savefig(target, dpi=110)
    plt.close(fig)
    return target


def default_png_path(json_path: Path | None) -> Path:
    """Next to the JSON (same name, ``.png``), else ``out/measure_loop.png``."""
    return json_path.with_suffix(".png") if json_path is not None else Path("out/measure_loop.png")


__all__ = [
    "LoopBenchConfig",
    "LoopBenchResult",
    "PhaseResult",
    "ScheduleErrors",
    "budget_summary",
    "default_png_path",
    "percentile_999",
    "run_loop_stage",
    "schedule_errors",
    "write_histogram",
]
