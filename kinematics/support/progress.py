"""How a long job tells whoever runs it how far it has come.

A part's long function (training, roll-outs, demonstration generation, a benchmark campaign) takes an optional
``progress`` callback and calls it as it goes; it never draws anything itself. The terminal bar or the plain
periodic line is the caller's business (``teleop_rt.progress``), so the parts stay free of I/O.
"""

from __future__ import annotations

from typing import Protocol


class ProgressCallback(Protocol):
    """``progress(done, total, **fields)``: ``done`` of ``total`` units (``total`` None when unknown).

    ``fields`` are a few named figures worth showing beside the count (a loss, the mood, steps/s).
    """

    def __call__(self, done: int, total: int | None, **fields: float | int | str) -> None: ...


def no_progress(done: int, total: int | None, **fields: float | int | str) -> None:
    """The default: nobody is watching."""
