"""The ``teleop-rt`` command line: builds objects from configuration and runs them."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Sequence

log = logging.getLogger("teleop_rt")


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value <= 0 or value > 10_000_000:
        raise argparse.ArgumentTypeError(f"expected an integer in [1, 10000000], got {value}")
    return value


def _cmd_measure_ik(args: argparse.Namespace) -> int:
    from kinematics.description import load_description
    from teleop_rt.measure.ik_stage import IKBenchConfig, run_ik_stage

    description = load_description(args.robot)
    report = run_ik_stage(description, IKBenchConfig(ticks=args.ticks, seed=args.seed))
    report.print()
    if args.json:
        report.write_json(args.json)
        print(f"wrote {args.json}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every ``teleop-rt`` subcommand."""
    parser = argparse.ArgumentParser(prog="teleop-rt", description="Real-time teleoperation runtime for an expressive bimanual robot.")
    parser.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    sub = parser.add_subparsers(dest="command", required=True)

    measure = sub.add_parser("measure", help="benchmarks: figures beside a naive baseline measured in the same run")
    stages = measure.add_subparsers(dest="stage", required=True)
    ik = stages.add_parser("ik", help="whole-body IK and smoothing cost vs. a two-arm DLS baseline")
    ik.add_argument("--ticks", type=_positive_int, default=3000, help="length of the target stream (default 3000 = 25 s at 120 Hz)")
    ik.add_argument("--seed", type=int, default=0, help="seed of the synthetic target stream")
    ik.add_argument("--robot", type=Path, default=None, help="robot description TOML (default: the bundled robot)")
    ik.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")
    ik.set_defaults(func=_cmd_measure_ik)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``teleop-rt`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from kinematics.errors import KinematicsError

    try:
        return int(args.func(args))
    except KinematicsError as exc:
        print(f"teleop-rt: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
