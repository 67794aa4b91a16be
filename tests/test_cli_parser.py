"""The ``teleop-rt`` parser builds only the command a line names, and parses that line as the whole parser does."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

import pytest

from teleop_rt.cli import COMMANDS, build_parser, named_command
from teleop_rt.measure.cli import STAGES
from tests.helpers import REPO_ROOT, run_cli

LINES = [
    ["demo"],
    ["--log-level", "WARNING", "demo", "--duration", "3", "--no-video", "--operator-rate", "60"],
    ["serve", "--token", "x", "--port", "0", "--child-restarts", "0"],
    ["autonomous", "--mood", "happy", "--no-mood-zenoh"],
    ["measure", "ik", "--ticks", "10", "--paced-ticks", "0"],
    ["measure", "loop", "--duration", "2", "--backend", "zenoh"],
    ["measure", "all", "--out", "somewhere", "--stages", "ik", "--quick", "--quiet"],
    ["measure", "zenoh", "--netem", "--delay-ms", "5"],
    ["dataset", "info", "somewhere"],
    ["driver", "sim"],
    ["train", "somewhere", "--out", "elsewhere", "--max-steps", "3"],
    ["evaluate", "--rollouts", "1", "--quiet"],
    ["check", "--config", "robot.toml"],
    ["netem", "--listen", "20001", "--target", "20002"],
]


def _parsed(parser: argparse.ArgumentParser, line: list[str]) -> dict[str, object]:
    """The parsed line, a parser a command keeps for itself (its own error messages) by its name."""
    return {k: (v.prog if isinstance(v, argparse.ArgumentParser) else v) for k, v in vars(parser.parse_args(line)).items()}


@pytest.mark.parametrize("line", LINES, ids=lambda line: " ".join(line))
def test_the_named_command_alone_parses_as_the_whole_parser_does(line: list[str]) -> None:
    assert _parsed(build_parser(line), line) == _parsed(build_parser(), line)


def test_the_command_named_in_a_line() -> None:
    assert named_command(["demo", "--duration", "3"]) == ("demo", None)
    assert named_command(["--log-level", "DEBUG", "measure", "chain", "--json", "x"]) == ("measure", "chain")
    assert named_command(["measure"]) == ("measure", None)
    assert named_command(["--help", "demo"]) == (None, None)  # help before a command: the whole list
    assert named_command(["no-such-command"]) == (None, None)
    assert named_command([]) == (None, None)
    assert set(COMMANDS) == set(build_parser()._subparsers._group_actions[0].choices)  # type: ignore[union-attr]
    stages = build_parser(["measure"])._subparsers._group_actions[0].choices["measure"]  # type: ignore[union-attr]
    assert list(stages._subparsers._group_actions[0].choices) == list(STAGES)


def test_a_named_command_imports_nothing_heavy() -> None:
    # Fresh interpreters: what building one command's parser loads. The whole parser loads the runtime, the operator
    # link, zenoh and OpenCV: ~1 s of CPU on every invocation, a bad flag's refusal included.
    heavy = ("teleop_rt.runtime", "teleop_rt.operator", "zenoh", "cv2", "torch", "mujoco", "websockets")
    for line, allowed in ((["demo"], ()), (["train", "x"], ()), (["dataset", "info", "x"], ()), (["measure", "ik"], ("zenoh", "cv2"))):
        code = (
            "import json, sys\n"
            "from teleop_rt.cli import build_parser\n"
            f"build_parser({line!r})\n"
            f"print(json.dumps([m for m in {heavy!r} if m in sys.modules]))\n"
        )
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO_ROOT, timeout=300)
        assert proc.returncode == 0, proc.stderr
        loaded = set(json.loads(proc.stdout))
        assert loaded <= set(allowed), (line, loaded)  # `measure ik` needs the drivers' realtime settings


def test_an_unknown_command_or_stage_lists_every_choice() -> None:
    for line, listed in ((["nonsense"], COMMANDS), (["measure", "nonsense"], STAGES)):
        proc = run_cli(*line)
        assert proc.returncode == 2
        assert "invalid choice: 'nonsense'" in proc.stderr
        assert all(name in proc.stderr for name in listed), proc.stderr
