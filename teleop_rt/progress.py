"""The one renderer of :class:`kinematics.support.progress.ProgressCallback`: how far a long command has come.

A part's long function calls ``progress(done, total, **fields)``; this module decides what a person sees:

* stderr is a terminal: a bar with count, elapsed time, ETA, rate and the fields (``rich.progress``), redrawn in place;
* stderr is a pipe or a file (CI, logs): a plain line at most every ``interval_s`` seconds, and the last one;
* ``--quiet``: nothing.

Parts never import this (the layering); ``teleop_rt.cli`` injects :func:`make_progress` into the parsed arguments
of every long command (:func:`install`), so a part's own handler reads ``args.make_progress`` and ``args.quiet``.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from typing import Any, TextIO

#: Seconds between two plain lines when stderr is not a terminal.
PLAIN_INTERVAL_S = 5.0


def _figure(value: float | int | str) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def fields_text(fields: dict[str, float | int | str]) -> str:
    """``loss 0.412, val_loss 0.45``: the named figures in the order given."""
    return ", ".join(f"{name} {_figure(v)}" for name, v in fields.items())


def duration_text(seconds: float) -> str:
    """``42 s``, ``3 min 05 s``, ``1 h 02 min``."""
    s = max(0, round(seconds))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {s % 3600 // 60:02d} min"


class ProgressRenderer:
    """A :class:`ProgressCallback` that draws; use it as a context manager (``with make_progress("train") as progress``).

    Thread-safe: a job may report from a worker thread. Nothing is drawn (and no thread runs) before the first call
    inside the ``with``; rich's refresh thread starts there and stops at the end.
    """

    def __init__(
        self,
        label: str,
        *,
        unit: str = "",
        stream: TextIO | None = None,
        interval_s: float = PLAIN_INTERVAL_S,
        terminal: bool | None = None,
        quiet: bool = False,
    ) -> None:
        """``stream``: default stderr; ``terminal``: draw the bar (default: whether ``stream`` is a terminal); ``quiet``: draw nothing."""
        self.label = label
        self.quiet = quiet
        self.unit = unit
        self.stream = stream if stream is not None else sys.stderr
        self.interval_s = interval_s
        self.terminal = self.stream.isatty() if terminal is None else terminal
        self._lock = threading.Lock()
        self._t0: float | None = None
        self._last_line_t: float | None = None
        self._last: tuple[int, int | None, dict[str, float | int | str]] | None = None
        self._printed_last = False
        self._rich: Any = None  # rich.progress.Progress while drawing on a terminal
        self._task: Any = None

    # -- the callback ---------------------------------------------------------------------------

    def __call__(self, done: int, total: int | None, **fields: float | int | str) -> None:
        if self.quiet:
            return
        now = time.monotonic()
        with self._lock:
            if self._t0 is None:
                self._t0 = now
            self._last = (done, total, dict(fields))
            if self.terminal:
                self._draw(done, total, fields)
                return
            due = self._last_line_t is None or now - self._last_line_t >= self.interval_s or (total is not None and done >= total)
            if due:
                self._last_line_t = now
                self._printed_last = True
                self._write(self.line(done, total, fields, now))
            else:
                self._printed_last = False

    def note(self, text: str) -> None:
        """A line of its own above the bar (or in the log): a stage skipped, a failure."""
        if self.quiet:
            return
        with self._lock:
            if self._rich is not None:
                self._rich.console.print(f"  {text}", highlight=False, markup=False)
            else:
                self._write(f"  {text}")

    # -- plain lines ------------------------------------------------------------------------------

    def line(self, done: int, total: int | None, fields: dict[str, float | int | str], now: float | None = None) -> str:
        """``train: 120/1000 (12%) loss 0.41; 8.1 step/s, 15 s elapsed, ETA 1 min 48 s``."""
        elapsed = (now if now is not None else time.monotonic()) - (self._t0 if self._t0 is not None else time.monotonic())
        count = f"{done}/{total} ({100 * done / total:.0f}%)" if total else f"{done}"
        extra = fields_text(fields)
        head = f"{self.label}: {count}" + (f" {extra}" if extra else "")
        timing = []
        if elapsed > 0 and done > 0:
            rate = done / elapsed
            timing.append(f"{rate:.3g} {self.unit or 'it'}/s")
        timing.append(f"{duration_text(elapsed)} elapsed")
        if total and 0 < done < total and elapsed > 0:
            timing.append(f"ETA {duration_text(elapsed / done * (total - done))}")
        return f"{head}; {', '.join(timing)}"

    def _write(self, text: str) -> None:
        try:
            self.stream.write(text + "\n")
            self.stream.flush()
        except (OSError, ValueError):  # the reader went away (a closed pipe): progress is not worth dying for
            pass

    # -- the terminal bar ---------------------------------------------------------------------------

    def _draw(self, done: int, total: int | None, fields: dict[str, float | int | str]) -> None:
        if self._rich is None:
            self._start_rich(done, total)
        self._rich.update(self._task, completed=done, total=total, info=fields_text(fields))

    def _start_rich(self, done: int, total: int | None) -> None:
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            ProgressColumn,
            Task,
            TaskProgressColumn,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )
        from rich.text import Text

        unit = self.unit or "it"

        class RateColumn(ProgressColumn):
            def render(self, task: Task) -> Text:
                return Text("" if task.speed is None else f"{task.speed:.3g} {unit}/s", style="cyan")

        console = Console(file=self.stream, force_terminal=True)
        self._rich = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TaskProgressColumn(),
            TimeElapsedColumn(),
            TextColumn("ETA"),
            TimeRemainingColumn(),
            RateColumn(),
            TextColumn("{task.fields[info]}"),
            console=console,
            refresh_per_second=4,
        )
        self._task = self._rich.add_task(self.label, total=total, completed=done, info="")
        self._rich.start()

    # -- life -------------------------------------------------------------------------------------

    def close(self) -> None:
        """Stop drawing: the bar stays as it ended; in a log, the last line if the interval swallowed it."""
        with self._lock:
            if self._rich is not None:
                self._rich.stop()
                self._rich = None
            elif self._last is not None and not self._printed_last:
                done, total, fields = self._last
                self._printed_last = True
                self._write(self.line(done, total, fields))

    def __enter__(self) -> ProgressRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def make_progress(label: str, *, quiet: bool = False, unit: str = "", stream: TextIO | None = None) -> ProgressRenderer:
    """The renderer for one long job (``with make_progress("train", unit="step") as progress: train(..., progress=progress)``).

    ``quiet`` (``--quiet``): it draws nothing.
    """
    return ProgressRenderer(label, unit=unit, stream=stream, quiet=quiet)


def progress_of(args: argparse.Namespace, label: str, unit: str = "") -> ProgressRenderer:
    """The renderer for a command's parsed ``args`` (honours ``--quiet``)."""
    return make_progress(label, quiet=bool(getattr(args, "quiet", False)), unit=unit)


def add_quiet_flag(parser: argparse.ArgumentParser) -> None:
    """``-q/--quiet``: no progress bar or progress lines (results still print)."""
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bar or progress lines on stderr (results still print)")


def install(parser: argparse.ArgumentParser, commands: list[argparse.ArgumentParser]) -> None:
    """Give every long command ``--quiet`` and every command ``args.make_progress`` (for the parts' own handlers)."""
    parser.set_defaults(make_progress=make_progress)
    for command in commands:
        add_quiet_flag(command)
