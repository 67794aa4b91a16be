"""What ``teleop-rt measure all`` runs: the stages, the conditions, their variants and their order.

:mod:`teleop_rt.measure.suite` runs the plan, :mod:`teleop_rt.measure.suite_report` renders what it gave.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from teleop_rt.measure.report import StageReport

STAGES = ("ik", "loop", "video", "zenoh", "policy", "chain")
CONDITIONS = ("busy", "netem", "policy", "separate")
#: condition -> the stages it adds a variant of (``<stage>_<condition>``)
CONDITION_STAGES: dict[str, tuple[str, ...]] = {
    "busy": ("ik", "loop", "chain"),
    "netem": ("loop", "zenoh", "chain"),
    "policy": ("loop",),
    "separate": ("loop", "chain"),
}


@dataclass
class StageRun:
    """What one stage gave: its report, the raw samples by figure name, its plots, or why it did not run."""

    name: str
    report: StageReport | None = None
    samples: dict[str, np.ndarray] = field(default_factory=dict)
    pngs: list[str] = field(default_factory=list)  # file names inside the output folder
    skipped: str | None = None  # the reason, for a stage that did not run
    failed: str | None = None  # the error, for a stage that broke
    seconds: float = 0.0


@dataclass(frozen=True)
class SuiteConfig:
    """What ``measure all`` runs."""

    out_dir: Path
    stages: tuple[str, ...] = STAGES
    quick: bool = False
    seed: int = 0
    busy: int = 2  # busy-spinning processes of the "busy" condition (CPU contention)
    netem: tuple[Any, Any] | None = None  # (upstream, downstream) LinkImpairment of the "netem" condition
    realtime: bool = True
    conditions: tuple[str, ...] = CONDITIONS  # variants to add beside the idle stages
    condition: str | None = None  # the variant a runner is running now (set by run_suite)

    def __post_init__(self) -> None:
        bad = [c for c in self.conditions if c not in CONDITIONS]
        if bad:
            raise ValueError(f"unknown condition(s) {', '.join(bad)}; available: {', '.join(CONDITIONS)}")
        if "netem" in self.conditions and self.netem is None:
            raise ValueError("the netem condition needs impairments (netem=(upstream, downstream))")


def variant_name(stage: str, condition: str | None) -> str:
    """The report's name of ``stage`` under ``condition`` (``loop_busy``; the idle run keeps the stage's name)."""
    return stage if condition is None else f"{stage}_{condition}"


def plan(cfg: SuiteConfig) -> list[tuple[str, str | None]]:
    """(stage, condition) in run order: the selected stages idle, then each condition's variants of them."""
    runs: list[tuple[str, str | None]] = [(stage, None) for stage in cfg.stages]
    for condition in cfg.conditions:
        runs += [(stage, condition) for stage in CONDITION_STAGES[condition] if stage in cfg.stages]
    return runs


def describe_conditions(cfg: SuiteConfig) -> str:
    """The report's one-line description of how the variants were run."""
    parts = ["quick (short runs)" if cfg.quick else "full length", "stages without a suffix: idle machine"]
    if "busy" in cfg.conditions:
        parts.append(f"_busy: CPU contention, {cfg.busy} busy processes on {os.cpu_count()} CPUs")
    if "netem" in cfg.conditions and cfg.netem is not None:
        parts.append(f"_netem: links through netem ({cfg.netem[0].describe()} upstream, {cfg.netem[1].describe()} downstream)")
    if "policy" in cfg.conditions:
        parts.append("_policy: the policy inferring at 10 Hz in the loop's process")
    if "separate" in cfg.conditions:
        parts.append("_separate: the stand-in in its own process (Zenoh), rendering there")
    return "; ".join(parts)


__all__ = ["CONDITIONS", "CONDITION_STAGES", "STAGES", "StageRun", "SuiteConfig", "describe_conditions", "plan", "variant_name"]
