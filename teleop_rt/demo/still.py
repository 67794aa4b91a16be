"""One frame of the demo's MP4 as a JPEG (the README's picture): ``python -m teleop_rt.demo.still MP4 JPEG [--at F]``.

``--at``: where in the video, as a fraction of its length (default 0.6: the operator is engaged and moving).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path


def write_still(mp4: Path, out: Path, at: float = 0.6, quality: int = 85) -> tuple[int, int]:
    """Write the frame at fraction ``at`` of ``mp4`` to ``out`` (JPEG); returns (width, height).

    Raises:
        ValueError: ``at`` outside [0, 1], or the video has no frame to read.
    """
    import cv2

    if not 0.0 <= at <= 1.0:
        raise ValueError(f"--at must be in [0, 1], got {at}")
    video = cv2.VideoCapture(str(mp4))
    try:
        n = int(video.get(cv2.CAP_PROP_FRAME_COUNT))
        if n <= 0:
            raise ValueError(f"{mp4}: no frames (not a video?)")
        video.set(cv2.CAP_PROP_POS_FRAMES, min(n - 1, round(at * (n - 1))))
        ok, frame = video.read()
    finally:
        video.release()
    if not ok:
        raise ValueError(f"{mp4}: the frame at {at:g} of the video could not be read")
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), frame, [cv2.IMWRITE_JPEG_QUALITY, quality]):
        raise ValueError(f"{out}: could not be written")
    return int(frame.shape[1]), int(frame.shape[0])


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m teleop_rt.demo.still", description="one frame of the demo's MP4 as a JPEG")
    p.add_argument("mp4", type=Path, nargs="?", default=Path("out/demo/demo.mp4"), help="the demo's video (default out/demo/demo.mp4)")
    p.add_argument(
        "jpeg", type=Path, nargs="?", default=Path("docs/images/demo_frame.jpg"), help="output (default docs/images/demo_frame.jpg)"
    )
    p.add_argument("--at", type=float, default=0.6, help="where, as a fraction of the video's length (default 0.6)")
    args = p.parse_args(argv)
    try:
        w, h = write_still(args.mp4, args.jpeg, args.at)
    except ValueError as exc:
        p.error(str(exc))
    print(f"wrote {args.jpeg} ({w} x {h})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
