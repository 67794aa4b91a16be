"""``teleop-rt measure all``: statistics on known arrays, the report writer on synthetic reports, one cheap real run."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from kinematics.support.samples import percentile, summarise
from teleop_rt.measure.loop_phases import schedule_errors
from teleop_rt.measure.netem import LinkImpairment
from teleop_rt.measure.report import Budget, Figure, StageReport
from teleop_rt.measure.suite_plan import StageRun, SuiteConfig, plan, variant_name
from teleop_rt.measure.suite_report import (
    DESIGN_BUDGETS,
    FLOOR_GOALS,
    budget_rows,
    comparison_rows,
    render_report,
    summary_text,
    write_outputs,
)

MACHINE = {"cpu_model": "test cpu", "cpus": 2, "platform": "test", "python": "3.11"}


def test_stamps_on_a_synthetic_clock_give_back_the_known_delays() -> None:
    # A 120 Hz grid with known lateness per tick: the schedule errors are exactly those delays.
    period = 8_333_333
    late_ns = np.array([0, 1000, 0, 250_000, 5, 0, 0, 120_000, 0, 0], dtype=np.int64)
    starts = np.arange(late_ns.size, dtype=np.int64) * period + late_ns
    err = schedule_errors(starts, period)
    assert np.array_equal(err.grid_error_ns, late_ns)
    assert np.array_equal(err.period_error_ns, np.abs(np.diff(late_ns)))
    s = summarise(err.grid_error_ns / 1e3)
    assert s.max == 250.0 and s.median == 0.0


# -- the report writer on synthetic StageReports --------------------------------------------------


def _synthetic_runs() -> list[StageRun]:
    rng = np.random.default_rng(1)
    ik_samples = rng.normal(150, 10, 500)
    dls = rng.normal(60, 5, 500)
    ik = StageReport("ik")
    ik.figures["ik_self_collision"] = Figure.of(ik_samples, "us")
    ik.baselines["dls_two_arms"] = Figure.of(dls, "us")
    ik.add_ratio("ik_self_collision", "dls_two_arms")
    ik.add_budget("ik_self_collision", "p99", 300.0)
    ik.notes.append("synthetic ik note")
    loop = StageReport("loop")
    loop.figures["wake_error"] = Figure.of([1.0, 2.0, 400.0], "us")  # figures only, no raw samples
    loop.baselines["naive_sleep_overshoot"] = Figure.of([50.0, 60.0, 900.0], "us")
    loop.add_ratio("wake_error", "naive_sleep_overshoot", "p99")
    loop.add_budget("wake_error", "p99", 250.0)  # missed
    loop.budgets["drift.max"] = Budget(limit=250.0, value=1.0)
    return [
        StageRun("ik", ik, {"ik_self_collision": ik_samples, "dls_two_arms": dls}, seconds=1.0),
        StageRun("loop", loop, seconds=2.0),
        StageRun("policy", skipped="skipped: the 'policy' extra (torch) is not installed"),
        StageRun("zenoh", failed="RuntimeError: no joint state from the sim driver"),
    ]


def test_report_has_every_section() -> None:
    runs = _synthetic_runs()
    md = render_report(runs, "quick; idle machine", MACHINE)
    assert md.startswith("# teleop-rt measure all")
    assert "## Budgets (DESIGN.md)" in md
    for text, _, _ in DESIGN_BUDGETS:
        assert text in md  # every DESIGN.md budget has a row, measured or not
    for stage in ("ik", "loop", "policy", "zenoh"):
        assert f"## Stage `{stage}`" in md
    for section in ("### Figures", "### Baselines (naive, same run)", "### Ratios", "### Budgets", "### Notes"):
        assert md.count(section) == 2  # the two stages that ran
    assert "| median | p90 | p99 | p99.9 | max |" in md
    assert "synthetic ik note" in md
    assert "torch" in md and "FAILED: RuntimeError" in md
    # The figure row has the raw-sample p90 and p99.9, its baseline and the ratio beside it.
    row = next(line for line in md.splitlines() if line.startswith("| ik_self_collision |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert (
        cells[7] == "500" and cells[8] == "dls_two_arms" and cells[-1] == f"{runs[0].report.ratios['ik_self_collision/dls_two_arms']:.3g}"
    )
    assert float(cells[3]) == pytest.approx(percentile(runs[0].samples["ik_self_collision"], 90), rel=1e-3)
    # Without raw samples: median / p99 / max only.
    row = next(line for line in md.splitlines() if line.startswith("| wake_error |"))
    assert "| - |" in row


def test_budget_verdicts_and_summary() -> None:
    rows = {t: (v, x) for t, v, x in budget_rows(_synthetic_runs())}
    assert rows[DESIGN_BUDGETS[0][0]][0] == "holds"
    assert rows["loop wake-up error: p99 < 0.25 ms"][0] == "MISSED"
    assert rows["loop: no drift"][0] == "holds"
    assert rows[DESIGN_BUDGETS[8][0]][0] == "not measured" and "torch" in rows[DESIGN_BUDGETS[8][0]][1]
    text = summary_text(_synthetic_runs())
    assert text.startswith("teleop-rt measure all: 2 budgets hold, 1 missed, 9 not measured")  # 7 DESIGN.md rows, 2 floor goals
    assert "stage policy: skipped" in text and "stage zenoh: FAILED" in text


def test_the_floor_goals_have_their_rows_beside_the_design_budgets() -> None:
    runs = _synthetic_runs()
    loop = runs[1].report
    assert loop is not None
    loop.budgets[FLOOR_GOALS[0][2]] = Budget(limit=0.45, value=77.0)  # wake-up p99 against 1.5 x the bare loop's
    loop.budgets[FLOOR_GOALS[1][2]] = Budget(limit=1900.0, value=1500.0)  # tick p99 against IK alone paced + floor
    rows = {t: (v, x) for t, v, x in budget_rows(runs)}
    assert rows[FLOOR_GOALS[0][0]] == ("MISSED", "77 (limit 0.45)")
    assert rows[FLOOR_GOALS[1][0]] == ("holds", "1500 (limit 1900)")
    assert not [t for t in rows if any(key in t for _, _, key in FLOOR_GOALS)]  # not listed again among the other budgets
    md = render_report(runs, "synthetic", MACHINE)
    assert f"| {FLOOR_GOALS[1][0]} | holds | 1500 (limit 1900) |" in md


def test_write_outputs_writes_json_samples_plots_and_summary(tmp_path: Path) -> None:
    runs = _synthetic_runs()
    write_outputs(runs, tmp_path, "synthetic")
    for name in ("report.md", "summary.txt", "ik.json", "loop.json", "ik_samples.json", "ik_samples.csv", "ik_hist.png", "ik_series.png"):
        assert (tmp_path / name).is_file(), name
    assert not (tmp_path / "policy.json").exists()
    data = json.loads((tmp_path / "ik.json").read_text())
    assert set(data) == {"stage", "machine", "figures", "baselines", "ratios", "budgets"}
    samples = json.loads((tmp_path / "ik_samples.json").read_text())
    assert np.allclose(samples["ik_self_collision"]["values"], runs[0].samples["ik_self_collision"])
    assert samples["ik_self_collision"]["unit"] == "us"
    with (tmp_path / "ik_samples.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 1000
    assert float(rows[3]["value"]) == runs[0].samples["ik_self_collision"][3]
    md = (tmp_path / "report.md").read_text()
    assert "![ik_hist.png](ik_hist.png)" in md and "![ik_series.png](ik_series.png)" in md
    assert (tmp_path / "ik_hist.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# -- one cheap real run through the CLI ---------------------------------------------------------


def test_measure_all_quick_on_the_ik_stage_idle_and_busy(tmp_path: Path) -> None:
    out = tmp_path / "report"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "teleop_rt",
            "measure",
            "all",
            "--quick",
            "--stages",
            "ik",
            "--conditions",
            "busy",
            "--busy",
            "1",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        check=False,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert "2/2" in proc.stderr  # the progress bar: ik, then ik_busy
    md = (out / "report.md").read_text()
    assert "## Stage `ik_busy`" in md and "CPU contention, 1 busy-spinning processes" in md
    compared = md[md.index("## Conditions compared") :]
    row = next(line for line in compared.splitlines() if line.startswith("| ik_self_collision |"))
    assert row.count(" / ") == 2  # median / p99, idle and busy side by side
    assert json.loads((out / "ik_busy.json").read_text())["stage"] == "ik_busy"
    assert "whole-body IK solve" in proc.stdout and "not measured" in proc.stdout
    for name in ("report.md", "summary.txt", "ik.json", "ik_samples.csv", "ik_samples.json", "ik_hist.png", "ik_series.png"):
        assert (out / name).is_file(), name
    data = json.loads((out / "ik.json").read_text())
    assert data["stage"] == "ik" and "ik_self_collision.p99" in data["budgets"]
    samples = json.loads((out / "ik_samples.json").read_text())
    assert len(samples["ik_self_collision"]["values"]) == data["figures"]["ik_self_collision"]["n"]
    # The solvers paced as the loop calls them, beside back-to-back, with their raw samples and ratios.
    assert len(samples["ik_self_collision_paced"]["values"]) == data["figures"]["ik_self_collision_paced"]["n"] == 120 - 12
    assert data["ratios"]["ik_self_collision_paced/ik_self_collision"] > 0
    assert "| ik_self_collision_paced |" in (out / "report.md").read_text()
    assert "## Stage `ik`" in (out / "report.md").read_text()


def test_measure_all_refuses_unknown_stages(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "teleop_rt", "measure", "all", "--stages", "ik,warp", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        check=False,
        timeout=60,
    )
    assert proc.returncode == 2 and "stages" in proc.stderr and "Traceback" not in proc.stderr


def test_measure_all_refuses_unknown_conditions(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "teleop_rt", "measure", "all", "--conditions", "busy,storm", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        check=False,
        timeout=60,
    )
    assert proc.returncode == 2 and "conditions" in proc.stderr and "Traceback" not in proc.stderr


def test_plan_runs_idle_stages_then_each_condition_variant() -> None:
    cfg = SuiteConfig(out_dir=Path("unused"), stages=("ik", "loop", "chain"), netem=(LinkImpairment(), LinkImpairment()))
    names = [variant_name(s, c) for s, c in plan(cfg)]
    assert names == [
        "ik",
        "loop",
        "chain",
        "ik_busy",
        "loop_busy",
        "chain_busy",
        "loop_netem",
        "chain_netem",
        "loop_policy",
        "loop_separate",
        "chain_separate",
    ]
    cfg = SuiteConfig(out_dir=Path("unused"), stages=("zenoh",), conditions=("netem",), netem=(LinkImpairment(), LinkImpairment()))
    assert plan(cfg) == [("zenoh", None), ("zenoh", "netem")]
    assert plan(SuiteConfig(out_dir=Path("unused"), stages=("ik",), conditions=())) == [("ik", None)]
    with pytest.raises(ValueError, match="storm"):
        SuiteConfig(out_dir=Path("unused"), conditions=("storm",))
    with pytest.raises(ValueError, match="impairments"):
        SuiteConfig(out_dir=Path("unused"), conditions=("netem",))


def test_comparison_puts_each_condition_beside_idle() -> None:
    runs = _synthetic_runs()
    busy = StageReport(stage="ik_busy")
    busy.figures["ik_self_collision"] = Figure.of([400.0, 500.0, 600.0], "us")
    runs.append(StageRun("ik_busy", busy))
    tables = comparison_rows(runs)
    assert list(tables) == ["ik"]  # loop ran under no condition
    columns, rows = tables["ik"]
    assert columns == ["ik", "ik_busy"]
    row = next(r for r in rows if r[0] == "ik_self_collision")
    assert row[3] == "500 / 598"  # the busy run's median / p99
    assert "## Conditions compared" in render_report(runs, "synthetic", MACHINE)
