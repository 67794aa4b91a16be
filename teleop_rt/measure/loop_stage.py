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

Before the phases, with nothing of ours running yet: the machine floor
(:mod:`~teleop_rt.measure.floor`) and the whole-body IK alone, paced at
120 Hz as the loop paces it (``ik_alone_paced``,
:mod:`~teleop_rt.measure.paced`). The report states issue 13's goals beside
the absolute budgets: wake-up error p99 under 1.5 x the bare sleep loop's, and
tick compute p99 under the IK-alone paced p99 plus the floor (what the host
took from a 1 ms compute during the spin probe, p99).

Measuring probe: one tick observer (:class:`~teleop_rt.measure.loop_phases.PhaseProbe`,
given to the runtime's loop beside its telemetry, :mod:`teleop_rt.observers`)
notes each tick's start, the sample it saw and when its command was handed
over, from the loop's own record of the tick (a few stores per tick, inside
``backend_io``). Nothing else is altered.

Files: this one runs the phases (and draws the picture);
:mod:`~teleop_rt.measure.loop_phases` holds the probe and what a phase
measured; :mod:`~teleop_rt.measure.loop_report` builds the report.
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
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np
from numpy.typing import NDArray

from kinematics.robot_interface import RobotBackend
from kinematics.support.samples import percentile
from teleop_rt.demo import OPERATOR_RATE_HZ
from teleop_rt.measure.floor import measure_floor
from teleop_rt.measure.loop_phases import RATE_HZ, LoopBenchResult, PhaseProbe, PhaseResult
from teleop_rt.measure.loop_report import (
    STAGE_NAMES,
    TICK_P99_BUDGET_US,
    WAKE_P99_BUDGET_US,
    add_floor,
    add_ik_alone,
    add_peak_speeds,
    build_report,
    us,
)
from teleop_rt.measure.paced import MAX_PACED_TICKS, PacedRun
from teleop_rt.measure.report import Figure, StageReport

log = logging.getLogger(__name__)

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
    operator_rate_hz: float = OPERATOR_RATE_HZ  # the built-in operator's (teleop_rt.demo says why not 72)
    connect_timeout_s: float = 10.0  # for the operator's first sample to arrive
    # (upstream, downstream) teleop_rt.measure.netem.LinkImpairment: the operator's WebSocket goes through
    # a loopback netem proxy (a degraded Wi-Fi); None: straight to the link
    netem: tuple[Any, Any] | None = None
    # [s] each machine-floor probe (teleop_rt.measure.floor) before the phases; None: min(2 s, duration_s); 0: none
    floor_s: float | None = None
    link_process: bool = False  # the operator link in its own process (teleop_rt.link_process); False: threads of this one
    # whole-body IK solves paced at 120 Hz alone (teleop_rt.measure.paced), after the floor, before the phases: the
    # tick's "IK-alone" figure from the same machine state; None: min(600, 120 x duration_s); 0: none
    ik_probe_ticks: int | None = None

    def __post_init__(self) -> None:
        if self.ik_probe_ticks is not None and (
            isinstance(self.ik_probe_ticks, bool)
            or not isinstance(self.ik_probe_ticks, int)
            or not 0 <= self.ik_probe_ticks <= MAX_PACED_TICKS
        ):
            raise ValueError(f"ik_probe_ticks must be an int in [0, {MAX_PACED_TICKS}] or None, got {self.ik_probe_ticks!r}")
        if not (math.isfinite(self.duration_s) and MIN_DURATION_S <= self.duration_s <= MAX_DURATION_S):
            raise ValueError(f"duration_s must be in [{MIN_DURATION_S:g}, {MAX_DURATION_S:g}] s, got {self.duration_s!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative int, got {self.seed!r}")
        if self.backend not in ("sim", "zenoh"):
            raise ValueError(f"backend must be 'sim' or 'zenoh', got {self.backend!r}")
        if not (math.isfinite(self.operator_rate_hz) and 0 < self.operator_rate_hz <= 1000):
            raise ValueError(f"operator_rate_hz must be in (0, 1000], got {self.operator_rate_hz!r}")


# -- the run ------------------------------------------------------------------------------------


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
    config: LoopBenchConfig | None = None,
    progress: TextIO | None = sys.stderr,
    observer: Callable[[Any], AbstractContextManager[object]] | None = None,
) -> LoopBenchResult:
    """Run both phases against one live runtime and build the report.

    ``observer(runtime)``: a context entered around both phases (``measure loop --panel``: serve's status panel).

    Raises:
        RuntimeError: the operator never got through, or the loop died.
    """
    cfg = config or LoopBenchConfig()
    floor_s = min(2.0, cfg.duration_s) if cfg.floor_s is None else cfg.floor_s
    floor = measure_floor(floor_s) if floor_s > 0 else None  # before anything of ours runs
    ik_alone = _ik_alone_probe(cfg)  # then the IK alone, paced, before the runtime starts
    if cfg.backend == "zenoh":
        from teleop_rt.measure.standin import standin_process

        with standin_process(cfg.seed, cfg.robot, render=cfg.render) as (_, backend):
            result = _run_phases(cfg, progress, backend, observer)
    else:
        result = _run_phases(cfg, progress, None, observer)
    if floor is not None:
        add_floor(result.report, floor)
    if ik_alone is not None:
        add_ik_alone(result.report, ik_alone)
        result.ik_alone = ik_alone
    return result


def _ik_alone_probe(cfg: LoopBenchConfig) -> PacedRun | None:
    """The whole-body IK alone, paced as the loop paces it, on the synthetic stream of ``measure ik``."""
    ticks = min(600, int(RATE_HZ * cfg.duration_s)) if cfg.ik_probe_ticks is None else cfg.ik_probe_ticks
    if ticks <= 0:
        return None
    from kinematics.description import load_description
    from teleop_rt.measure.ik_stage import ik_alone_paced

    return ik_alone_paced(load_description(cfg.robot), ticks, realtime=cfg.realtime, seed=cfg.seed)


def _run_phases(
    cfg: LoopBenchConfig,
    progress: TextIO | None,
    backend: RobotBackend | None,
    observer: Callable[[Any], AbstractContextManager[object]] | None = None,
) -> LoopBenchResult:
    from kinematics.support.samples import SampleRings
    from teleop_rt.demo.operator_client import OperatorClient, OperatorClientConfig
    from teleop_rt.loop import STAGES, LoopConfig
    from teleop_rt.measure.standin import wait_alive
    from teleop_rt.operator.server import OperatorLinkConfig
    from teleop_rt.runtime import Runtime, RuntimeConfig

    token = secrets.token_urlsafe(16)
    history = int(cfg.duration_s * RATE_HZ * 1.05) + 1024  # every tick of a phase is kept
    loop_cfg = LoopConfig(rate_hz=RATE_HZ, realtime=cfg.realtime, history=history)
    runtime_cfg = RuntimeConfig(
        robot=cfg.robot,
        link=OperatorLinkConfig(host="127.0.0.1", port=0, token=token, allow_legacy=False),
        loop=loop_cfg,
        sim_seed=cfg.seed,
        stream_cameras=("head",) if cfg.render else (),
        link_process=cfg.link_process,
    )
    recorder = PhaseProbe()
    runtime = Runtime(runtime_cfg, backend=backend, observers=(recorder,))
    loop = runtime.loop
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
            from teleop_rt.measure.netem import NetemConfig, NetemProxy

            up, down = cfg.netem
            proxy = NetemProxy(
                NetemConfig(
                    listen_port=0,
                    target_port=runtime.link.port,
                    upstream=up,
                    downstream=down,
                    duration_s=2 * cfg.duration_s + 120,
                    seed=cfg.seed,
                )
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
                loop.times = SampleRings(history)  # the naive phase's stage times, apart from ours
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
            "link_process": cfg.link_process,  # the operator link in its own process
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

    report = build_report(results["ours"], results["naive"], cfg, counts, scheduling[0] if scheduling else "unknown")
    add_peak_speeds(report, runtime.description, peaks.get("ours"), peaks.get("naive"))
    if handoffs.size:  # Zenoh: send_command returns before the puts; this is the rest of the way
        report.figures["command_handoff_to_wire"] = Figure.of(us(handoffs), "us")
        report.notes.append("command_handoff_to_wire: send_command's hand-over to the publisher thread -> its last group put (both phases)")
    return LoopBenchResult(report=report, ours=results["ours"], naive=results["naive"], config=cfg)


def _reset_peak_speed(backend: RobotBackend) -> None:
    reset = getattr(backend, "reset_peak_speed", None)  # the stand-in and the Zenoh backend keep it; other backends do not
    if reset is not None:
        reset()


def _peak_speed(backend: RobotBackend) -> NDArray[np.float64] | None:
    peak = getattr(backend, "peak_speed", None)
    return None if peak is None else np.asarray(peak(), dtype=np.float64)


def _scheduling_of_this_thread() -> str:
    try:
        policy = os.sched_getscheduler(0)
    except (AttributeError, OSError):
        return "unknown"
    return {getattr(os, "SCHED_FIFO", -1): "SCHED_FIFO", getattr(os, "SCHED_RR", -1): "SCHED_RR"}.get(policy, "normal (SCHED_OTHER)")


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
    """PNG: wake-up errors ours vs naive (log counts), lateness against the ideal grid over time, stage times.

    Raises:
        ValueError: ``result``'s phases lack their timer records (ours' wake-up errors, naive's sleep overshoots).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ours, naive = result.ours, result.naive
    if ours.wake_errors_ns is None or naive.sleep_overshoot_ns is None:
        raise ValueError("write_histogram needs ours' wake-up errors (LoopTimer) and the naive loop's sleep overshoots")
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, 3, figsize=(18, 5.2))

    floor_us = 0.1  # log x axis: exact zeros are drawn at 0.1 us
    series = [
        ("ours: wake-up error (LoopTimer)", us(ours.wake_errors_ns), "tab:blue"),
        ("naive: time.sleep oversleep", us(naive.sleep_overshoot_ns), "tab:orange"),
        ("naive: period error |dt - T|", us(naive.schedule.period_error_ns), "tab:red"),
    ]
    top = max(float(np.max(np.abs(s))) for _, s, _ in series)
    bins = np.logspace(math.log10(floor_us), math.log10(max(top, 10 * floor_us)) + 0.05, 80)
    ax = axes[0]
    for label, s, color in series:
        label = f"{label} (p99 {percentile(s, 99):.0f} us)"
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
        s = us(ours.stages_ns[stage])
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
    "StatusLine",
    "budget_summary",
    "default_png_path",
    "run_loop_stage",
    "write_histogram",
]
