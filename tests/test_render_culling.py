"""The renderer's frustum culling (sim_backend/render.py): geoms out of view are left out, and the image is the same.

Real MuJoCo and llvmpipe/EGL: each pose is rendered with and without culling and compared pixel for pixel.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")

from collections.abc import Iterator  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from kinematics.description import RobotDescription  # noqa: E402
from sim_backend import HeadlessRenderer, RenderError  # noqa: E402
from sim_backend.scene import CAMERAS, HEAD_CAMERA, SimScene, build_scene  # noqa: E402

W, H = 160, 120  # the 640x480 stream's aspect, small: the comparison is what matters


@pytest.fixture(scope="module")
def scene(description: RobotDescription) -> SimScene:
    return build_scene(description)


@pytest.fixture()
def renderer(scene: SimScene) -> Iterator[HeadlessRenderer]:
    r = HeadlessRenderer(scene.model, W, H)
    try:
        yield r
    finally:
        r.close()


def _posed(scene: SimScene, q: np.ndarray) -> mujoco.MjData:
    data = mujoco.MjData(scene.model)
    data.qpos[scene.ids.qpos_adr] = q
    mujoco.mj_forward(scene.model, data)
    return data


def test_culling_leaves_the_image_unchanged_in_every_camera_and_pose(
    description: RobotDescription, scene: SimScene, renderer: HeadlessRenderer
) -> None:
    rng = np.random.default_rng(7)
    poses = [np.asarray(description.rest)] + [rng.uniform(description.lower, description.upper) for _ in range(8)]
    rgba = scene.model.geom_rgba.copy()
    culled_any = 0
    for q in poses:
        data = _posed(scene, q)
        for camera in CAMERAS:
            cid = scene.ids.camera_ids[camera]
            renderer.update_scene(data, cid, cull=False)
            full = renderer.render(W, H)
            assert renderer.culled == 0
            renderer.update_scene(data, cid)
            culled_any += renderer.culled
            np.testing.assert_array_equal(renderer.render(W, H), full, err_msg=f"{camera} at {q}")
    np.testing.assert_array_equal(scene.model.geom_rgba, rgba)  # the shared model is given back as it was
    assert culled_any > 0


def test_the_head_camera_at_rest_leaves_out_the_robot_behind_and_beside_it(
    description: RobotDescription, scene: SimScene, renderer: HeadlessRenderer
) -> None:
    data = _posed(scene, np.asarray(description.rest))
    cid = scene.ids.camera_ids[HEAD_CAMERA]
    renderer.update_scene(data, cid, cull=False)
    drawn = renderer._scene.ngeom
    renderer.update_scene(data, cid)
    assert renderer.culled > 0 and renderer._scene.ngeom == drawn - renderer.culled
    floor = scene.model.geom("floor").id
    kept = {renderer._scene.geoms[i].objid for i in range(renderer._scene.ngeom)}
    assert floor in kept  # a plane (bound 0) is never culled


def test_a_culled_scene_refuses_a_wider_image_until_updated_without_culling(
    description: RobotDescription, scene: SimScene, renderer: HeadlessRenderer
) -> None:
    data = _posed(scene, np.asarray(description.rest))
    cid = scene.ids.camera_ids[HEAD_CAMERA]
    renderer.update_scene(data, cid)
    renderer.render(W // 2, H)  # narrower: inside the culled view
    with pytest.raises(RenderError, match="wider"):
        renderer.render(W, H // 2)
    renderer.update_scene(data, cid, cull=False)
    assert renderer.render(W, H // 2).shape == (H // 2, W, 3)


def test_the_render_benchmark_times_every_variant_and_view(capsys: pytest.CaptureFixture[str]) -> None:
    from teleop_rt.measure.video_render import main

    assert main(["--frames", "2", "--rounds", "1", "--size", "64x48"]) == 0
    rows = [line.split() for line in capsys.readouterr().out.splitlines()[2:]]
    assert {(r[0], r[1]) for r in rows} == {(n, v) for n in ("before", "grid", "after") for v in ("ahead", "down")}
    assert all(float(r[2]) > 0 and int(r[4]) == 2 for r in rows)
    with pytest.raises(SystemExit):
        main(["--frames", "0"])
    with pytest.raises(SystemExit):
        main(["--size", "big"])
