"""``teleop-rt measure video``: the stage's report and its command line.

The engine is :mod:`teleop_rt.measure.video_bench`; :func:`cmd_measure_video`
starts a real :class:`~teleop_rt.operator.server.OperatorLinkServer` on a
free loopback port, runs the benchmark through it and fills a
:class:`~teleop_rt.measure.report.StageReport` (the JSON shape of DESIGN.md).
"""

from __future__ import annotations

import argparse
import secrets
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from kinematics.support.cli_args import float_in, int_in, seed
from teleop_rt.measure.report import Budget, Figure, StageReport

if TYPE_CHECKING:
    from teleop_rt.measure.video_bench import VideoBenchResult

LATENCY_BUDGET_MS = 12.0  # DESIGN.md: camera capture -> encoded frame on the socket, 640x480, p99
RESIDUAL_BUDGET_DEG = 0.5  # DESIGN.md: screen compensation residual, neck lagging 300 ms, RMS


def register(stages: Any) -> argparse.ArgumentParser:
    """Add ``video`` to the ``measure`` stage sub-parsers; returns its parser."""
    p = stages.add_parser(
        "video",
        help="camera capture -> bytes on the socket (640x480, 1280x720), fps, CPU per frame, and the screen compensation residual vs a head-locked screen",
    )
    p.add_argument(
        "--duration",
        type=float_in(1.0, 600.0, "a number of seconds"),
        default=8.0,
        help="seconds per phase: ours at each resolution, then the naive baseline (default 8; 1-600)",
    )
    p.add_argument("--rate", type=float_in(1.0, 240.0, "a rate in Hz"), default=30.0, help="stream rate [Hz] (default 30)")
    p.add_argument("--camera-fps", type=float_in(1.0, 240.0, "a rate in Hz"), default=30.0, help="synthetic camera rate [Hz] (default 30)")
    p.add_argument("--quality", type=int_in(1, 100, "a JPEG quality"), default=80, help="JPEG quality (default 80)")
    p.add_argument(
        "--reproject", action=argparse.BooleanOptionalAction, default=False, help="stream server-side reprojected frames (default off)"
    )
    p.add_argument(
        "--baseline", action=argparse.BooleanOptionalAction, default=True, help="also run the naive timer-polled streamer (default on)"
    )
    p.add_argument("--seed", type=seed, default=0, help="seed of the neck trace and the texture")
    p.add_argument("--robot", type=Path, default=None, help="robot description TOML (default: the bundled robot)")
    p.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")
    p.set_defaults(func=cmd_measure_video)
    return p


def build_report(result: VideoBenchResult) -> StageReport:
    """The StageReport of one run."""
    import numpy as np

    from teleop_rt.measure.video_bench import summary_lines
    from video.compensation import rms

    report = StageReport(stage="video")
    ours = [p for p in result.phases if p.name == "ours"]
    for p in ours:
        tag = f"{p.width}x{p.height}"
        if p.latency_ms.size:
            report.figures[f"capture_to_socket_{tag}"] = Figure.of(p.latency_ms, "ms")
        if p.handoff_ms.size:
            report.figures[f"capture_to_link_{tag}"] = Figure.of(p.handoff_ms, "ms")
        if p.fps_windows.size:
            report.figures[f"achieved_fps_{tag}"] = Figure.of(p.fps_windows, "fps")
        if p.cpu_ms.size:
            report.figures[f"cpu_per_frame_{tag}"] = Figure.of(p.cpu_ms, "ms")
        if p.encode_ms.size:
            report.figures[f"jpeg_encode_{tag}"] = Figure.of(p.encode_ms, "ms")
        if p.reproject_ms.size:
            report.figures[f"reproject_in_stream_{tag}"] = Figure.of(p.reproject_ms, "ms")
    for tag, samples in result.reproject_cost_ms.items():
        report.figures[f"reproject_{tag}"] = Figure.of(samples, "ms")
    residual = np.concatenate([p.residual_deg for p in ours]) if ours else np.array([])
    locked = np.concatenate([p.head_locked_deg for p in ours]) if ours else np.array([])
    if residual.size:
        report.figures["screen_residual"] = Figure.of(residual, "deg")
        report.baselines["head_locked_error"] = Figure.of(locked, "deg")
        report.add_ratio("screen_residual", "head_locked_error")
        report.ratios["screen_residual.rms/head_locked_error.rms"] = rms(residual) / rms(locked)
        report.budgets["screen_residual.rms"] = Budget(limit=RESIDUAL_BUDGET_DEG, value=rms(residual))
        current = np.concatenate([p.current_head_deg for p in ours])
        report.figures["screen_residual_current_head"] = Figure.of(current, "deg")
        report.add_ratio("screen_residual_current_head", "head_locked_error")
    for p in result.phases:
        if p.name != "naive":
            continue
        tag = f"{p.width}x{p.height}"
        if p.latency_ms.size:
            report.baselines[f"naive_capture_to_socket_{tag}"] = Figure.of(p.latency_ms, "ms")
            if f"capture_to_socket_{tag}" in report.figures:
                report.add_ratio(f"capture_to_socket_{tag}", f"naive_capture_to_socket_{tag}")
        if p.residual_deg.size:
            report.baselines[f"naive_screen_residual_{tag}"] = Figure.of(p.residual_deg, "deg")
            if "screen_residual" in report.figures:
                report.add_ratio("screen_residual", f"naive_screen_residual_{tag}")
    first = f"capture_to_socket_{result.config.resolutions[0][0]}x{result.config.resolutions[0][1]}"
    if first == "capture_to_socket_640x480" and first in report.figures:
        report.add_budget(first, "p99", LATENCY_BUDGET_MS)
    report.notes.extend(summary_lines(result))
    report.notes.append(
        "capture_to_socket = frame ready (as grab() returns) -> received by a v1 WebSocket client on loopback in the same process: an upper bound of bytes on the socket"
    )
    report.notes.append(
        "screen_residual: the screen a client places from each packet (q_head(seq) * q_diff) vs the true camera direction at capture; "
        "_current_head: a client without a head-pose history (q_head(now) * q_diff); head_locked_error: a head-locked screen"
    )
    return report


def cmd_measure_video(args: argparse.Namespace) -> int:
    """Run the benchmark through a real operator link; print and (with --json) write the report."""
    from kinematics.description import load_description
    from teleop_rt.measure.video_bench import VideoBenchConfig, run_video_bench
    from teleop_rt.operator.server import OperatorLinkConfig, OperatorLinkServer

    description = load_description(args.robot)
    config = VideoBenchConfig(
        duration_s=args.duration,
        camera_fps=args.camera_fps,
        rate_hz=args.rate,
        quality=args.quality,
        reproject=args.reproject,
        baseline=args.baseline,
        seed=args.seed,
    )
    token = secrets.token_urlsafe(16)
    phases = len(config.resolutions) + int(config.baseline)
    print(f"teleop-rt measure video: {phases} phases of {args.duration:g} s over a loopback operator link", file=sys.stderr, flush=True)
    with OperatorLinkServer(OperatorLinkConfig(host="127.0.0.1", port=0, token=token)) as link:
        result = run_video_bench(
            description,
            config,
            send_binary=link.send_binary,
            url=f"ws://127.0.0.1:{link.port}",
            token=token,
            progress=lambda s: print(f"  {s}", file=sys.stderr, flush=True),
        )
    report = build_report(result)
    report.print()
    if args.json:
        report.write_json(args.json)
        print(f"wrote {args.json}")
    return 0
