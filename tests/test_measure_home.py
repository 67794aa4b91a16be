"""Every benchmark lives in teleop_rt/measure: the stages register in one place, and the parts' own CLIs load
without the runtime (the layering lint-imports checks statically, here at run time in a fresh interpreter)."""

from __future__ import annotations

import argparse
import subprocess
import sys

from teleop_rt.cli import build_parser

STAGES = [
    "ik",
    "loop",
    "video",
    "zenoh",
    "policy",
    "mood-switch",
    "all",
    "chain",
    "fuzz",
    "reliability",
    "recording",
    "check",
    "webxr",
    "policy-process",
]


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    actions = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    assert len(actions) == 1
    return dict(actions[0].choices)


def test_every_measure_stage_is_registered_once_in_order() -> None:
    top = _subparsers(build_parser())
    assert list(_subparsers(top["measure"])) == STAGES
    assert "netem" in top and "driver" in top and "train" in top
    # the parts' commands keep their benchmarks out: no measure under driver, train has no stage
    assert "measure" not in _subparsers(top["driver"])


def test_the_parts_command_lines_load_without_teleop_rt() -> None:
    code = (
        "import sys\n"
        "import drivers.cli, video.streamer, video.service, policy.flow.cli, kinematics.support.cli_args, kinematics.support.samples\n"
        "drivers.cli.register(__import__('argparse').ArgumentParser().add_subparsers())\n"
        "policy.flow.cli.register(__import__('argparse').ArgumentParser().add_subparsers())\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] == 'teleop_rt')\n"
        "print(bad)\n"
        "sys.exit(1 if bad else 0)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_python_m_drivers_has_no_benchmark_left() -> None:
    proc = subprocess.run([sys.executable, "-m", "drivers", "measure", "zenoh"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2 and "invalid choice: 'measure'" in proc.stderr
