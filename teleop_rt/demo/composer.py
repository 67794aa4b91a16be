"""The demo's video composer, in a process of its own: ``python -m teleop_rt.demo.composer``.

It subscribes to the stand-in's head and outside cameras over Zenoh (the
``CompressedImage`` keys every camera driver publishes), puts each pair side
by side with the loop's mode written on it, and writes the MP4. Decoding two
JPEG streams and encoding an MP4 is the heaviest work of the demo: here it
shares no interpreter lock with the control loop.

Protocol with its parent: arguments name the Zenoh endpoint, namespace,
output file, rate and duration; it prints ``composer: ready`` once subscribed
and, at the end, one JSON line ``{"frames": N, "error": ..., "images": {...}, "realtime": {...}}`` (``realtime``:
the scheduling it runs with, ``--realtime``, drivers.realtime). Lines on its
stdin ``mode <name>`` set the mode shown (the parent forwards the loop's).
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import cast

import numpy as np
from numpy.typing import NDArray

READY_LINE = "composer: ready"
HEAD, OUTSIDE = "head", "overview"


class _Latest:
    """The newest JPEG of each camera (callback threads write, the composing loop reads)."""

    def __init__(self) -> None:
        self.jpeg: dict[str, bytes] = {}
        self.count: dict[str, int] = {HEAD: 0, OUTSIDE: 0}


def compose(head: NDArray[np.uint8], outside: NDArray[np.uint8], t_s: float, mode: str) -> NDArray[np.uint8]:
    """Head camera beside the outside view (RGB in), BGR out, labelled."""
    import cv2

    left = cv2.cvtColor(head, cv2.COLOR_RGB2BGR)
    right = cv2.cvtColor(outside, cv2.COLOR_RGB2BGR)
    if right.shape != left.shape:
        right = cv2.resize(right, (left.shape[1], left.shape[0]))
    frame = cast(NDArray[np.uint8], np.hstack([left, right]))  # OpenCV keeps the uint8 it is given; its stubs do not say so
    cv2.putText(frame, f"t={t_s:5.1f}s  {mode}", (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 2, cv2.LINE_AA)
    cv2.putText(frame, "head camera", (10, left.shape[0] - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    cv2.putText(
        frame, "outside view", (left.shape[1] + 10, left.shape[0] - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA
    )
    return frame


def run(connect: str, namespace: str, out: Path, fps: float, duration_s: float) -> dict[str, object]:
    """Compose for ``duration_s`` (or until stdin closes); returns the summary."""
    import cv2
    import zenoh

    from drivers.imaging import decode_jpeg
    from drivers.protocol import Keys, ProtocolError, decode_compressed_image
    from drivers.session import session_config

    keys = Keys(namespace)
    latest = _Latest()
    mode = ["starting"]
    closed = threading.Event()

    def on_image(camera: str) -> Callable[[zenoh.Sample], None]:
        def handle(sample: zenoh.Sample) -> None:
            try:
                latest.jpeg[camera] = decode_compressed_image(sample.payload.to_bytes()).data
                latest.count[camera] += 1
            except ProtocolError:
                pass

        return handle

    def read_modes() -> None:
        for line in sys.stdin:
            if line.startswith("mode "):
                mode[0] = line[5:].strip()[:32]
        closed.set()

    session = zenoh.open(session_config(None, connect=(connect,)))
    writer = None
    frames, error = 0, None
    try:
        subs = [session.declare_subscriber(keys.image(c), on_image(c)) for c in (HEAD, OUTSIDE)]
        threading.Thread(target=read_modes, name="composer-modes", daemon=True).start()
        print(READY_LINE, flush=True)
        t0 = time.monotonic()
        period = 1.0 / fps
        k, shown = 0, (0, 0)
        while time.monotonic() - t0 < duration_s and not closed.is_set():
            pair = (latest.count[HEAD], latest.count[OUTSIDE])
            if pair != shown and HEAD in latest.jpeg and OUTSIDE in latest.jpeg:
                shown = pair
                try:
                    frame = compose(decode_jpeg(latest.jpeg[HEAD]), decode_jpeg(latest.jpeg[OUTSIDE]), time.monotonic() - t0, mode[0])
                except ValueError as exc:  # a corrupt JPEG: skip the frame
                    error = f"decode: {exc}"
                else:
                    if writer is None:
                        h, w = frame.shape[:2]
                        writer = cv2.VideoWriter(str(out), cv2.VideoWriter.fourcc(*"mp4v"), fps, (w, h))
                    writer.write(frame)
                    frames += 1
            k += 1
            delay = t0 + k * period - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        for s in subs:
            s.undeclare()
    finally:
        if writer is not None:
            writer.release()
        session.close()  # a session with callback subscribers hangs at exit unless closed
    return {"frames": frames, "error": error, "images": dict(latest.count)}


def main(argv: Sequence[str] | None = None) -> int:
    from drivers.realtime import add_realtime_argument, apply_process_realtime
    from drivers.testing import exit_with_parent

    exit_with_parent()
    p = argparse.ArgumentParser(prog="python -m teleop_rt.demo.composer", description="the demo's MP4 composer (a child of teleop-rt demo)")
    p.add_argument("--connect", required=True, help="Zenoh endpoint of the stand-in, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--namespace", default="robot")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--duration", type=float, required=True)
    add_realtime_argument(p)
    args = p.parse_args(argv)
    if not (0 < args.fps <= 240 and 0 < args.duration <= 86400):
        p.error("--fps must be in (0, 240] and --duration in (0, 86400]")
    realtime = apply_process_realtime(args.realtime)  # before the Zenoh session's threads: they inherit it
    summary = run(args.connect, args.namespace, args.out, args.fps, args.duration)
    summary["realtime"] = realtime
    print(json.dumps(summary), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
