"""measure zenoh's backend calls per tick: both implementations run against a real sim driver and land in the report."""

from __future__ import annotations

from typing import Any

from drivers.testing import DriverProcess, free_port
from kinematics.description import RobotDescription
from teleop_rt.measure.backend_calls import CALLS, MODES, TICK, add_backend_call_figures, figure_name, measure_backend_calls
from teleop_rt.measure.report import StageReport


def test_both_implementations_are_measured_and_reported(description: RobotDescription) -> None:
    port = free_port()
    with DriverProcess(["sim", "--listen", f"tcp/127.0.0.1:{port}", "--cameras", "none"]):
        result = measure_backend_calls(description, (f"tcp/127.0.0.1:{port}",), back_to_back=40, paced=20)
    for impl in ("new", "old"):
        for mode in MODES:
            for call in (*CALLS, TICK):
                samples = result.samples[(impl, call, mode)]
                assert samples.size == (40 if mode == "back-to-back" else 20) - (2 if mode == "back-to-back" else 1)  # 5 % warm-up
                assert (samples > 0).all()
    report = StageReport("zenoh")
    raw: dict[str, Any] = {}
    add_backend_call_figures(report, result, raw)
    name = figure_name("health", "paced")
    assert name in report.figures and figure_name("health", "paced", old=True) in report.baselines
    assert f"{name}/{figure_name('health', 'paced', old=True)}" in report.ratios and name in raw
