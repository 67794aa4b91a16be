"""Offscreen rendering of the scene's cameras, headless.

OpenGL backend: ``MUJOCO_GL`` chooses it (``egl``, the default set here,
``osmesa`` or ``glfw``). EGL works on these machines without a display: on
the GPU one it uses the NVIDIA driver, elsewhere Mesa's llvmpipe. llvmpipe
would otherwise start one render thread per core and take every core from
the 120 Hz loop, so ``LP_NUM_THREADS=1`` is set (both with
``os.environ.setdefault``, so a caller's choice wins). The GL context is
created from the backend module directly, so this works even if ``mujoco``
was imported before ``MUJOCO_GL`` was set.

A :class:`HeadlessRenderer` owns one GL context, which is bound to the
thread that created it: create, use and close it in one thread.
Shadows, reflections, skybox, fog and haze are off (software rendering pays
for each), and so is multisampling (``SceneConfig.multisamples``).

Frustum culling: MuJoCo hands every geom to OpenGL, and llvmpipe transforms
each one's vertices even where none of its pixels is on screen (at the head
camera's rest view, the robot's own arms, torso and pedestal: 1.1 ms of a
2.7 ms render). :meth:`HeadlessRenderer.update_scene` leaves out the geoms
whose bounding sphere (``geom_rbound``, with a margin) lies wholly outside the
camera's view volume, so the image is the same pixel for pixel: what is left
out could not have drawn a pixel (no shadows, no reflections).
"""

from __future__ import annotations

import math
import os
import threading

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")

import mujoco  # noqa: E402  (after the environment defaults)
import numpy as np  # noqa: E402
from numpy.typing import NDArray  # noqa: E402

from kinematics.robot_interface import CameraIntrinsics  # noqa: E402
from sim_backend.errors import RenderError  # noqa: E402

_NONE = np.zeros(0, dtype=np.intp)

_CULL_MARGIN = 1.05  # the bounding spheres grown by 5 % (and 1 mm) before the test: rounding never culls a visible geom
_OFF_FLAGS = (
    mujoco.mjtRndFlag.mjRND_SHADOW,
    mujoco.mjtRndFlag.mjRND_REFLECTION,
    mujoco.mjtRndFlag.mjRND_SKYBOX,
    mujoco.mjtRndFlag.mjRND_FOG,
    mujoco.mjtRndFlag.mjRND_HAZE,
)


def camera_intrinsics(model: mujoco.MjModel, camera_id: int, width: int, height: int) -> CameraIntrinsics:
    """Pinhole intrinsics of a MuJoCo camera rendered at ``width`` x ``height``.

    MuJoCo's ``fovy`` is the vertical field of view and pixels are square,
    so ``fx = fy = (height / 2) / tan(fovy / 2)``. The principal point is the
    image centre in the convention where pixel ``(u, v)`` has its centre at
    integer coordinates (OpenCV's): ``((width - 1) / 2, (height - 1) / 2)``.
    Points are in the optical frame (z forward, x right, y down).

    Raises:
        RenderError: unknown camera id or non-positive size.
    """
    if not 0 <= camera_id < model.ncam:
        raise RenderError(f"camera id {camera_id} out of range [0, {model.ncam})")
    if width <= 0 or height <= 0:
        raise RenderError(f"image size must be positive, got {width}x{height}")
    f = 0.5 * height / math.tan(0.5 * math.radians(float(model.cam_fovy[camera_id])))
    return CameraIntrinsics(width=width, height=height, fx=f, fy=f, cx=0.5 * (width - 1), cy=0.5 * (height - 1))


def _gl_context_class() -> type:
    backend = os.environ.get("MUJOCO_GL", "egl").strip().lower()
    try:
        if backend == "egl":
            from mujoco.egl import GLContext
        elif backend == "osmesa":
            from mujoco.osmesa import GLContext
        elif backend == "glfw":
            from mujoco.glfw import GLContext
        else:
            raise RenderError(f"MUJOCO_GL={backend!r} is not supported here; use egl (headless), osmesa or glfw")
    except ImportError as exc:
        raise RenderError(f"OpenGL backend {backend!r} is unavailable: {exc}") from None
    return GLContext


class HeadlessRenderer:
    """Renders RGB (and segmentation) images of a model's cameras into numpy arrays.

    Usage per image: :meth:`update_scene` (reads ``MjData``: hold the lock
    that guards it, ~0.1 ms), then :meth:`render` (the GL work, no
    ``MjData`` access: release the lock first).
    """

    def __init__(self, model: mujoco.MjModel, max_width: int | None = None, max_height: int | None = None) -> None:
        """Create the GL context (current in the calling thread) and MuJoCo's render context.

        Args:
            model: the model to render; images up to its offscreen buffer size.
            max_width, max_height: largest image asked for (default: the offscreen buffer).

        Raises:
            RenderError: no OpenGL context could be created, or the size exceeds the buffer.
        """
        self._model = model
        buf_w, buf_h = int(model.vis.global_.offwidth), int(model.vis.global_.offheight)
        self._max_w = buf_w if max_width is None else int(max_width)
        self._max_h = buf_h if max_height is None else int(max_height)
        if self._max_w > buf_w or self._max_h > buf_h:
            raise RenderError(f"{self._max_w}x{self._max_h} exceeds the offscreen buffer {buf_w}x{buf_h} (SceneConfig.framebuffer)")
        self._thread = threading.get_ident()
        self._gl = None
        self._ctx: mujoco.MjrContext | None = None
        try:
            self._gl = _gl_context_class()(self._max_w, self._max_h)
            self._gl.make_current()
            self._ctx = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100.value)
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._ctx)
        except RenderError:
            raise
        except Exception as exc:  # EGL/GL failures surface as assorted exception types
            self.close()
            raise RenderError(f"cannot create an OpenGL context (MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}): {exc}") from None
        self._scene = mujoco.MjvScene(model, maxgeom=max(1000, 2 * model.ngeom))
        self._option = mujoco.MjvOption()
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._perturb = mujoco.MjvPerturb()
        self._culled_aspect = math.inf  # the widest aspect the scene's culling allows (update_scene)
        self.culled = 0  # geoms left out of the last update_scene
        self._rgb = np.empty((self._max_h, self._max_w, 3), dtype=np.uint8)  # read-back buffer, bottom row first

    @property
    def model(self) -> mujoco.MjModel:
        """The rendered model."""
        return self._model

    def update_scene(self, data: mujoco.MjData, camera_id: int, cull: bool = True) -> None:
        """Copy the geometry of ``data`` as seen from ``camera_id`` into the scene.

        ``data`` must have current kinematics (``mj_kinematics`` and
        ``mj_camlight``, or a step/forward) at the state to be shown.
        ``cull``: leave out the geoms wholly outside the view of an image of the
        renderer's maximum size's aspect (:meth:`render` refuses a wider one
        until the next update_scene without culling); the image is the same.

        Raises:
            RenderError: unknown camera id.
        """
        if not 0 <= camera_id < self._model.ncam:
            raise RenderError(f"camera id {camera_id} out of range [0, {self._model.ncam})")
        self._camera.fixedcamid = camera_id
        rgba = self._model.geom_rgba
        hidden = self._outside_view(data, camera_id) if cull else _NONE
        alpha = rgba[hidden, 3].copy()
        rgba[hidden, 3] = 0.0  # mjv_updateScene skips a geom of alpha 0; put back at once (the model is shared)
        try:
            mujoco.mjv_updateScene(
                self._model, data, self._option, self._perturb, self._camera, mujoco.mjtCatBit.mjCAT_ALL.value, self._scene
            )
        finally:
            rgba[hidden, 3] = alpha
        self._culled_aspect = self._max_w / self._max_h if cull else math.inf
        self.culled = int(hidden.size)
        for flag in _OFF_FLAGS:
            self._scene.flags[flag] = 0

    def _outside_view(self, data: mujoco.MjData, camera_id: int) -> NDArray[np.intp]:
        """Geoms whose bounding sphere is wholly outside the perspective view volume of ``camera_id`` (none for
        an orthographic camera or one with a sensor size; planes, whose bound is 0, are always kept)."""
        m = self._model
        if int(m.cam_projection[camera_id]) != 0 or np.any(m.cam_sensorsize[camera_id] > 0):
            return _NONE
        # geom centres in the camera frame (x right, y up, looking along -z): rows of R^T (c - o)
        p = (data.geom_xpos - data.cam_xpos[camera_id]) @ data.cam_xmat[camera_id].reshape(3, 3)
        r = m.geom_rbound * _CULL_MARGIN + 1e-3
        ty = math.tan(0.5 * math.radians(float(m.cam_fovy[camera_id])))
        tx = ty * self._max_w / self._max_h
        x, y, z = p[:, 0], p[:, 1], p[:, 2]
        out = z > r  # behind the camera
        for t, u in ((tx, x), (ty, y)):  # each side plane through the eye: outward unit normal (+-cos, sin) in (u, z)
            c, s_ = 1.0 / math.sqrt(1.0 + t * t), t / math.sqrt(1.0 + t * t)
            out |= (u * c + z * s_ > r) | (-u * c + z * s_ > r)
        groups = np.asarray(self._option.geomgroup, dtype=bool)
        g = m.geom_group
        drawn = (g >= 0) & (g < groups.size) & groups[np.clip(g, 0, groups.size - 1)] & (m.geom_rgba[:, 3] > 0)
        out &= drawn & (m.geom_rbound > 0)  # only what would be drawn (``culled`` counts it)
        return np.flatnonzero(out)

    def render(self, width: int, height: int, out: NDArray[np.uint8] | None = None) -> NDArray[np.uint8]:
        """Render the last updated scene.

        Args:
            width, height: image size, at most the renderer's maximum.
            out: (height, width, 3) uint8 array to write into (allocated if None).

        Returns:
            (height, width, 3) uint8 RGB, top row first.

        Raises:
            RenderError: closed, wrong thread, size too large, or a bad ``out``.
        """
        self._check(width, height)
        if width / height > self._culled_aspect * (1 + 1e-9):
            raise RenderError(f"{width}x{height} is wider than the view update_scene culled for; update_scene(cull=False) first")
        if out is None:
            out = np.empty((height, width, 3), dtype=np.uint8)
        elif out.shape != (height, width, 3) or out.dtype != np.uint8:
            raise RenderError(f"out must be ({height}, {width}, 3) uint8, got {out.shape} {out.dtype}")
        rect = mujoco.MjrRect(0, 0, width, height)
        buf = self._rgb[:height, :width] if (width, height) == (self._max_w, self._max_h) else np.empty((height, width, 3), dtype=np.uint8)
        mujoco.mjr_render(rect, self._scene, self._ctx)
        mujoco.mjr_readPixels(buf, None, rect, self._ctx)
        np.copyto(out, buf[::-1])
        return out

    def render_segmentation(self, width: int, height: int) -> NDArray[np.int32]:
        """Render geom ids of the last updated scene.

        Returns:
            (height, width) int32: the geom id seen at each pixel, -1 for background.

        Raises:
            RenderError: closed, wrong thread, or size too large.
        """
        self._check(width, height)
        flags = self._scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = 1
        flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 1
        try:
            rgb = self.render(width, height).astype(np.int64)
        finally:
            flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = 0
            flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 0
        segid = rgb[..., 0] + (rgb[..., 1] << 8) + (rgb[..., 2] << 16)  # 0 = background, else scene geom index + 1
        lut = np.full(self._scene.ngeom + 1, -1, dtype=np.int32)
        for i in range(self._scene.ngeom):
            g = self._scene.geoms[i]
            if g.objtype == mujoco.mjtObj.mjOBJ_GEOM and g.segid >= 0:
                lut[g.segid + 1] = g.objid
        return lut[np.clip(segid, 0, self._scene.ngeom)]

    def close(self) -> None:
        """Free the render and GL contexts (in the creating thread); idempotent."""
        if self._ctx is not None and self._gl is not None:
            try:
                self._gl.make_current()
                self._ctx.free()
            except Exception:  # freeing on a lost context: nothing left to free
                pass
        self._ctx = None
        if self._gl is not None:
            try:
                self._gl.free()
            except Exception:
                pass
        self._gl = None

    def _check(self, width: int, height: int) -> None:
        if self._ctx is None or self._gl is None:
            raise RenderError("renderer is closed")
        if threading.get_ident() != self._thread:
            raise RenderError("a GL context is bound to the thread that created it; render from that thread")
        if not (0 < width <= self._max_w and 0 < height <= self._max_h):
            raise RenderError(f"{width}x{height} outside 1..{self._max_w}x1..{self._max_h}")
        self._gl.make_current()

    def __enter__(self) -> HeadlessRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
