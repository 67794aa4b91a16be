"""The demo's process layout (``teleop-rt demo``, ``--layout processes``) as data, and its picture.

The demo starts its children from the module names here (:data:`OPERATOR_MODULE`, :data:`COMPOSER_MODULE`; the
stand-in is ``python -m drivers sim``, ``teleop_rt.standin``), and the Zenoh keys are built by the drivers'
own :class:`drivers.protocol.Keys`, so the picture the README shows is drawn from what runs.

``python -m teleop_rt.demo.layout docs/images/process_layout.png`` redraws it (matplotlib, Agg).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from drivers.protocol import Keys
from teleop_rt.link_wire import LINK_MODULE
from teleop_rt.video_wire import LIVELINESS_NAME, VideoKeys

OPERATOR_MODULE = "teleop_rt.demo.operator_process"  # the built-in operator (a headset stand-in)
COMPOSER_MODULE = "teleop_rt.demo.composer"  # decodes both camera streams, writes the MP4
STANDIN_COMMAND = "python -m drivers sim"  # the MuJoCo stand-in (teleop_rt.standin.StandInProcess)
VIDEO_MODULE = "teleop_rt.video_process"  # the video pipeline (teleop_rt.video_link.VideoProcess starts it)


@dataclass(frozen=True)
class Process:
    """One OS process of the layout: its command and what runs inside it."""

    name: str
    command: str
    inside: tuple[str, ...]


@dataclass(frozen=True)
class Link:
    """What flows from one process to another, and over what."""

    source: str
    target: str
    transport: str
    what: str


def demo_layout(keys: Keys | None = None) -> tuple[list[Process], list[Link]]:
    """The processes of ``teleop-rt demo`` and the links between them."""
    k = keys or Keys()
    v = VideoKeys()
    processes = [
        Process(
            "loop",
            "teleop-rt demo",
            (
                "control loop thread (SCHED_FIFO 50)",
                "link proxy (copies the sample slot)",
                "video link (forwards packets)",
                "command publisher thread",
                "its other threads: SCHED_FIFO 10",
            ),
        ),
        Process("video", f"python -m {VIDEO_MODULE}", ("raw frame (shm)", "robot head at capture", "screen correction", "JPEG encode")),
        Process("link", f"python -m {LINK_MODULE}", ("operator link (WebSocket server)", "both protocols, parsing", "status, frames out")),
        Process("operator", f"python -m {OPERATOR_MODULE}", ("synthesised head, hands, face", "v1 client, 72 Hz")),
        Process("standin", STANDIN_COMMAND, ("MuJoCo physics", "head + outside cameras", "CommandFollower (limits)", "raw + JPEG frames")),
        Process("composer", f"python -m {COMPOSER_MODULE}", ("decodes both streams", "composes, encodes", "out/demo/demo.mp4")),
    ]
    links = [
        Link("operator", "link", "WebSocket", "v1 samples"),
        Link("link", "operator", "WebSocket", "status, compensated frames"),
        Link("link", "loop", "shared memory", "the newest sample and events"),
        Link("loop", "link", "shared memory", "status and frames"),
        Link("loop", "standin", "Zenoh", k.commands("<group>")),
        Link("standin", "loop", "Zenoh", f"{k.joint_states}, {k.liveliness('sim')} (liveliness)"),
        Link("standin", "video", "Zenoh", f"{k.joint_states}, {k.raw_image('head')}"),
        Link("video", "loop", "Zenoh", f"{v.frame}, {v.robot_head}, {k.liveliness(LIVELINESS_NAME)} (liveliness)"),
        Link("loop", "video", "Zenoh", f"{v.control}"),
        Link("standin", "composer", "Zenoh", f"{k.image('head')}, {k.image('overview')}"),
        Link("loop", "composer", "stdin", "the loop's mode"),
    ]
    return processes, links


# Where each process sits on the picture (axes fraction): the loop in the middle, the robot side right.
_PLACES = {
    "operator": (0.42, 0.93),
    "link": (0.12, 0.72),
    "loop": (0.36, 0.39),
    "standin": (0.84, 0.85),
    "video": (0.6, 0.08),
    "composer": (0.86, 0.4),
}


def draw(path: Path, keys: Keys | None = None) -> Path:
    """The layout as a PNG (about 1200 x 700 px)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    processes, links = demo_layout(keys)
    fig, ax = plt.subplots(figsize=(12, 7), dpi=100)
    ax.set_axis_off()
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    colours = {"WebSocket": "tab:blue", "Zenoh": "tab:green", "stdin": "tab:gray", "shared memory": "tab:purple"}
    boxes = {}
    for p in processes:
        x, y = _PLACES[p.name]
        text = f"{p.command}\n" + "\n".join(f"· {line}" for line in p.inside)
        boxes[p.name] = ax.text(
            x,
            y,
            text,
            ha="center",
            va="center",
            fontsize=9,
            family="monospace",
            bbox={"boxstyle": "round,pad=0.6", "facecolor": "#fff7e0" if p.name == "loop" else "#eef3fb", "edgecolor": "#555"},
        )
    fig.canvas.draw()  # the boxes' extents, for the arrows to end at their edges
    rad = 0.18  # each arrow bows to its right: the two directions between a pair of processes stay apart
    for link in links:
        (x0, y0), (x1, y1) = _PLACES[link.source], _PLACES[link.target]
        ax.annotate(
            "",
            xy=(x1, y1),
            xytext=(x0, y0),
            xycoords="axes fraction",
            arrowprops={
                "arrowstyle": "-|>",
                "color": colours[link.transport],
                "lw": 1.6,
                "connectionstyle": f"arc3,rad={rad}",
                "patchA": boxes[link.source].get_bbox_patch(),
                "patchB": boxes[link.target].get_bbox_patch(),
                "shrinkA": 4,
                "shrinkB": 4,
            },
        )
        # arc3's control point is the chord's middle + rad * (dy, -dx); the curve's peak is half way there
        mx, my = (x0 + x1) / 2 + rad * 0.55 * (y1 - y0), (y0 + y1) / 2 - rad * 0.55 * (x1 - x0)
        label = f"{link.transport}: " + ",\n".join(link.what.split(", "))
        ax.text(
            mx,
            my,
            label,
            fontsize=7.5,
            ha="center",
            va="center",
            color=colours[link.transport],
            bbox={"facecolor": "white", "edgecolor": "none", "alpha": 0.9, "pad": 1},
        )
    ax.set_title("teleop-rt demo: six processes (--layout processes)", fontsize=12)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)
    return path


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m teleop_rt.demo.layout", description="draw the demo's process layout")
    p.add_argument(
        "png",
        type=Path,
        nargs="?",
        default=Path("docs/images/process_layout.png"),
        help="output PNG (default docs/images/process_layout.png)",
    )
    args = p.parse_args(argv)
    print(f"wrote {draw(args.png)}", file=sys.stdout)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
