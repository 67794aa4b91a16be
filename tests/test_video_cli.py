"""``teleop-rt measure video``: the subcommand registers, runs one short real benchmark and writes the stable JSON shape."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import pytest

from teleop_rt.cli import main
from teleop_rt.measure.video_stage import register

FIGURE_KEYS = {"unit", "median", "p99", "max", "n"}


def test_registers_on_a_measure_subparser() -> None:
    parser = argparse.ArgumentParser()
    stages = parser.add_subparsers(dest="stage", required=True)
    register(stages)
    args = parser.parse_args(["video", "--duration", "2", "--rate", "20", "--quality", "70", "--reproject", "--json", "x.json"])
    assert (args.duration, args.rate, args.quality, args.reproject, args.json) == (2.0, 20.0, 70, True, Path("x.json"))
    assert callable(args.func)


@pytest.mark.parametrize("flags", [["--duration", "0"], ["--duration", "nan"], ["--quality", "101"], ["--rate", "abc"]])
def test_bad_flags_exit_2_with_a_clear_error(flags, capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["measure", "video", *flags])
    assert exc.value.code == 2
    assert "error" in capsys.readouterr().err


def test_one_short_run_writes_figures_baselines_ratios_and_budgets(tmp_path: Path) -> None:
    out = tmp_path / "video.json"
    proc = subprocess.run(
        [sys.executable, "-m", "teleop_rt", "--log-level", "WARNING", "measure", "video", "--duration", "1", "--json", str(out)],
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())
    assert set(data) == {"stage", "machine", "figures", "baselines", "ratios", "budgets"}
    assert data["stage"] == "video"
    for name in (
        "capture_to_socket_640x480",
        "capture_to_socket_1280x720",
        "achieved_fps_640x480",
        "cpu_per_frame_640x480",
        "screen_residual",
    ):
        assert set(data["figures"][name]) == FIGURE_KEYS, name
        assert data["figures"][name]["n"] > 0
    assert set(data["baselines"]) >= {"head_locked_error", "naive_capture_to_socket_640x480"}
    assert "screen_residual/head_locked_error" in data["ratios"]
    for key, limit in (("capture_to_socket_640x480.p99", 12.0), ("screen_residual.rms", 0.5)):
        b = data["budgets"][key]
        assert b["limit"] == limit and b["holds"] == (b["value"] < b["limit"])
    fig = data["figures"]["capture_to_socket_640x480"]
    assert 0 < fig["median"] <= fig["p99"] <= fig["max"]
