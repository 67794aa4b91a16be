"""``teleop-rt demo --webxr``: the real headset client (the WebXR page) on an emulated Quest, against the stand-in.

One command shows the whole path a lab's headset takes: the runtime serves the
page over HTTPS, headless Chromium loads it with an emulated Quest 3 (IWER),
enters VR, presses A to engage, then looks around and moves its hands; the
robot follows and the page shows the compensated video. It writes screenshots
of the headset's view and a summary.
"""

from __future__ import annotations

import json
import math
import secrets
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from kinematics.fk import ForwardKinematics
from kinematics.rotations import axis_angle_to_quaternion, matrix_to_quaternion, quaternion_angle, quaternion_multiply
from teleop_rt.runtime import Runtime, RuntimeConfig
from teleop_rt.webxr.browser import EmulatedHeadset, find_chromium
from teleop_rt.webxr.link import WebXRConfig, webxr_link_config

HEAD = (0.0, 1.6, 0.0)


@dataclass(frozen=True)
class WebXRDemoConfig:
    """What ``demo --webxr`` runs and writes."""

    duration_s: float = 20.0  # of the scripted look-around, after the headset engaged
    out_dir: Path = Path("out/demo-webxr")  # screenshots, summary.json, the demo's own certificate
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)  # its link's port and token are replaced (free port, fresh token)
    viewport: tuple[int, int] = (800, 600)  # the emulated headset's view [px]


def look(yaw_rad: float, pitch_rad: float) -> tuple[float, float, float, float]:
    """A WebXR head orientation: yaw about up (positive left), then pitch (negative down)."""
    q = quaternion_multiply(axis_angle_to_quaternion([0.0, 1.0, 0.0], yaw_rad), axis_angle_to_quaternion([1.0, 0.0, 0.0], pitch_rad))
    x, y, z, w = (float(v) for v in q)
    return (x, y, z, w)


def run_webxr_demo(config: WebXRDemoConfig) -> list[str]:
    """Run the demo; returns the summary's lines.

    Raises:
        FileNotFoundError: no Chromium on this machine.
    """
    if find_chromium() is None:
        raise FileNotFoundError("demo --webxr needs Chromium: apt-get install chromium (or set TELEOP_RT_CHROMIUM)")
    out = Path(config.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    token = secrets.token_urlsafe(16)
    link = replace(config.runtime.link, port=0, token=token)
    webxr = webxr_link_config(link, WebXRConfig(config_dir=out / "certificate"))
    # A software-rendered tab (no GPU) draws 10-30 fps, and less beside busy processes: input counts
    # as stale after 1 s here instead of the 0.1 s a 72 Hz headset keeps.
    loop = config.runtime.loop
    loop = replace(loop, supervisor=replace(loop.supervisor, stale_after_s=max(loop.supervisor.stale_after_s, 1.0)))
    runtime = Runtime(replace(config.runtime, link=webxr.link, loop=loop))
    fk = ForwardKinematics(runtime.description)
    shots: list[Path] = []
    head_errors: list[float] = []
    with runtime, EmulatedHeadset(f"https://127.0.0.1:{runtime.link.port}/", token, viewport=config.viewport) as headset:
        headset.wait_for("s.link === 'open' && s.frames > 0")
        headset.enter_vr()
        headset.set_head(HEAD, look(0.0, -0.35))
        headset.frames(5)
        headset.press("right", "a-button")
        headset.wait_for("s.mode === 'active'")
        t0 = headset.page.evaluate("() => performance.now()") / 1e3
        shot_at = [0.3, 0.55, 0.8]
        while True:
            t = headset.page.evaluate("() => performance.now()") / 1e3 - t0
            if t >= config.duration_s:
                break
            phase = 2 * math.pi * t / 6.0  # one look around every 6 s
            headset.set_head(HEAD, look(0.6 * math.sin(phase), -0.35 + 0.15 * math.sin(2 * phase)))
            for hand, side in (("left", -1.0), ("right", 1.0)):
                headset.set_controller(hand, (0.25 * side + 0.05 * math.cos(phase), 1.1 + 0.08 * math.sin(phase), -0.4))
            headset.frames(1)
            if shot_at and t >= shot_at[0] * config.duration_s:
                shot_at.pop(0)
                shots.append(headset.screenshot(out / f"headset_{len(shots)}.png"))
            targets, state = runtime.teleop.latest_targets, runtime.backend.read_state()
            if targets is not None and state is not None:
                R = fk.frame_transform(state.position, runtime.description.frames.head_camera)[:3, :3]
                head_errors.append(math.degrees(quaternion_angle(matrix_to_quaternion(R), targets.head_orientation)))
        page = headset.state()
        stats = runtime.link.stats()
    lines = [
        f"page: {page['samplesSent']} samples sent, {page['frames']} video frames shown, xr {page['renderFps']} fps, screen {page['screen']['mode'] if page['screen'] else '-'}",
        f"server: {stats.accepted} samples accepted, rejected {dict(stats.rejected) or 'none'}",
        f"robot head vs operator head: median {np.median(head_errors) if head_errors else float('nan'):.1f} deg (the neck lags by design; the screen compensates)",
        *[f"screenshot: {p}" for p in shots],
    ]
    (out / "summary.json").write_text(
        json.dumps(
            {
                "page": {k: page[k] for k in ("samplesSent", "frames", "renderFps", "videoFps", "mode")},
                "accepted": stats.accepted,
                "rejected": dict(stats.rejected),
                "screenshots": [str(p) for p in shots],
            },
            indent=2,
        )
        + "\n"
    )
    lines.append(f"summary: {out / 'summary.json'}")
    return lines
