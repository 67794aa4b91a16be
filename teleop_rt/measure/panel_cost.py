"""``teleop-rt measure loop --panel``: what ``serve``'s live status panel costs the loop.

Three ``measure loop`` runs in one invocation, each the whole benchmark (ours, then the naive loop) against its
own live runtime and built-in operator: panel off, panel on, panel off again. With the panel on,
:class:`teleop_rt.panel.StatusPanel` draws into a pseudo-terminal exactly as ``serve`` draws on the operator's
terminal (rich's refresh thread, 4 redraws a second, in the loop's process); a thread drains the terminal's other
end so the panel never blocks on a full buffer. The two panel-off runs give the run-to-run noise the panel-on run
is judged against: tick compute p99, overruns and the wake-up error p99 of our loop.
"""

from __future__ import annotations

import json
import os
import pty
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from teleop_rt.measure.loop_stage import LoopBenchConfig, LoopBenchResult, run_loop_stage


@contextmanager
def panel_on_a_pty(runtime: Any) -> Iterator[None]:
    """``serve``'s live panel for ``runtime``, drawn into a pseudo-terminal whose output is read and dropped."""
    from teleop_rt.panel import StatusPanel

    master, slave = pty.openpty()
    stream = os.fdopen(slave, "w", encoding="utf-8", buffering=1)
    done = threading.Event()

    def drain() -> None:
        while not done.is_set():
            try:
                if not os.read(master, 65536):
                    return
            except OSError:  # the other end closed
                return

    reader = threading.Thread(target=drain, name="panel-cost-drain", daemon=True)
    reader.start()
    panel = StatusPanel(runtime, "teleop-rt serve (measure loop --panel)", terminal=True, stream=stream)
    try:
        with panel:
            yield
    finally:
        done.set()
        stream.close()  # the slave: the drain's read ends
        reader.join(5.0)
        os.close(master)


@dataclass(frozen=True)
class PanelCostRow:
    """Our loop's figures of one run."""

    run: str
    tick_p99_us: float
    tick_median_us: float
    overruns: int
    overrun_percent: float
    wake_p99_us: float
    achieved_rate_hz: float

    @classmethod
    def of(cls, run: str, result: LoopBenchResult) -> PanelCostRow:
        f = result.report.figures
        return cls(
            run,
            f["tick_compute"].p99,
            f["tick_compute"].median,
            result.ours.overruns,
            f["overrun_percent"].max,
            f["wake_error"].p99,
            result.ours.achieved_rate_hz,
        )


def run_panel_cost(config: LoopBenchConfig) -> list[PanelCostRow]:
    """Panel off, on, off again: one full ``measure loop`` run each (machine floor and IK alone probed once, before the first)."""
    rows = [PanelCostRow.of("panel off", run_loop_stage(config))]
    later = replace(config, floor_s=0, ik_probe_ticks=0)
    rows.append(PanelCostRow.of("panel on (pty)", run_loop_stage(later, observer=panel_on_a_pty)))
    rows.append(PanelCostRow.of("panel off again", run_loop_stage(later)))
    return rows


def cost_lines(rows: list[PanelCostRow]) -> list[str]:
    """The comparison as a small table, the noise (the two panel-off runs' difference) last."""
    out = [f"{'run':16} {'tick median':>12} {'tick p99':>10} {'overruns':>9} {'overrun %':>10} {'wake p99':>10} {'rate':>9}"]
    for r in rows:
        out.append(
            f"{r.run:16} {r.tick_median_us:9.1f} us {r.tick_p99_us:7.1f} us {r.overruns:9d} {r.overrun_percent:9.3f}% {r.wake_p99_us:7.1f} us {r.achieved_rate_hz:6.2f} Hz"
        )
    off = [r for r in rows if r.run.startswith("panel off")]
    on = next(r for r in rows if r.run.startswith("panel on"))
    if len(off) == 2:
        noise = abs(off[0].tick_p99_us - off[1].tick_p99_us)
        worst_off = max(r.tick_p99_us for r in off)
        out.append(
            f"tick p99 with the panel {on.tick_p99_us:.1f} us vs {off[0].tick_p99_us:.1f} / {off[1].tick_p99_us:.1f} us without "
            f"(run-to-run difference {noise:.1f} us): {'within' if on.tick_p99_us <= worst_off + noise else 'beyond'} the noise"
        )
    return out


def write_json(rows: list[PanelCostRow], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"stage": "loop_panel_cost", "runs": [r.__dict__ for r in rows]}, indent=2) + "\n")
