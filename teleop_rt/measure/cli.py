"""``teleop-rt measure <stage>``: every benchmark stage registered in one place.

``teleop_rt/cli.py`` calls :func:`register` once; each stage module adds its
own sub-parser (``register(stages)``) and runs its benchmark only when the
stage is chosen. A command line that names its stage builds (and imports) that
stage alone; the stages appear in ``teleop-rt measure --help`` in the order of
:data:`STAGES`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from kinematics.support.cli_args import float_in, int_in, seed

if TYPE_CHECKING:
    from teleop_rt.measure.loop_stage import LoopBenchConfig


def _cmd_measure_ik(args: argparse.Namespace) -> int:
    from kinematics.description import load_description
    from teleop_rt.measure.ik_stage import IKBenchConfig, run_ik_stage

    description = load_description(args.robot)
    if args.paced_ticks:
        print(
            f"teleop-rt measure ik: back-to-back, then 3 solvers paced at 120 Hz for {args.paced_ticks} ticks each "
            f"(~{3 * args.paced_ticks / 120:.0f} s)",
            file=sys.stderr,
            flush=True,
        )
    config = IKBenchConfig(ticks=args.ticks, seed=args.seed, paced_ticks=args.paced_ticks, realtime=args.realtime)
    report = run_ik_stage(description, config)
    report.print()
    if args.json:
        report.write_json(args.json)
        print(f"wrote {args.json}")
    return 0


def _cmd_measure_loop(args: argparse.Namespace) -> int:
    from teleop_rt.measure.loop_stage import LoopBenchConfig, budget_summary, default_png_path, run_loop_stage, write_histogram

    config = LoopBenchConfig(
        duration_s=args.duration,
        render=args.render,
        realtime=args.realtime,
        seed=args.seed,
        robot=args.robot,
        backend=args.backend,
        ik_probe_ticks=args.ik_probe_ticks,
    )
    if args.link_process:
        from dataclasses import replace

        config = replace(config, link_process=True)
    if args.panel:
        return _measure_panel_cost(args, config)
    print(
        f"teleop-rt measure loop: {args.duration:g} s of our loop, then {args.duration:g} s of the naive time.sleep loop "
        f"(backend {args.backend}, render {'on' if args.render else 'off'}, realtime {'on' if args.realtime else 'off'})",
        file=sys.stderr,
        flush=True,
    )
    try:
        result = run_loop_stage(config)
    except RuntimeError as exc:  # the operator never got through, or the loop died: say so, no traceback
        print(f"teleop-rt: error: {exc}", file=sys.stderr)
        return 1
    report = result.report
    report.print()
    if args.json:
        report.write_json(args.json)
        print(f"wrote {args.json}")
    png = args.png or default_png_path(args.json)
    write_histogram(result, png)
    print(f"wrote {png}")
    print(budget_summary(report))
    return 0


def _measure_panel_cost(args: argparse.Namespace, config: LoopBenchConfig) -> int:
    """``measure loop --panel``: the loop with serve's status panel off, on (drawing into a pty), off again."""
    from teleop_rt.measure.panel_cost import cost_lines, run_panel_cost, write_json

    print(f"teleop-rt measure loop --panel: three runs of {2 * args.duration:g} s (panel off, on, off again)", file=sys.stderr, flush=True)
    try:
        rows = run_panel_cost(config)
    except RuntimeError as exc:
        print(f"teleop-rt: error: {exc}", file=sys.stderr)
        return 1
    print("\n".join(cost_lines(rows)))
    if args.json:
        write_json(rows, args.json)
        print(f"wrote {args.json}")
    return 0


def _add_ik(stages: Any) -> None:
    from teleop_rt.measure.paced import MAX_PACED_TICKS

    ik = stages.add_parser("ik", help="whole-body IK and smoothing cost vs. a two-arm DLS baseline")
    ik.add_argument(
        "--ticks",
        type=int_in(1, 10_000_000, "a number of ticks"),
        default=3000,
        help="length of the target stream (default 3000 = 25 s at 120 Hz)",
    )
    ik.add_argument(
        "--paced-ticks",
        type=int_in(0, MAX_PACED_TICKS, "a number of ticks"),
        default=1200,
        help="calls per solver paced at 120 Hz, as the loop calls them (cold caches): the *_paced figures "
        "(default 1200 = 10 s each, three solvers; 0: back-to-back only)",
    )
    ik.add_argument(
        "--realtime",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="the paced runs on a thread with the loop's SCHED_FIFO and locked memory where permitted (default on)",
    )
    ik.add_argument("--seed", type=int, default=0, help="seed of the synthetic target stream")
    ik.add_argument("--robot", type=Path, default=None, help="robot description TOML (default: the bundled robot)")
    ik.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")
    ik.set_defaults(func=_cmd_measure_ik)


def _add_loop(stages: Any) -> None:
    from teleop_rt.measure.loop_stage import MAX_DURATION_S, MIN_DURATION_S
    from teleop_rt.measure.paced import MAX_PACED_TICKS

    loop = stages.add_parser("loop", help="loop wake-up error, overruns, drift and tick cost in the running runtime vs. a naive sleep loop")
    loop.add_argument(
        "--duration",
        type=float_in(MIN_DURATION_S, MAX_DURATION_S, "a number of seconds"),
        default=30.0,
        help="seconds each phase runs, ours then the naive baseline: the run takes twice this (default 30; 600: the 10-min drift check)",
    )
    loop.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")
    loop.add_argument("--png", type=Path, default=None, help="histogram PNG (default: next to --json, else out/measure_loop.png)")
    loop.add_argument(
        "--render", action=argparse.BooleanOptionalAction, default=True, help="the stand-in renders its head camera at 30 fps (default on)"
    )
    loop.add_argument(
        "--realtime",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="SCHED_FIFO and locked memory for the loop thread where permitted (warns where not; default on)",
    )
    loop.add_argument("--seed", type=seed, default=0, help="seed of the mouse's path")
    loop.add_argument(
        "--backend",
        choices=["sim", "zenoh"],
        default="sim",
        help="sim: the stand-in steps and renders in this process; zenoh: in its own process (driver sim) over Zenoh (default sim)",
    )
    loop.add_argument("--robot", type=Path, default=None, help="robot description TOML (default: the bundled robot)")
    loop.add_argument(
        "--link-process",
        action=argparse.BooleanOptionalAction,
        default=False,
        help="the operator link in its own process (teleop_rt.link_process) instead of threads of the loop's (default off)",
    )
    loop.add_argument(
        "--ik-probe-ticks",
        type=int_in(0, MAX_PACED_TICKS, "a number of ticks"),
        default=None,
        help="whole-body IK solves paced at 120 Hz alone before the phases: the tick goal's IK-alone figure "
        "(default min(600, 120 x --duration); 0: none)",
    )
    loop.add_argument(
        "--panel",
        action="store_true",
        help="the cost of serve's status panel: three runs, panel off / on (drawing into a pseudo-terminal) / off again",
    )
    loop.set_defaults(func=_cmd_measure_loop)


# Each stage's module (imported only when the stage is built: they import the runtime, the link, zenoh, OpenCV).
STAGE_MODULES: dict[str, str] = {
    "video": "teleop_rt.measure.video_stage",
    "zenoh": "teleop_rt.measure.zenoh_stage",
    "policy": "teleop_rt.measure.policy_stage",
    "mood-switch": "teleop_rt.measure.mood_switch",
    "all": "teleop_rt.measure.suite",
    "chain": "teleop_rt.measure.chain_stage",
    "fuzz": "teleop_rt.measure.fuzz",
    "reliability": "teleop_rt.measure.reliability",
    "recording": "teleop_rt.measure.recording_stage",
    "check": "teleop_rt.measure.check_stage",
    "webxr": "teleop_rt.webxr.measure",
    "policy-process": "teleop_rt.measure.policy_process_stage",
}
STAGES: tuple[str, ...] = ("ik", "loop", *STAGE_MODULES)  # the order of ``teleop-rt measure --help``


def register(subparsers: Any, only: str | None = None) -> Any:
    """Add ``measure`` and its stages to the ``teleop-rt`` subcommands; returns the stages' sub-parsers action.

    ``only``: a stage's name builds that stage alone (the command line names it, so nothing else is imported);
    None or an unknown name builds every stage (``--help``, and argparse's list of choices in its error).
    """
    import importlib

    measure = subparsers.add_parser("measure", help="benchmarks: figures beside a naive baseline measured in the same run")
    stages = measure.add_subparsers(dest="stage", required=True)
    for name in (only,) if only in STAGES else STAGES:
        if name == "ik":
            _add_ik(stages)
        elif name == "loop":
            _add_loop(stages)
        else:
            importlib.import_module(STAGE_MODULES[name]).register(stages)
    return stages


__all__ = ["STAGES", "register"]
