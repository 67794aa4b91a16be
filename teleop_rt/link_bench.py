"""Benchmark: ``teleop-rt demo`` (or ``measure loop``) with the operator link in its own process against the link in the loop's process.

``python -m teleop_rt.link_bench --pairs 3 --duration 20`` runs the demo (the README's main job, a fresh process
each run, as a user runs it) ``2 * pairs`` times, interleaved: each pair runs both layouts, the order alternating,
so a change of the machine's load falls on both. It prints, per run, the loop's tick compute (median, p99), the
wake-up error p99, the overruns and the operator arrival -> command latency (the runtime's telemetry window, the
last ~8.5 s), the load average before it, and per pair the ratio link process / in-process. A benchmark, not a
test: nothing is asserted, the figures are what this machine gave while it ran. ``--stage loop`` runs
``teleop-rt measure loop --backend zenoh`` instead (its arrival -> command is over every tick of its phase).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from drivers.testing import REPO_ROOT

LAYOUTS = {"process": "--link-process", "in-process": "--no-link-process"}


def run_once(layout: str, duration_s: float, out: Path, extra: Sequence[str]) -> dict[str, Any]:
    """One ``teleop-rt demo`` with the link ``layout``; its figures (and the load average before it)."""
    load = os.getloadavg()[0]
    cmd = [sys.executable, "-m", "teleop_rt", "--log-level", "WARNING", "demo", "--duration", f"{duration_s:g}", "--out", str(out)]
    done = subprocess.run([*cmd, LAYOUTS[layout], *extra], cwd=REPO_ROOT, capture_output=True, text=True, timeout=duration_s + 300)
    if done.returncode != 0:
        raise RuntimeError(f"demo ({layout}) failed:\n{done.stdout[-2000:]}\n{done.stderr[-2000:]}")
    summary = json.loads((out / "summary.json").read_text())
    f, c = summary["figures"], summary["counts"]
    arrival = c.get("arrival_to_command_ms") or {}
    return {
        "layout": layout,
        "load": load,
        "tick_median_ms": f["tick_us"]["median"] / 1e3,
        "tick_p99_ms": f["tick_us"]["p99"] / 1e3,
        "wake_p99_ms": f["wake_error_us"]["p99"] / 1e3,
        "overrun_percent": c["overrun_percent"],
        "ticks": c["ticks"],
        "arrival_median_ms": arrival.get("median_ms"),
        "arrival_p99_ms": arrival.get("p99_ms"),
        "link_process": c.get("link_process"),
        "holds": c["holds"],
    }


def run_loop_once(layout: str, duration_s: float, out: Path) -> dict[str, Any]:
    """One ``teleop-rt measure loop --backend zenoh`` (the stand-in as its own process) with the link ``layout``."""
    load = os.getloadavg()[0]
    out.mkdir(parents=True, exist_ok=True)
    path = out / "loop.json"
    cmd = [sys.executable, "-m", "teleop_rt", "--log-level", "WARNING", "measure", "loop", "--backend", "zenoh"]
    cmd += ["--duration", f"{duration_s:g}", "--json", str(path), "--png", str(out / "loop.png"), LAYOUTS[layout]]
    done = subprocess.run(cmd, cwd=REPO_ROOT, capture_output=True, text=True, timeout=2 * duration_s + 300)
    if done.returncode != 0:
        raise RuntimeError(f"measure loop ({layout}) failed:\n{done.stdout[-2000:]}\n{done.stderr[-2000:]}")
    f = json.loads(path.read_text())["figures"]

    def ms(name: str, stat: str) -> float | None:
        fig = f.get(name)
        if fig is None:
            return None
        return float(fig[stat]) / {"us": 1e3, "ms": 1.0, "ns": 1e6}.get(fig["unit"], 1.0)

    return {
        "layout": layout,
        "load": load,
        "tick_median_ms": ms("tick_compute", "median"),
        "tick_p99_ms": ms("tick_compute", "p99"),
        "wake_p99_ms": ms("wake_error", "p99"),
        "overrun_percent": float(f["overrun_percent"]["max"]) if "overrun_percent" in f else None,
        "arrival_median_ms": ms("arrival_to_command", "median"),
        "arrival_p99_ms": ms("arrival_to_command", "p99"),
        "link_process": layout == "process",
        "holds": None,
    }


_COLUMNS = ("tick_median_ms", "tick_p99_ms", "wake_p99_ms", "overrun_percent", "arrival_median_ms", "arrival_p99_ms")


def _row(r: dict[str, Any]) -> str:
    cells = " ".join(f"{r[k]:9.3f}" if isinstance(r[k], (int, float)) else f"{'-':>9}" for k in _COLUMNS)
    return f"{r['layout']:11} load {r['load']:5.2f} {cells}" + ("" if r["holds"] is None else f" holds {r['holds']}")


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m teleop_rt.link_bench", description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--pairs", type=int, default=3, help="interleaved pairs (default 3)")
    p.add_argument("--duration", type=float, default=20.0, help="seconds per demo (default 20, the demo's own)")
    p.add_argument("--out", type=Path, default=Path("out/link-bench"), help="where the runs' outputs and results.json go")
    p.add_argument("--no-video", action="store_true", help="pass --no-video to the demo (no composer, no MP4)")
    p.add_argument(
        "--stage",
        choices=["demo", "loop"],
        default="demo",
        help="demo: teleop-rt demo; loop: teleop-rt measure loop --backend zenoh (its --duration per phase, two phases)",
    )
    args = p.parse_args(argv)
    extra = ["--no-video"] if args.no_video else []
    out = args.out.resolve()
    results: list[dict[str, Any]] = []
    print(f"{'':11} {'':10} " + " ".join(f"{k.removesuffix('_ms')[:9]:>9}" for k in _COLUMNS), flush=True)
    for i in range(args.pairs):
        order = ("process", "in-process") if i % 2 == 0 else ("in-process", "process")
        pair = {}
        for layout in order:
            where = out / f"pair{i}-{layout}"
            r = run_once(layout, args.duration, where, extra) if args.stage == "demo" else run_loop_once(layout, args.duration, where)
            results.append(r)
            pair[layout] = r
            print(_row(r), flush=True)
        ratios = {k: pair["process"][k] / pair["in-process"][k] for k in _COLUMNS if pair["process"][k] and pair["in-process"][k]}
        print("  ratio process / in-process: " + ", ".join(f"{k} {v:.2f}" for k, v in ratios.items()), flush=True)
    for layout in LAYOUTS:
        rows = [r for r in results if r["layout"] == layout]
        medians = {k: float(np.median([r[k] for r in rows if r[k] is not None] or [np.nan])) for k in _COLUMNS}
        print(f"median of {layout:11} runs: " + ", ".join(f"{k} {v:.3f}" for k, v in medians.items()), flush=True)
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    print(f"results: {out / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
