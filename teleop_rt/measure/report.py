"""Figures, baselines, ratios and budgets of one benchmark stage, in one stable shape.

Every ``teleop-rt measure <stage>`` fills a :class:`StageReport`, prints it
as a table and, with ``--json PATH``, writes::

    {"stage": ..., "machine": {...},
     "figures": {"<name>": {"unit", "median", "p99", "max", "n"}},
     "baselines": {"<name>": {...same fields...}},
     "ratios": {"<figure>/<baseline>": ...},
     "budgets": {"<figure>.<stat>": {"limit", "value", "holds"}}}
"""

from __future__ import annotations

import json
import os
import platform
import sys
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TextIO

import numpy as np

from kinematics.support.samples import summarise


@dataclass(frozen=True)
class Figure:
    """Summary statistics of one measured quantity."""

    unit: str
    median: float
    p99: float
    max: float
    n: int

    @classmethod
    def of(cls, samples: Iterable[float], unit: str) -> Figure:
        """Summarise samples (already in ``unit``) with the project's one summary, :func:`kinematics.support.samples.summarise`.

        Raises:
            ValueError: no samples.
        """
        s = summarise(samples)
        return cls(unit=unit, median=s.median, p99=s.p99, max=s.max, n=s.n)

    def stat(self, name: str) -> float:
        """One statistic by name (median, p99, max)."""
        if name not in ("median", "p99", "max"):
            raise ValueError(f"unknown statistic {name!r}")
        return float(getattr(self, name))


@dataclass(frozen=True)
class Budget:
    """A limit from DESIGN.md checked against one statistic of one figure."""

    limit: float
    value: float

    @property
    def holds(self) -> bool:
        """True when the measured value is under the limit."""
        return self.value < self.limit


def machine_info() -> dict[str, object]:
    """What the figures were measured on."""
    cpu_model = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu_model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "cpus": os.cpu_count(),
        "cpu_model": cpu_model,
        "numpy": np.__version__,
    }


@dataclass
class StageReport:
    """Collects one stage's figures; prints and serialises them."""

    stage: str
    figures: dict[str, Figure] = field(default_factory=dict)
    baselines: dict[str, Figure] = field(default_factory=dict)
    ratios: dict[str, float] = field(default_factory=dict)
    budgets: dict[str, Budget] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def add_ratio(self, figure: str, baseline: str, stat: str = "median") -> float:
        """Record ``figure/baseline`` of one statistic; returns it."""
        ratio = self.figures[figure].stat(stat) / self.baselines[baseline].stat(stat)
        self.ratios[f"{figure}/{baseline}"] = ratio
        return ratio

    def add_budget(self, figure: str, stat: str, limit: float) -> Budget:
        """Check a DESIGN.md budget against ``figures[figure].<stat>``."""
        budget = Budget(limit=limit, value=self.figures[figure].stat(stat))
        self.budgets[f"{figure}.{stat}"] = budget
        return budget

    def as_dict(self) -> dict[str, object]:
        """The stable JSON shape."""
        return {
            "stage": self.stage,
            "machine": machine_info(),
            "figures": {k: asdict(v) for k, v in self.figures.items()},
            "baselines": {k: asdict(v) for k, v in self.baselines.items()},
            "ratios": dict(self.ratios),
            "budgets": {k: {"limit": b.limit, "value": b.value, "holds": b.holds} for k, b in self.budgets.items()},
        }

    def write_json(self, path: str | Path) -> None:
        """Write :meth:`as_dict` to ``path`` (parent folders are created)."""
        target = Path(path)
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(json.dumps(self.as_dict(), indent=2) + "\n")

    def print(self, out: TextIO = sys.stdout) -> None:
        """Human-readable table of figures, baselines, ratios and budgets."""
        out.write(f"\n== teleop-rt measure {self.stage} ==\n")
        out.write(f"{'':10}{'name':38}{'unit':>6}{'median':>12}{'p99':>12}{'max':>12}{'n':>8}\n")
        for title, group in (("figure", self.figures), ("baseline", self.baselines)):
            for name, f in group.items():
                out.write(f"{title:10}{name:38}{f.unit:>6}{f.median:12.4g}{f.p99:12.4g}{f.max:12.4g}{f.n:8d}\n")
        for name, ratio in self.ratios.items():
            out.write(f"ratio {name}: {ratio:.3g}\n")
        for name, b in self.budgets.items():
            verdict = "holds" if b.holds else "MISSED"
            out.write(f"budget {name} < {b.limit:g}: {b.value:.4g} -> {verdict}\n")
        for note in self.notes:
            out.write(f"note: {note}\n")
