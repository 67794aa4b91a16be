"""``teleop-rt measure zenoh --netem``: the Zenoh round trip through the netem proxy, beside the clean one.

The driver (the sim stand-in, its own process) listens on ``tcp/127.0.0.1:A``;
a :class:`~teleop_rt.measure.netem.NetemProxy` listens on ``P`` and forwards to ``A``;
the runtime-side session of the impaired run connects to ``P`` only
(multicast scouting off, no listen endpoint of its own), so every byte
between the two sessions crosses the proxy. The clean run (a first backend
straight to ``A``) and the impaired run use the same driver process, in the
same invocation.

The wiring is here, on the teleop_rt side, because the proxy is teleop_rt's:
:func:`drivers.measure.run_zenoh_bench` only takes a ``proxy`` callable
(``driver port -> context yielding the port to connect to``) and never
imports teleop_rt.

Report (:class:`~teleop_rt.measure.report.StageReport`, stage ``zenoh``):
the clean stage's figures, plus the round trip through netem as a figure
with the clean round trip of the same run as its baseline and their median
ratio; the clock offset through netem in the notes (with symmetric delay it
still contains 0, with an uncertainty of about the added one-way delay).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from drivers.measure import PortProxy, ZenohBenchConfig, ZenohBenchResult, run_zenoh_bench
from teleop_rt.measure.report import Figure, StageReport
from teleop_rt.measure.netem import LinkImpairment, NetemConfig, NetemProxy

IMPAIRED_ROUND_TRIP = "command->state round trip through netem"
CLEAN_ROUND_TRIP = "command->state round trip, clean loopback (same run)"
IMPAIRED_CLOCK_ROUND_TRIP = "clock exchange round trip through netem"
PROXY_DURATION_S = 3600.0  # the proxy's own bound; it is stopped as soon as the impaired run ends
DRAIN_MAX_S = 3.0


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
    """A ``driver port -> context yielding the proxy's port`` for :func:`drivers.measure.run_zenoh_bench`.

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
    summaries: list[str] = []
    result = run_zenoh_bench(config, proxy=netem_port_proxy(upstream, downstream, seed, summaries))
    return ZenohNetemRun(result, upstream, downstream, summaries)


def zenoh_netem_report(run: ZenohNetemRun, samples: dict[str, Any] | None = None) -> StageReport:
    """The clean stage's report plus the impaired round trip, its clean baseline and the ratio.

    ``samples``, when given, receives the raw samples of every figure and baseline by name.
    """
    from drivers.cli import clock_line, zenoh_report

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
    report.notes.append(f"condition of '{IMPAIRED_ROUND_TRIP}': the runtime connects to the driver through teleop-rt netem on loopback, {link}")
    report.notes.append(f"through netem / clean: median x{ratio:.3g}, p99 x{p99_ratio:.3g}; lost through netem {res.impaired_lost}")
    if res.impaired_clock is not None:
        report.notes.append(clock_line("sim, through netem", res.impaired_clock) + f" ({res.impaired_clock_lost} of the exchanges unanswered)")
    report.notes += run.proxy_summaries
    return report


__all__ = [
    "CLEAN_ROUND_TRIP",
    "IMPAIRED_CLOCK_ROUND_TRIP",
    "IMPAIRED_ROUND_TRIP",
    "ZenohNetemRun",
    "netem_port_proxy",
    "run_zenoh_netem",
    "zenoh_netem_report",
]
