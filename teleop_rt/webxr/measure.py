"""``teleop-rt measure webxr``: the WebXR page's figures, beside the built-in Python client in the same run.

One runtime (the MuJoCo stand-in, video on) serves the page over HTTPS. Phase 1:
headless Chromium loads it with an emulated Quest 3 (IWER), enters VR,
engages and turns its head in yaw steps for ``duration_s``; then the same
page in desktop mode (no emulation: the browser's own frame loop) for
``duration_s``, which takes over as the newest operator. Phase 2: the
built-in Python operator (``teleop_rt.demo.operator_client``, v1 at 72 Hz,
over the same ``wss://``) does the same for ``duration_s``. Figures:

* sample interval as received by the server (``receive_ns`` of consecutive
  seqs; a 1 kHz poller of ``link.latest()`` finds them): rate and jitter of
  each client;
* frame received -> screen texture on the GPU, in the page (``performance.now()``);
* motion-to-photon as ``measure chain`` defines it: the client sends sample
  ``s`` -> it receives the first frame whose correction used ``s`` or a newer
  sample; for the page also to the texture of the first such frame it showed
  (a frame that arrives while another decodes replaces the waiting one). The budget: the page adds < 2 ms median over the Python client.

The emulated headset renders in software (swiftshader), so its frame rate is
the machine's, not a Quest's 72-90 Hz: the figures measure the page's own
work and the link, not a headset's display.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import secrets
import sys
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from kinematics.support.samples import summarise
from teleop_rt.runtime import Runtime, RuntimeConfig

BUDGET_ADDED_MTP_MS = 2.0


@dataclass(frozen=True)
class Figure:
    median: float
    p99: float
    n: int
    unit: str = "ms"

    @staticmethod
    def of(values: Any, unit: str = "ms") -> Figure:
        a = np.asarray(values, dtype=np.float64)
        if a.size == 0:
            return Figure(math.nan, math.nan, 0, unit)
        s = summarise(a)
        return Figure(s.median, s.p99, s.n, unit)


class _SamplePoller:
    """Finds each sample the server accepted (newest-wins ``latest()``, polled at 1 kHz) with its receive stamp."""

    def __init__(self, link: Any) -> None:
        self.link = link
        self.rows: list[tuple[int, int]] = []  # (seq, receive_ns)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="webxr-measure-poll", daemon=True)

    def __enter__(self) -> _SamplePoller:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(2.0)

    def _run(self) -> None:
        last = None
        while not self._stop.is_set():
            s = self.link.latest()
            if s is not None and s is not last:
                self.rows.append((s.seq, s.receive_ns))
                last = s
            time.sleep(0.001)

    def take(self) -> list[tuple[int, int]]:
        rows, self.rows = self.rows, []
        return rows


def intervals_ms(rows: list[tuple[int, int]]) -> np.ndarray:
    """Receive intervals [ms] between consecutive seqs (pairs with a missed seq between are left out)."""
    if len(rows) < 2:
        return np.zeros(0)
    a = np.asarray(rows, dtype=np.int64)
    consecutive = np.diff(a[:, 0]) == 1
    return np.diff(a[:, 1])[consecutive] / 1e6


def motion_to_photon_ms(sends: list[tuple[int, int]], frames: list[tuple[int, int]]) -> np.ndarray:
    """Per sample: its send -> the first frame (receive order) whose operator seq is >= it [ms]; unanswered left out.

    Frames naming a seq this client never sent (another connection's, before
    this one engaged) are left out: they answer someone else's samples.
    """
    from teleop_rt.measure.chain_analysis import first_frame_at_or_after

    mine = {s for s, _ in sends}
    frames = [f for f in frames if f[1] in mine]
    if not sends or not frames:
        return np.zeros(0)
    seqs = np.array([s for s, _ in sends], dtype=np.int64)
    sent = np.array([t for _, t in sends], dtype=np.int64)
    rx = np.array([t for t, _ in frames], dtype=np.int64)
    fseq = np.array([q for _, q in frames], dtype=np.int64)
    idx = first_frame_at_or_after(fseq, seqs)
    ok = idx >= 0
    return (rx[idx[ok]] - sent[ok]) / 1e6


def _step_yaw(t_s: float) -> float:
    """The head steps 12 deg left / right every 1.5 s (as measure chain's trace does)."""
    return math.radians(12.0) * (1 if int(t_s / 1.5) % 2 else -1)


def run_webxr_measure(
    duration_s: float = 15.0, runtime: RuntimeConfig | None = None, out_dir: Path = Path("out/measure-webxr")
) -> dict[str, Any]:
    """Both phases; returns the figures (also written to ``out_dir/measure_webxr.json``)."""
    from teleop_rt.demo.operator_client import OperatorClient, OperatorClientConfig
    from teleop_rt.demo.trace import OperatorTrace
    from teleop_rt.webxr.browser import EmulatedHeadset
    from teleop_rt.webxr.demo import HEAD, look
    from teleop_rt.webxr.link import WebXRConfig, webxr_link_config

    runtime = runtime or RuntimeConfig()
    out_dir.mkdir(parents=True, exist_ok=True)
    token = secrets.token_urlsafe(16)
    webxr = webxr_link_config(replace(runtime.link, port=0, token=token), WebXRConfig(config_dir=out_dir / "certificate"))
    loop = runtime.loop
    loop = replace(loop, supervisor=replace(loop.supervisor, stale_after_s=max(loop.supervisor.stale_after_s, 1.0)))
    rt = Runtime(replace(runtime, link=webxr.link, loop=loop))
    result: dict[str, Any] = {}
    with rt, _SamplePoller(rt.link) as poller:
        port = rt.link.port
        # ---- phase 1: the page on an emulated Quest
        print(
            f"teleop-rt measure webxr: {duration_s:g} s each of the WebXR page on an emulated Quest, the page in desktop mode, the Python client",
            file=sys.stderr,
            flush=True,
        )
        with EmulatedHeadset(f"https://127.0.0.1:{port}/", token, viewport=(640, 480)) as headset:
            headset.wait_for("s.link === 'open' && s.frames > 0")
            headset.enter_vr()
            headset.press("right", "a-button")
            headset.wait_for("s.mode === 'active'")
            poller.take()
            n_page = len(headset.page.evaluate("() => window.teleop.log().sends"))
            pitch = OperatorTrace().head_pitch_bias  # down at the table, as the Python client's trace
            t0 = time.monotonic()
            while (t := time.monotonic() - t0) < duration_s:
                headset.set_head(HEAD, look(_step_yaw(t), -pitch))
                headset.frames(1)
            page_rows = poller.take()
            log = _window(headset.page.evaluate("() => window.teleop.log()"), n_page)
            page_state = headset.state()
            # ---- phase 1b: the same page in desktop mode (no emulated headset: the browser's own frame loop)
            with EmulatedHeadset(f"https://127.0.0.1:{port}/", token, emulate=False, viewport=(640, 480), share=headset) as desk:
                desk.wait_for("s.link === 'open' && s.frames > 0")
                desk.page.keyboard.down("Space")  # engage (re-centre), as the headset's A
                desk.wait_for("s.mode === 'active'")
                desk.page.keyboard.up("Space")
                poller.take()
                n0 = len(desk.page.evaluate("() => window.teleop.log().sends"))
                time.sleep(duration_s)
                desk_rows = poller.take()
                desk_log = _window(desk.page.evaluate("() => window.teleop.log()"), n0)
                desk_state = desk.state()
        # ---- phase 2: the built-in Python client, same runtime, same wss://
        previous = os.environ.get("SSL_CERT_FILE")
        os.environ["SSL_CERT_FILE"] = str(webxr.certificate.cert_path)  # the client verifies the generated certificate
        try:

            def hook(t: float, state: Any) -> Any:
                from teleop_rt.measure.chain_stage import _with_head_yaw

                return _with_head_yaw(state, _step_yaw(t))

            client = OperatorClient(
                OperatorClientConfig(url=f"wss://127.0.0.1:{port}", token=token, rate_hz=72.0, log_limit=200_000),
                OperatorTrace(),
                hook=hook,
            )
            with client:
                time.sleep(1.0)  # engaged by its first samples (re-centre); let the stream settle
                poller.take()
                n_sends, n_frames = len(client.sends), len(client.frames)
                time.sleep(duration_s)
                py_rows = poller.take()
                py_sends, py_frames = client.sends[n_sends:], client.frames[n_frames:]
            if client.error:
                raise RuntimeError(f"the Python client failed: {client.error}")
        finally:
            if previous is None:
                os.environ.pop("SSL_CERT_FILE", None)
            else:
                os.environ["SSL_CERT_FILE"] = previous
    from video.packet import parse_header

    py_frame_rows = [(f.receive_ns, parse_header(f.header).operator_seq) for f in py_frames]
    page_frames = [(int(r[0]), int(r[1])) for r in log["received"]]  # every frame that arrived, as measure chain counts
    page_sends = [(int(s), int(t)) for s, t in log["sends"]]
    page_mtp = motion_to_photon_ms(page_sends, page_frames)
    texture = np.array([r[3] for r in log["frames"]], dtype=np.float64)
    page_mtp_texture = _mtp_to_texture(page_sends, log["frames"])
    py_mtp = motion_to_photon_ms(py_sends, py_frame_rows)
    page_iv, py_iv, desk_iv = intervals_ms(page_rows), intervals_ms(py_rows), intervals_ms(desk_rows)
    desk_frames = [(int(r[0]), int(r[1])) for r in desk_log["received"]]
    desk_sends = [(int(a), int(b)) for a, b in desk_log["sends"]]
    figures = {
        "page_sample_interval": Figure.of(page_iv),
        "desktop_page_sample_interval": Figure.of(desk_iv),
        "python_sample_interval": Figure.of(py_iv),
        "page_frame_receive_to_texture": Figure.of(texture),
        "desktop_page_frame_receive_to_texture": Figure.of([r[3] for r in desk_log["frames"]]),
        "page_motion_to_photon": Figure.of(page_mtp),
        "page_motion_to_photon_texture": Figure.of(page_mtp_texture),
        "desktop_page_motion_to_photon": Figure.of(motion_to_photon_ms(desk_sends, desk_frames)),
        "desktop_page_motion_to_photon_texture": Figure.of(_mtp_to_texture(desk_sends, desk_log["frames"])),
        "python_motion_to_photon": Figure.of(py_mtp),
    }
    added = figures["page_motion_to_photon"].median - figures["python_motion_to_photon"].median
    result = {
        "figures": {k: vars(v) for k, v in figures.items()},
        "page_sample_rate_hz": 1e3 / figures["page_sample_interval"].median if page_iv.size else math.nan,
        "page_sample_jitter_ms_std": float(np.std(page_iv)) if page_iv.size else math.nan,
        "python_sample_rate_hz": 1e3 / figures["python_sample_interval"].median if py_iv.size else math.nan,
        "python_sample_jitter_ms_std": float(np.std(py_iv)) if py_iv.size else math.nan,
        "page_xr_fps": page_state["renderFps"],
        "desktop_page_fps": desk_state["renderFps"],
        "desktop_page_sample_jitter_ms_std": float(np.std(desk_iv)) if desk_iv.size else math.nan,
        "desktop_added_motion_to_photon_median_ms": figures["desktop_page_motion_to_photon"].median
        - figures["python_motion_to_photon"].median,
        "page_added_motion_to_photon_median_ms": added,
        "budget_added_motion_to_photon_ms": BUDGET_ADDED_MTP_MS,
        "duration_s": duration_s,
    }
    (out_dir / "measure_webxr.json").write_text(json.dumps(result, indent=2) + "\n")
    return result


def _window(log: dict[str, list[list[float]]], first_send: int) -> dict[str, list[list[float]]]:
    """The page's log from its ``first_send``-th sample on: frames received before it belong to another
    connection's seqs (the runtime's operator head of the previous client) or to the warm-up."""
    sends = log["sends"][first_send:]
    if not sends:
        return {"sends": [], "received": [], "frames": []}
    t0 = sends[0][1]
    return {"sends": sends, "received": [r for r in log["received"] if r[0] >= t0], "frames": [r for r in log["frames"] if r[0] >= t0]}


def _mtp_to_texture(sends: list[tuple[int, int]], frames: list[list[float]]) -> np.ndarray:
    """Like :func:`motion_to_photon_ms`, to the frame's texture upload instead of its receive."""
    rows = [(int(r[0] + r[3] * 1e6), int(r[1])) for r in frames]
    return motion_to_photon_ms(sends, rows)


def print_report(result: dict[str, Any]) -> None:
    print(f"{'figure':40} {'median':>11} {'p99':>11} {'n':>6}")
    for name, f in result["figures"].items():
        print(f"{name:40} {f['median']:8.2f} {f['unit']} {f['p99']:8.2f} {f['unit']} {f['n']:6d}")
    print(
        f"page samples: {result['page_sample_rate_hz']:.1f} Hz (std of the interval {result['page_sample_jitter_ms_std']:.2f} ms; the emulated headset renders {result['page_xr_fps']} fps in software)"
    )
    print(
        f"desktop page: {result['desktop_page_fps']} fps, std of the sample interval {result['desktop_page_sample_jitter_ms_std']:.2f} ms; adds {result['desktop_added_motion_to_photon_median_ms']:+.2f} ms median motion-to-photon over the Python client"
    )
    print(f"python client samples: {result['python_sample_rate_hz']:.1f} Hz (std {result['python_sample_jitter_ms_std']:.2f} ms)")
    added, budget = result["page_added_motion_to_photon_median_ms"], result["budget_added_motion_to_photon_ms"]
    verdict = "holds" if added < budget else "MISSED"
    print(f"the page adds {added:+.2f} ms median motion-to-photon over the Python client (budget < {budget:g} ms: {verdict})")


def _cmd(args: argparse.Namespace) -> int:
    from teleop_rt.loop import LoopConfig
    from teleop_rt.webxr.browser import find_chromium

    if find_chromium() is None:
        print("teleop-rt: error: measure webxr needs Chromium: apt-get install chromium (or set TELEOP_RT_CHROMIUM)", file=sys.stderr)
        return 2
    result = run_webxr_measure(args.duration, RuntimeConfig(loop=LoopConfig(realtime=args.realtime)), args.out)
    print_report(result)
    print(f"wrote {args.out / 'measure_webxr.json'}")
    return 0


def register(stages: Any) -> None:
    """``teleop-rt measure webxr``."""
    from kinematics.support.cli_args import float_in

    p = stages.add_parser(
        "webxr", help="the WebXR page on an emulated Quest: sample rate, frame -> texture, motion-to-photon beside the Python client"
    )
    p.add_argument("--duration", type=float_in(3.0, 600.0, "a number of seconds"), default=15.0, help="seconds per phase (default 15)")
    p.add_argument("--out", type=Path, default=Path("out/measure-webxr"), help="folder of the JSON (default out/measure-webxr)")
    p.add_argument(
        "--realtime", action=argparse.BooleanOptionalAction, default=False, help="SCHED_FIFO for the loop where permitted (default off)"
    )
    p.set_defaults(func=_cmd)
