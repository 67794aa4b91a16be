"""`teleop-rt measure ik` as a user runs it: a subprocess, real figures, the JSON shape."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from teleop_rt.measure.report import Figure, StageReport

FIGURE_KEYS = {"unit", "median", "p99", "max", "n"}


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "teleop_rt", *args], capture_output=True, text=True, timeout=300)


def test_measure_ik_writes_the_stable_json_shape(tmp_path: Path) -> None:
    out = tmp_path / "figures" / "ik.json"
    proc = run_cli("measure", "ik", "--ticks", "240", "--paced-ticks", "30", "--no-realtime", "--json", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "ik_self_collision" in proc.stdout and "budget" in proc.stdout
    data = json.loads(out.read_text())
    assert set(data) == {"stage", "machine", "figures", "baselines", "ratios", "budgets"}
    assert data["stage"] == "ik"
    for name in ("ik_self_collision", "ik_no_self_collision", "smoother_update", "ik_self_collision_hand_error"):
        assert set(data["figures"][name]) == FIGURE_KEYS
        assert data["figures"][name]["n"] == 240 - 60
    assert set(data["baselines"]["dls_two_arms"]) == FIGURE_KEYS
    assert "ik_self_collision/dls_two_arms" in data["ratios"]
    budget = data["budgets"]["ik_self_collision.p99"]
    assert budget["limit"] == 300.0 and isinstance(budget["holds"], bool)
    assert budget["holds"] == (budget["value"] < budget["limit"])
    # Real measurements, not placeholders: positive, ordered statistics.
    fig = data["figures"]["ik_self_collision"]
    assert 0 < fig["median"] <= fig["p99"] <= fig["max"]
    # The same solvers paced at 120 Hz as the loop calls them (30 calls, the first 12 discarded), beside back-to-back.
    paced = {"figures": ("ik_self_collision_paced", "smoother_update_paced"), "baselines": ("dls_two_arms_paced",)}
    for group, names in paced.items():
        for name in names:
            fig = data[group][name]
            assert fig["n"] == 30 - 12, name
            assert 0 < fig["median"] <= fig["p99"] <= fig["max"] < math.inf, name
    for ratio in ("ik_self_collision_paced/ik_self_collision", "smoother_update_paced/smoother_update", "dls_two_arms_paced/dls_two_arms"):
        assert 0 < data["ratios"][ratio] < math.inf, ratio
    assert "ratio ik_self_collision_paced/ik_self_collision:" in proc.stdout
    assert "cold" in proc.stdout and "x back-to-back" in proc.stdout  # the note says what the ratio is and why


def test_measure_ik_without_paced_runs(tmp_path: Path) -> None:
    out = tmp_path / "ik.json"
    proc = run_cli("measure", "ik", "--ticks", "30", "--paced-ticks", "0", "--json", str(out))
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())
    assert "ik_self_collision" in data["figures"]
    assert not [k for k in (*data["figures"], *data["baselines"], *data["ratios"]) if "paced" in k]


BAD_FLAGS = [["--ticks", "-5"], ["--ticks", "abc"], ["--ticks", "99999999999"], ["--robot", "/nonexistent.toml"]]
BAD_FLAGS += [["--paced-ticks", v] for v in ("-1", "abc", "1.5", "99999999")]


@pytest.mark.parametrize("args", BAD_FLAGS)
def test_bad_flags_get_a_clear_error(args: list[str]) -> None:
    proc = run_cli("measure", "ik", *args)
    assert proc.returncode == 2, proc.stderr
    assert "error" in proc.stderr.lower()
    assert "Traceback" not in proc.stderr


def test_figure_statistics_are_exact_on_known_samples() -> None:
    fig = Figure.of(range(1, 101), "us")
    assert (fig.median, fig.max, fig.n) == (50.5, 100.0, 100)
    assert fig.p99 == pytest.approx(99.01)
    with pytest.raises(ValueError):
        Figure.of([], "us")
    report = StageReport(stage="x")
    report.figures["a"] = Figure.of([2.0, 2.0], "us")
    report.baselines["b"] = Figure.of([4.0, 4.0], "us")
    assert report.add_ratio("a", "b") == 0.5
    assert report.add_budget("a", "p99", 3.0).holds
    assert not report.add_budget("a", "max", 1.0).holds
