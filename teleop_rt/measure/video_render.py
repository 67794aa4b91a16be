"""The stand-in's head-camera render alone: ``python -m teleop_rt.measure.video_render``.

What the stand-in's render thread does per frame (``HeadlessRenderer.update_scene``, then ``render``: the GL work,
the read-back and the flip), timed over ``--frames`` renders per variant, the variants interleaved in rounds so
that a change of the machine's load falls on all of them:

- ``before``: the floor's render grid at 0.05 m (25 600 quads), no culling (the renderer until issue #13's sixth
  session);
- ``grid``: the floor at the scene's grid (0.25 m), no culling;
- ``after``: the scene's grid and frustum culling (what the stand-in renders).

Each at two views of the head camera: ``ahead`` (the rest pose: floor and far wall of the room in view) and
``down`` (the neck pitched 0.5 rad: the table and both hands). One GL context per variant, in this thread;
``LP_NUM_THREADS`` as the environment says (1 by default, as the stand-in). Not a budget: the diagnostic behind the
render's choices (docs/video_stream.md, "The stand-in's render"); the machine is shared, so ``uptime``'s load is
printed.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Sequence

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from kinematics.description import load_description  # noqa: E402
from kinematics.support.samples import summarise  # noqa: E402
from sim_backend import HeadlessRenderer  # noqa: E402
from sim_backend.scene import HEAD_CAMERA, build_scene  # noqa: E402

OLD_FLOOR_GRID = 0.05  # [m] the floor plane's render grid before
VIEWS = {"ahead": 0.0, "down": 0.5}  # the neck's pitch [rad]


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m teleop_rt.measure.video_render", description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=60, help="renders per variant and view in each round (default 60)")
    p.add_argument("--rounds", type=int, default=3, help="interleaved rounds (default 3)")
    p.add_argument("--size", default="640x480", metavar="WxH", help="image size (default 640x480, the stream's)")
    args = p.parse_args(argv)
    try:
        width, height = (int(v) for v in args.size.split("x"))
    except ValueError:
        p.error(f"--size must be WxH, got {args.size!r}")
    if not (1 <= args.frames <= 100_000 and 1 <= args.rounds <= 1000 and 0 < width <= 4096 and 0 < height <= 4096):
        p.error("--frames in [1, 100000], --rounds in [1, 1000], --size within 4096x4096")
    description = load_description()
    scene = build_scene(description)
    model = scene.model
    floor = model.geom("floor").id
    grid = float(model.geom_size[floor][2])
    model.vis.global_.offwidth, model.vis.global_.offheight = max(width, 1), max(height, 1)
    renderers: dict[str, tuple[HeadlessRenderer, bool]] = {}
    for name, floor_grid, cull in (("before", OLD_FLOOR_GRID, False), ("grid", grid, False), ("after", grid, True)):
        model.geom_size[floor][2] = floor_grid  # a plane's grid is drawn into the GL context when it is made
        renderers[name] = (HeadlessRenderer(model, width, height), cull)
    model.geom_size[floor][2] = grid
    cid = scene.ids.camera_ids[HEAD_CAMERA]
    datas = {}
    for view, pitch in VIEWS.items():
        data = mujoco.MjData(model)
        q = np.array(description.rest, dtype=np.float64)
        q[description.joint_names.index("neck_pitch")] = pitch
        data.qpos[scene.ids.qpos_adr] = q
        mujoco.mj_forward(model, data)
        datas[view] = data
    times: dict[tuple[str, str], list[float]] = {(n, v): [] for n in renderers for v in VIEWS}
    try:
        for _ in range(args.rounds):
            for (name, view), samples in times.items():
                renderer, cull = renderers[name]
                for i in range(args.frames + 2):
                    t0 = time.perf_counter()
                    renderer.update_scene(datas[view], cid, cull=cull)
                    renderer.render(width, height)
                    if i >= 2:  # the first of a batch warms the context's caches
                        samples.append((time.perf_counter() - t0) * 1e3)
    finally:
        for renderer, _ in renderers.values():
            renderer.close()
    print(f"== the head camera's render alone, {width}x{height}, LP_NUM_THREADS={os.environ.get('LP_NUM_THREADS')}, load {_load()}")
    print(f"{'variant':10s} {'view':6s} {'median ms':>10s} {'p99 ms':>8s} {'n':>6s}  ratio to before (median)")
    for view in VIEWS:
        base = summarise(times[("before", view)]).median
        for name in renderers:
            s = summarise(times[(name, view)])
            print(f"{name:10s} {view:6s} {s.median:10.3f} {s.p99:8.3f} {s.n:6d}  {s.median / base:.2f}")
    return 0


def _load() -> str:
    try:
        with open("/proc/loadavg") as f:
            return " ".join(f.read().split()[:3])
    except OSError:
        return "unknown"


if __name__ == "__main__":
    sys.exit(main())
