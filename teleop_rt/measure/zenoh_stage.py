"""``teleop-rt measure zenoh``: the stage's report, its ``--netem`` variant and its command line.

The engine is :mod:`teleop_rt.measure.zenoh_bench` (the driver process, the
round trips, the raw ping-pong floor); this module turns its result into the
stable :class:`~teleop_rt.measure.report.StageReport` (stage ``zenoh``) and
registers the stage.

``--netem``: the driver (the sim stand-in, its own process) listens on
``tcp/127.0.0.1:A``; a :class:`~teleop_rt.measure.netem.NetemProxy` listens
on ``P`` and forwards to ``A``; the runtime-side session of the impaired run
connects to ``P`` only (multicast scouting off, no listen endpoint of its
own), so every byte between the two sessions crosses the proxy. The clean
run (a first backend straight to ``A``) and the impaired run use the same
driver process, in the same invocation. The report then has the clean
stage's figures, plus the round trip through netem as a figure with the
clean round trip of the same run as its baseline and their median ratio;
the clock offset through netem in the notes (with symmetric delay it still
contains 0, with an uncertainty of about the added one-way delay).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from drivers.clock_sync import clock_line
from kinematics.support.cli_args import int_in
from teleop_rt.measure.netem import LinkImpairment, NetemConfig, NetemProxy
from teleop_rt.measure.report import Figure, StageReport

if TYPE_CHECKING:  # the engine imports zenoh: loaded only when the stage runs
    from teleop_rt.measure.zenoh_bench import PortProxy, ZenohBenchConfig, ZenohBenchResult

ROUND_TRIP_BUDGET_US = 1000.0  # DESIGN.md: Zenoh command -> state round trip on loopback, p99 < 1 ms
ROUND_TRIP = "command->state round trip (tick: 5 groups -> JointState ack)"
CLOCK_ROUND_TRIP = "clock exchange round trip (8 B query -> 24 B reply, hold excluded)"
ROUTED_ROUND_TRIP = "command->state round trip through a tcp router (clean)"
SECURED_ROUND_TRIP = "command->state round trip through the secured router (TLS + user/password + ACL)"
# the floor with the callbacks ours use (on Zenoh's receiving threads, no Python thread hand-over)
RAW_DIRECT = "raw zenoh ping-pong, same payload sizes, direct callbacks (as ours)"

IMPAIRED_ROUND_TRIP = "command->state round trip through netem"
CLEAN_ROUND_TRIP = "command->state round trip, clean loopback (same run)"
IMPAIRED_CLOCK_ROUND_TRIP = "clock exchange round trip through netem"
PROXY_DURATION_S = 3600.0  # the proxy's own bound; it is stopped as soon as the impaired run ends
DRAIN_MAX_S = 3.0


def zenoh_report(result: ZenohBenchResult, samples: dict[str, Any] | None = None) -> StageReport:
    """The measure-zenoh figures in the stable StageReport shape.

    ``samples``, when given, receives the raw samples of every figure and baseline by name.
    """
    r = StageReport("zenoh")
    raw_samples: dict[str, Any] = {} if samples is None else samples

    def figure(name: str, values: Any, baseline: bool = False) -> None:
        (r.baselines if baseline else r.figures)[name] = Figure.of(values, "us")
        raw_samples[name] = np.asarray(values, dtype=np.float64)

    figure(ROUND_TRIP, result.rtt_us)
    figure("send_command (loop cost: encode + 5 puts)", result.send_us)
    figure("CDR encode, 5 group commands", result.encode_us)
    if result.prefix_encode_us is not None and result.prefix_encode_us.size:
        prefix = "CDR encode, 5 group commands, the runtime's prefix encoder (drivers/wire_commands.py)"
        figure(prefix, result.prefix_encode_us)
        r.ratios[f"{prefix}/CDR encode, 5 group commands"] = float(np.median(result.prefix_encode_us) / np.median(result.encode_us))
    figure("CDR decode, 20-joint JointState", result.decode_us)
    if result.state_interval_us.size:
        figure("idle joint_states inter-arrival", result.state_interval_us)
        r.notes.append(f"idle joint_states rate: {1e6 / float(np.median(result.state_interval_us)):.0f} Hz (driver --rate 250)")
    if result.clock_rtt_us is not None and result.clock_rtt_us.size:
        figure(CLOCK_ROUND_TRIP, result.clock_rtt_us)
    raw = "raw zenoh ping-pong, same payload sizes"
    figure(raw, result.raw_rtt_us, baseline=True)
    r.add_ratio(ROUND_TRIP, raw, "median")
    if result.raw_direct_rtt_us is not None and result.raw_direct_rtt_us.size:
        figure(RAW_DIRECT, result.raw_direct_rtt_us, baseline=True)
        r.add_ratio(ROUND_TRIP, RAW_DIRECT, "median")
    r.add_budget(ROUND_TRIP, "p99", ROUND_TRIP_BUDGET_US)
    if result.clock is not None:
        r.notes.append(
            clock_line("sim", result.clock, result.clock_same_machine_ns) + f" ({result.clock_lost} of the exchanges unanswered)"
        )
    r.notes.append(
        f"interpreter switch interval in the measuring process (the runtime's side): {result.switch_interval_s * 1e3:.3g} ms"
        + (" (the control loop's, as its process runs)" if result.loop_switch_interval else " (Python's, not the control loop's)")
        + "; the driver process keeps its own"
    )
    r.notes.append(f"payloads: commands {result.command_bytes} B per tick (5 messages), state {result.state_bytes} B")
    r.notes.append(f"lost round trips: ours {result.lost}, raw {result.raw_lost}, raw with direct callbacks {result.raw_direct_lost}")
    if result.secured_rtt_us is not None and result.routed_rtt_us is not None:
        figure(ROUTED_ROUND_TRIP, result.routed_rtt_us, baseline=True)  # the same hop without the security: its baseline
        figure(SECURED_ROUND_TRIP, result.secured_rtt_us)
        r.add_ratio(SECURED_ROUND_TRIP, ROUTED_ROUND_TRIP, "median")
        r.ratios[f"{SECURED_ROUND_TRIP}/{ROUND_TRIP}"] = float(np.median(result.secured_rtt_us) / np.median(result.rtt_us))
        direct, routed, secured = (Figure.of(a, "us") for a in (result.rtt_us, result.routed_rtt_us, result.secured_rtt_us))
        r.notes.append(
            f"clean vs secured side by side (median / p99 us): direct peers {direct.median:.0f} / {direct.p99:.0f}, "
            f"through a tcp router {routed.median:.0f} / {routed.p99:.0f}, "
            f"through the secured router {secured.median:.0f} / {secured.p99:.0f} "
            f"(lost: routed {result.routed_lost}, secured {result.secured_lost}); router, driver and runtime in three processes"
        )
    if result.backend_calls is not None:
        from teleop_rt.measure.backend_calls import add_backend_call_figures

        add_backend_call_figures(r, result.backend_calls, raw_samples)
    n_rt = result.rtt_us.size
    r.notes.append(
        f"message rates in the round-trip run: {n_rt} ticks -> {5 * n_rt} commands and {n_rt} on-command states (one per tick seq) plus the 250 Hz periodic ones"
    )
    return r


@dataclass
class ZenohNetemRun:
    """The bench result and what the link did."""

    result: ZenohBenchResult
    upstream: LinkImpairment
    downstream: LinkImpairment
    proxy_summaries: list[str] = field(default_factory=list)


def _drain_s(*links: LinkImpairment) -> float:
    """How long the proxy may still hold a chunk after the last one arrived (bounded)."""

    def worst_ms(link: LinkImpairment) -> float:
        stall = link.rto_ms if (link.loss > 0 or (link.burst_enter > 0 and link.burst_loss > 0)) else 0.0
        return link.delay_ms + 4 * link.jitter_ms + (link.burst_delay_ms if link.burst_enter > 0 else 0.0) + stall

    return min(DRAIN_MAX_S, 0.05 + max(worst_ms(link) for link in links) / 1e3)


def netem_port_proxy(upstream: LinkImpairment, downstream: LinkImpairment, seed: int = 0, summaries: list[str] | None = None) -> PortProxy:
    """A ``driver port -> context yielding the proxy's port`` for :func:`~teleop_rt.measure.zenoh_bench.run_zenoh_bench`.

    Each use starts a loopback :class:`NetemProxy` (``upstream`` = runtime -> driver) on a free
    port and stops it on exit, appending its counters line to ``summaries``.
    """

    def proxy(target_port: int) -> AbstractContextManager[int]:
        @contextmanager
        def run() -> Iterator[int]:
            config = NetemConfig(
                listen_port=0, target_port=target_port, upstream=upstream, downstream=downstream, duration_s=PROXY_DURATION_S, seed=seed
            )
            p = NetemProxy(config)
            port = p.start()
            try:
                yield port
            finally:
                # The runtime's session is closed by now: give the proxy the time to forward what it
                # holds and close the connection itself (stopping it mid-connection cancels tasks noisily).
                time.sleep(_drain_s(upstream, downstream))
                p.stop()
                if summaries is not None:
                    summaries.append(p.summary())

        return run()

    return proxy


def run_zenoh_netem(config: ZenohBenchConfig, upstream: LinkImpairment, downstream: LinkImpairment, seed: int = 0) -> ZenohNetemRun:
    """The zenoh bench, clean and through a netem proxy with these impairments, in one run.

    Raises:
        RuntimeError: the driver does not start or sends no state (directly or through the proxy).
    """
    from teleop_rt.measure.zenoh_bench import run_zenoh_bench

    summaries: list[str] = []
    result = run_zenoh_bench(config, proxy=netem_port_proxy(upstream, downstream, seed, summaries))
    return ZenohNetemRun(result, upstream, downstream, summaries)


def zenoh_netem_report(run: ZenohNetemRun, samples: dict[str, Any] | None = None) -> StageReport:
    """The clean stage's report plus the impaired round trip, its clean baseline and the ratio.

    ``samples``, when given, receives the raw samples of every figure and baseline by name.
    """
    raw: dict[str, Any] = {} if samples is None else samples
    res = run.result
    report = zenoh_report(res, raw)
    link = f"upstream (runtime -> driver) {run.upstream.describe()}; downstream {run.downstream.describe()}"
    if res.impaired_rtt_us is None or res.impaired_rtt_us.size == 0:
        report.notes.append(f"netem: no round trip came back through the proxy ({link}; {res.impaired_lost} lost)")
        return report
    report.figures[IMPAIRED_ROUND_TRIP] = Figure.of(res.impaired_rtt_us, "us")
    report.baselines[CLEAN_ROUND_TRIP] = Figure.of(res.rtt_us, "us")
    raw[IMPAIRED_ROUND_TRIP] = np.asarray(res.impaired_rtt_us, dtype=np.float64)
    raw[CLEAN_ROUND_TRIP] = np.asarray(res.rtt_us, dtype=np.float64)
    ratio = report.add_ratio(IMPAIRED_ROUND_TRIP, CLEAN_ROUND_TRIP, "median")
    p99_ratio = report.figures[IMPAIRED_ROUND_TRIP].p99 / report.baselines[CLEAN_ROUND_TRIP].p99
    if res.impaired_clock_rtt_us is not None and res.impaired_clock_rtt_us.size:
        report.figures[IMPAIRED_CLOCK_ROUND_TRIP] = Figure.of(res.impaired_clock_rtt_us, "us")
        raw[IMPAIRED_CLOCK_ROUND_TRIP] = np.asarray(res.impaired_clock_rtt_us, dtype=np.float64)
    report.notes.append(
        f"condition of '{IMPAIRED_ROUND_TRIP}': the runtime connects to the driver through teleop-rt netem on loopback, {link}"
    )
    report.notes.append(f"through netem / clean: median x{ratio:.3g}, p99 x{p99_ratio:.3g}; lost through netem {res.impaired_lost}")
    if res.impaired_clock is not None:
        report.notes.append(
            clock_line("sim, through netem", res.impaired_clock, res.impaired_clock_same_machine_ns)
            + f" ({res.impaired_clock_lost} of the exchanges unanswered)"
        )
    report.notes += run.proxy_summaries
    return report


def _cmd_measure_zenoh(args: argparse.Namespace) -> int:
    from teleop_rt.measure.netem import NetemError, impairments_from_args
    from teleop_rt.measure.zenoh_bench import ZenohBenchConfig, run_zenoh_bench

    config = ZenohBenchConfig(
        samples=args.samples,
        port=args.port,
        impaired_samples=args.netem_samples,
        secured=args.secured,
        secured_samples=args.secured_samples,
        call_ticks=args.call_ticks,
        paced_call_ticks=args.paced_call_ticks,
        loop_switch_interval=args.switch_interval == "loop",
    )
    if args.netem:
        try:
            up, down = impairments_from_args(args)
        except NetemError as exc:
            print(f"teleop-rt: error: {exc}", file=sys.stderr)
            return 2
        print(
            f"teleop-rt measure zenoh: {args.samples} round trips through the sim driver, {args.netem_samples} more through netem "
            f"(upstream {up.describe()}, downstream {down.describe()}), then {args.samples} raw ping-pongs",
            file=sys.stderr,
            flush=True,
        )
        report = zenoh_netem_report(run_zenoh_netem(config, up, down, seed=args.seed))
    else:
        print(
            f"teleop-rt measure zenoh: {args.samples} round trips through the sim driver, then {args.samples} raw ping-pongs",
            file=sys.stderr,
            flush=True,
        )
        report = zenoh_report(run_zenoh_bench(config))
    report.print()
    if args.json:
        report.write_json(args.json)
        print(f"wrote {args.json}")
    return 0


def register(measure_stages: Any) -> argparse.ArgumentParser:
    """Add ``zenoh`` to the ``measure`` stage sub-parsers; returns its parser."""
    from teleop_rt.measure.netem import add_impairment_flags  # the same flags as netem and measure all

    z = measure_stages.add_parser(
        "zenoh", help="command -> state round trip over Zenoh on loopback vs. a raw zenoh ping-pong (--netem: also through a degraded link)"
    )
    z.add_argument(
        "--samples", type=int_in(1, 1_000_000, "a number of round trips"), default=2000, help="round trips per figure (default 2000)"
    )
    z.add_argument("--port", type=int_in(0, 65535, "a port number"), default=0, help="loopback port of the driver (default: a free one)")
    z.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")
    z.add_argument(
        "--netem",
        action="store_true",
        help="also measure with the runtime connected through a netem proxy on loopback (the flags below), beside the clean run",
    )
    z.add_argument(
        "--netem-samples",
        type=int_in(1, 100_000, "a number of round trips"),
        default=200,
        help="round trips through netem (default 200; each takes at least twice --delay-ms)",
    )
    z.add_argument("--seed", type=int, default=0, help="seed of the netem draws")
    z.add_argument(
        "--secured",
        action="store_true",
        help="also through a router process: plain tcp, then TLS + user/password + ACL (config/zenoh/secure-*.json5, throwaway certificates; needs openssl)",
    )
    z.add_argument(
        "--secured-samples",
        type=int_in(1, 1_000_000, "a number of round trips"),
        default=1000,
        help="round trips per router run (default 1000)",
    )
    z.add_argument(
        "--call-ticks",
        type=int_in(0, 1_000_000, "a number of ticks"),
        default=2000,
        help="ticks of the backend's loop-side calls (health, send_command, command_ack) back to back, per implementation (default 2000; 0: none)",
    )
    z.add_argument(
        "--paced-call-ticks",
        type=int_in(0, 100_000, "a number of ticks"),
        default=500,
        help="the same calls paced like the loop (a 1/120 s sleep before each tick), per implementation (default 500, ~8 s; 0: none)",
    )
    z.add_argument(
        "--switch-interval",
        choices=("loop", "python"),
        default="loop",
        help="interpreter switch interval of the measuring process: the control loop's 0.2 ms, as the loop's process runs "
        "(default), or Python's own 5 ms",
    )
    add_impairment_flags(z)
    z.set_defaults(func=_cmd_measure_zenoh, delay_ms=40.0, jitter_ms=10.0, loss=0.01)  # as measure all --netem
    return z


__all__ = [
    "CLEAN_ROUND_TRIP",
    "CLOCK_ROUND_TRIP",
    "IMPAIRED_CLOCK_ROUND_TRIP",
    "IMPAIRED_ROUND_TRIP",
    "RAW_DIRECT",
    "ROUND_TRIP",
    "ROUTED_ROUND_TRIP",
    "SECURED_ROUND_TRIP",
    "ZenohNetemRun",
    "netem_port_proxy",
    "register",
    "run_zenoh_netem",
    "zenoh_netem_report",
    "zenoh_report",
]
