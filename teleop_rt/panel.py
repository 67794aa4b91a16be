"""``serve`` / ``autonomous``: what the runtime is doing, for the person beside the robot.

On a terminal a live panel (``rich.live``) redrawn a few times a second from rich's own refresh thread; otherwise
(a pipe, a log, systemd) one summary line every few seconds. Either way it reads what the runtime already has:
the status the headset was last sent (``Runtime.last_status``, built on the loop's thread at ``status_hz``), the
link's counters, the backend's health, the writer's and the policy's counters. It never calls into the loop and adds
nothing to the tick.

The text is built by :func:`panel_rows` (label, text) so the panel and the log line say the same thing.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TextIO

from teleop_rt.operator.summary import SUMMARY_INTERVAL_S, SummaryPrinter, link_summary

if TYPE_CHECKING:
    from teleop_rt.runtime import Runtime

#: Panel redraws per second (the status it shows changes at the loop's status_hz, 4 Hz by default).
REFRESH_HZ = 4.0
#: Rates (samples/s, video fps) are counts over at least this long, so a redraw does not show the jitter of 0.25 s.
RATE_WINDOW_S = 1.0


@dataclass(frozen=True)
class PanelView:
    """One reading of everything the panel shows (gathered off the loop's thread)."""

    status: Mapping[str, Any] | None  # the headset's newest status (None before the loop's first)
    link: Any  # OperatorLinkStats
    client: tuple[str, str] | None  # (protocol, address) of the connected operator
    sample_rate_hz: float | None  # accepted samples per second since the previous reading
    sample_age_s: float | None  # age of the newest accepted sample
    drivers: list[tuple[str, bool, str]]  # the backend's components: name, alive, detail
    video_fps: float | None  # frames sent per second since the previous reading
    last_commit: Mapping[str, Any] | None  # the writer's newest committed episode (index, mood, rows)
    policy: Mapping[str, Any] | None  # autonomous: mood, steps, skipped, chunk_ms


class ViewReader:
    """Reads a :class:`PanelView` from a running :class:`Runtime`; rates come from the previous reading's counts."""

    def __init__(self, runtime: Runtime) -> None:
        self.runtime = runtime
        self._lock = threading.Lock()  # rich may render from its thread and from the caller's (start/stop)
        self._prev: tuple[float, int, int] | None = None  # (t, accepted samples, video frames sent) at the window's start
        self._rates: tuple[float | None, float | None] = (None, None)  # samples/s, video fps over the last window

    def read(self, now_s: float | None = None) -> PanelView:
        rt = self.runtime
        now = time.monotonic() if now_s is None else now_s
        status = rt.last_status
        stats = rt.link.stats()
        video = status.get("video") if status is not None else None
        sent = int(video.get("sent", 0)) if isinstance(video, dict) else 0
        with self._lock:
            prev = self._prev
            if prev is None:
                self._prev = (now, stats.accepted, sent)
            elif now - prev[0] >= RATE_WINDOW_S:
                dt = now - prev[0]
                self._rates = ((stats.accepted - prev[1]) / dt, (sent - prev[2]) / dt if isinstance(video, dict) else None)
                self._prev = (now, stats.accepted, sent)
            rate, fps = self._rates
        sample = rt.link.latest()
        age = None if sample is None else max(0.0, (time.monotonic_ns() - sample.receive_ns) / 1e9)
        try:
            drivers = [(h.name, h.alive, h.detail) for h in rt.backend.health()]
        except RuntimeError:  # a liveliness callback changed the backend's table mid-read: next time
            drivers = []
        last_commit = None
        if rt.writer is not None:
            last_commit = rt.writer.status().get("last_episode")
        policy = None
        if rt.policy is not None:
            chunk_policy = getattr(rt.policy.chunker, "policy", None)
            policy = {
                "mood": rt.policy.mood,
                "steps": rt.policy.steps,
                "skipped": rt.policy.skipped,
                "chunk_ms": getattr(chunk_policy if chunk_policy is not None else rt.policy.chunker, "last_chunk_ms", None),
                "error": None if rt.policy.error is None else str(rt.policy.error),
                "waiting": rt.policy.waiting,  # why a due step has none (a dead inference process)
            }
        return PanelView(status, stats, rt.link.active_client, rate, age, drivers, fps, last_commit, policy)


def _ms(v: Any) -> str:
    return "-" if v is None else f"{float(v):.2f} ms"


def _counts(counts: Mapping[str, Any]) -> str:
    return ", ".join(f"{k} {n}" for k, n in sorted(counts.items()) if n)


def panel_rows(view: PanelView) -> list[tuple[str, str]]:
    """The panel's lines, (label, text), in order; only the blocks that apply (video, recording, policy)."""
    s: Mapping[str, Any] = view.status or {}
    rows: list[tuple[str, str]] = []
    mode = str(s.get("mode", "starting"))
    reason = s.get("reason") or ""
    rows.append(("mode", f"{mode.upper()}" + (f" ({reason})" if reason else "") + (f", source {s['source']}" if s.get("source") else "")))
    rows.append(
        (
            "loop",
            f"{s.get('rate_hz', 0.0):.1f} Hz, {s.get('ticks', 0)} ticks, overruns {s.get('overruns', 0)}, tick p99 {_ms(None if s.get('tick_p99_us') is None else s['tick_p99_us'] / 1e3)}",
        )
    )
    causes = _counts(s.get("hold_causes") or {})
    rows.append(
        (
            "holds",
            f"{s.get('holds', 0)}"
            + (f" ({causes})" if causes else "")
            + (f", auto-resumed {s['auto_resumes']}" if s.get("auto_resumes") else ""),
        )
    )
    if view.client is None:
        rows.append(("operator", "none connected"))
    else:
        protocol, address = view.client
        rate = "-" if view.sample_rate_hz is None else f"{view.sample_rate_hz:.0f} samples/s"
        age = "no sample yet" if view.sample_age_s is None else f"last sample {view.sample_age_s * 1e3:.0f} ms ago"
        rows.append(("operator", f"{protocol} from {address}, {rate}, {age}"))
    rows.append(("link", link_summary(view.link).removeprefix("link: ")))
    if view.drivers:
        rows.append(("drivers", ", ".join(f"{name} {'alive' if alive else 'DEAD'}" for name, alive, _ in view.drivers)))
    video = s.get("video")
    if isinstance(video, dict):
        fps = "-" if view.video_fps is None else f"{view.video_fps:.1f} fps"
        rows.append(("video", f"{fps}, sent {video.get('sent', 0)}, dropped {video.get('dropped', 0)}, errors {video.get('errors', 0)}"))
    rec = s.get("recording")
    if isinstance(rec, dict):
        now = (
            f"recording {rec.get('mood')}: {rec.get('rows', 0)} rows ({rec.get('elapsed_s', 0.0):.1f} s)"
            if rec.get("active")
            else "not recording"
        )
        last = view.last_commit
        committed = (
            "none committed yet" if not last else f"last commit episode {last.get('index')} ({last.get('mood')}, {last.get('rows')} rows)"
        )
        err = f", ERROR {rec['error']}" if rec.get("error") else ""
        rows.append(("recording", f"{now}; {rec.get('episodes', 0)} episode(s), {committed}, pending {rec.get('pending_commits', 0)}{err}"))
    if view.policy is not None:
        p = view.policy
        err = f", ERROR {p['error']}" if p.get("error") else ""
        err += f", no step: {p['waiting']}" if p.get("waiting") else ""
        rows.append(("policy", f"mood {p['mood']}, chunk {_ms(p.get('chunk_ms'))}, {p['steps']} steps, {p['skipped']} skipped{err}"))
    return rows


def log_line(view: PanelView) -> str:
    """The panel in one line, for a log: ``link: ... | mode ACTIVE; loop 120.0 Hz, ...; operator ...`` (the link's
    summary first, as ``serve`` has always printed it)."""
    rest = "; ".join(f"{label} {text}" for label, text in panel_rows(view) if label != "link")
    return f"{link_summary(view.link)} | {rest}"


def render(view: PanelView, title: str) -> Any:
    """The panel as a rich renderable (a two-column grid in a box)."""
    from rich.panel import Panel
    from rich.table import Table

    grid = Table.grid(padding=(0, 2))
    grid.add_column(style="bold cyan", no_wrap=True)
    grid.add_column()
    styles = {"ACTIVE": "bold green", "WAITING": "yellow", "HOLD": "bold yellow", "FAULT": "bold red"}
    for label, text in panel_rows(view):
        style = styles.get(text.split(" ", 1)[0].rstrip(",")) if label == "mode" else None
        grid.add_row(label, text, style=style)
    return Panel(grid, title=title, title_align="left", subtitle="Ctrl-C stops", subtitle_align="right")


class StatusPanel:
    """The live panel (terminal) or the periodic summary line (otherwise) of one running :class:`Runtime`.

    ``start()`` starts rich's refresh thread (terminal); :meth:`poll` is called by the CLI's wait loop (every
    0.2 s) and prints a log line every ``interval_s`` when there is no panel; ``stop()`` leaves the last panel on
    the screen.
    """

    def __init__(
        self,
        runtime: Runtime,
        title: str,
        *,
        terminal: bool,
        stream: TextIO | None = None,
        emit: Callable[[str], None] | None = None,
        interval_s: float = SUMMARY_INTERVAL_S,
        refresh_hz: float = REFRESH_HZ,
    ) -> None:
        self.title = title
        self.terminal = terminal
        self.reader = ViewReader(runtime)
        self.stream = stream
        self.refresh_hz = refresh_hz
        self._emit = emit or (lambda line: print(f"teleop-rt: {line}", flush=True))
        self._summary = SummaryPrinter(self._emit, interval_s)
        self._live: Any = None
        self._rerouted: list[tuple[logging.StreamHandler[Any], Any]] = []  # log handlers sent through rich while the panel is up

    def start(self) -> StatusPanel:
        if self.terminal:
            from rich.console import Console
            from rich.live import Live

            console = Console(file=self.stream, force_terminal=True) if self.stream is not None else Console(force_terminal=True)
            self._live = Live(
                get_renderable=lambda: render(self.reader.read(), self.title), console=console, refresh_per_second=self.refresh_hz
            )
            self._live.start()
            self._route_logs(console)
        return self

    def _route_logs(self, console: Any) -> None:
        """Log records above the panel, not through it: the root handlers writing to the terminal go through rich."""
        from rich.file_proxy import FileProxy

        self._rerouted = []
        for handler in logging.getLogger().handlers:
            stream = getattr(handler, "stream", None)
            if isinstance(handler, logging.StreamHandler) and stream is not None and getattr(stream, "isatty", lambda: False)():
                self._rerouted.append((handler, handler.setStream(FileProxy(console, stream))))

    def poll(self, now_s: float) -> None:
        """The wait loop's turn: a log line when due (no panel); nothing on a terminal (rich redraws on its own)."""
        if not self.terminal:
            self._summary.tick_line(lambda: log_line(self.reader.read(now_s)), now_s)

    def stop(self) -> None:
        for handler, stream in self._rerouted:
            handler.setStream(stream)
        self._rerouted = []
        if self._live is not None:
            self._live.stop()
            self._live = None

    def __enter__(self) -> StatusPanel:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
