"""The MuJoCo scene, built from the same robot description as the IK.

:func:`build_scene` loads the description's URDF into an ``MjSpec`` (static
links kept as bodies, so every frame the runtime names, such as the head
camera and the face screen, is a MuJoCo body), adds one position servo per
description joint, a head camera, a face camera and an overview camera, the
eye display, a floor, a table and the mouse prop, and compiles it.

Servo design (all joints, one rule, no per-robot tables):

- Each joint's inertia ``I`` is sampled over a fixed set of configurations
  (the rest pose plus seeded random ones within the limits); the joint gets
  an armature (reflected rotor inertia, as geared servos have) of
  ``armature_ratio`` times its mean inertia.
- ``kp = I_max * w^2`` and ``kv = 2 * zeta * I_max * w`` with ``I_max`` the
  largest sampled inertia plus armature: critically damped at that inertia,
  over-damped at every smaller one, so no pose overshoots; the slow pole
  ``kp / kv = w / (2 zeta)`` is the same for all inertias (20 rad/s with the
  defaults, 2 % settling in ~0.2 s).
- The force is clamped to the URDF ``effort`` (MuJoCo reads it as the
  joint's actuator force range).
- Gravity is compensated by MuJoCo's body ``gravcomp`` (as the Kinova and
  servo firmware do), so the servos need not fight it and hold any pose.
- Velocity feed-forward is folded into the position target:
  ``ctrl = q_d + (kv / kp) * v_d`` gives ``kp (q_d - q) + kv (v_d - qdot)``
  exactly with one actuator (see :attr:`ServoGains.lead_time`).
- Implicit-fast integration treats the damping implicitly; the stiffness is
  explicit, stable while ``w_max * dt`` is well below 2, which
  :attr:`ServoGains.max_frequency` lets a test check.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import mujoco
import numpy as np
from numpy.typing import NDArray

from kinematics.description import RobotDescription
from sim_backend.errors import SceneError, SimConfigError
from sim_backend.eyes import SIDES, EyeLayout, eye_geoms, screen_placement

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]

HEAD_CAMERA = "head"  # the camera the runtime streams (CameraFrame.camera)
OVERVIEW_CAMERA = "overview"  # outside view of robot, table and mouse, for the demo
FACE_CAMERA = "face"  # looks back at the face display, for checking expressions
CAMERAS = (HEAD_CAMERA, OVERVIEW_CAMERA, FACE_CAMERA)

MOUSE_BODY = "mouse"
TABLE_BODY = "table"

_SCENE_GROUP = 2  # geom group of the props (group 3, hidden by default, holds robot collision geoms)
_HIDDEN_GROUP = 3


@dataclass(frozen=True)
class SceneConfig:
    """What the scene holds and how its servos behave. SI units."""

    timestep: float = 0.002  # [s] 500 Hz: w_max * dt ~ 0.2 for the default servos; ~25 us per step here
    servo_frequency: float = 40.0  # [rad/s] natural frequency at a joint's largest inertia: settles in ~0.15-0.2 s
    servo_damping_ratio: float = 1.0  # critically damped at the largest inertia, over-damped below: never overshoots
    armature_ratio: float = 0.3  # reflected rotor inertia / mean link inertia: narrows the pose-dependent inertia range
    min_armature: float = 2e-4  # [kg m^2] floor for tiny links (the ears' 1e-4 kg m^2 would make the stiffest servo)
    inertia_samples: int = 64  # configurations sampled for each joint's inertia range (seeded, same model every build)
    gravity_compensation: bool = True  # gravcomp on robot bodies, as real servo firmware does: no sag, no windup
    contacts: bool = False  # the IK keeps self-collision margins; without contacts physics is cheaper and cannot jam
    head_camera_fovy: float = 60.0  # [deg] vertical field of view: a webcam-like 60 x 76 deg at 4:3
    face_camera_distance: float = 0.35  # [m] in front of the face screen; the 0.2 m wide face fills ~2/3 of the view
    face_camera_fovy: float = 40.0  # [deg]
    overview_position: tuple[float, float, float] = (2.1, -1.5, 1.75)  # [m] front-right of the robot, above the table
    overview_target: tuple[float, float, float] = (0.45, 0.0, 0.95)  # [m] between the robot's chest and the table
    overview_fovy: float = 45.0  # [deg] robot, table and mouse all in view
    table_center: tuple[float, float] = (0.75, 0.0)  # [m] in front of the 0.36 m pedestal, inside the arms' reach
    table_size: tuple[float, float] = (0.6, 1.0)  # [m] x (depth) by y (width)
    table_height: float = 0.75  # [m] of the top surface: a desk, below the hands' rest height (0.98 m)
    framebuffer: tuple[int, int] = (640, 480)  # (width, height) of the offscreen buffer: the largest image rendered
    multisamples: int = 0  # MSAA off: software GL (llvmpipe) pays per sample, and the video is compressed anyway
    eyes: EyeLayout = field(default_factory=EyeLayout)  # where the eyes sit on the face screen

    def __post_init__(self) -> None:
        for name in (
            "timestep",
            "servo_frequency",
            "servo_damping_ratio",
            "armature_ratio",
            "min_armature",
            "head_camera_fovy",
            "face_camera_distance",
            "face_camera_fovy",
            "overview_fovy",
            "table_height",
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
                raise SimConfigError(f"scene.{name}", f"must be a finite number > 0, got {value!r}")
        for name in ("head_camera_fovy", "face_camera_fovy", "overview_fovy"):
            if not getattr(self, name) < 170.0:
                raise SimConfigError(f"scene.{name}", "must be < 170 deg")
        if round(self.timestep * 1e9) < 1000:
            raise SimConfigError("scene.timestep", "must be at least 1 us")
        if self.servo_frequency * self.timestep > 0.5:
            raise SimConfigError(
                "scene.servo_frequency", f"{self.servo_frequency} rad/s is too stiff for a {self.timestep} s step (w*dt > 0.5)"
            )
        if not isinstance(self.inertia_samples, int) or self.inertia_samples < 0:
            raise SimConfigError("scene.inertia_samples", "must be an int >= 0")
        if not isinstance(self.multisamples, int) or self.multisamples < 0:
            raise SimConfigError("scene.multisamples", "must be an int >= 0")
        w, h = self.framebuffer
        if not (isinstance(w, int) and isinstance(h, int) and w > 0 and h > 0):
            raise SimConfigError("scene.framebuffer", f"expected (width, height) > 0, got {self.framebuffer!r}")
        if not all(s > 0 for s in self.table_size):
            raise SimConfigError("scene.table_size", "must be > 0")

    @property
    def timestep_ns(self) -> int:
        """The timestep in integer nanoseconds (the model uses exactly this)."""
        return int(round(self.timestep * 1e9))

    def table_bounds(self, margin: float = 0.0) -> tuple[float, float, float, float]:
        """``(x_min, x_max, y_min, y_max)`` [m] of the table top in the world, shrunk by ``margin``.

        Raises:
            SimConfigError: the margin leaves nothing of the table.
        """
        cx, cy = self.table_center
        hx, hy = 0.5 * self.table_size[0] - margin, 0.5 * self.table_size[1] - margin
        if hx <= 0 or hy <= 0:
            raise SimConfigError("mouse.margin", f"{margin} m leaves nothing of a {self.table_size} m table")
        return (cx - hx, cx + hx, cy - hy, cy + hy)


@dataclass(frozen=True)
class ServoGains:
    """The position servos, per joint in the description's order.

    Attributes:
        kp: (n,) [N m/rad] stiffness.
        kv: (n,) [N m s/rad] damping.
        armature: (n,) [kg m^2] added reflected inertia.
        inertia_max: (n,) [kg m^2] largest sampled joint inertia, armature included.
        lead_time: [s] ``kv / kp`` (the same for every joint): ``ctrl = q_d + lead_time * v_d``
            turns the velocity feed-forward into the position target.
        max_frequency: [rad/s] highest natural frequency of ``M^-1 Kp`` over the sampled
            configurations; ``max_frequency * timestep`` must stay well below 2.
    """

    kp: FloatArray
    kv: FloatArray
    armature: FloatArray
    inertia_max: FloatArray
    lead_time: float
    max_frequency: float


@dataclass(frozen=True)
class SceneIds:
    """MuJoCo indices, the joint arrays in the description's canonical order."""

    joint_ids: IntArray  # (n,)
    qpos_adr: IntArray  # (n,) into data.qpos
    dof_adr: IntArray  # (n,) into data.qvel / qfrc_*
    actuator_ids: IntArray  # (n,) into data.ctrl
    body_ids: Mapping[str, int]  # URDF link name -> body id (static links kept)
    base_body_id: int
    camera_ids: Mapping[str, int]  # HEAD_CAMERA, OVERVIEW_CAMERA, FACE_CAMERA -> camera id
    screen_geom_id: int
    eye_geom_ids: Mapping[str, tuple[int, int, int]]  # "left"/"right" -> (eye, upper lid, lower lid)
    mouse_body_id: int
    mouse_mocap_id: int
    mouse_geom_ids: tuple[int, ...]


@dataclass(frozen=True)
class SimScene:
    """A compiled scene and what the backend needs to drive it.

    Attributes:
        model: the compiled model (eye geoms are rewritten at run time).
        ids: indices of joints, actuators, cameras, eyes, mouse.
        gains: the servos.
        config: the configuration it was built from.
        T_world_base: (4, 4) pose of the description's base frame in the world (constant: fixed base).
        table_top_z: [m] height of the table surface in the world.
    """

    model: mujoco.MjModel
    ids: SceneIds
    gains: ServoGains
    config: SceneConfig
    T_world_base: FloatArray
    table_top_z: float


def build_model(description: RobotDescription, config: SceneConfig = SceneConfig()) -> mujoco.MjModel:
    """The compiled MuJoCo model of :func:`build_scene` (when the indices are not needed)."""
    return build_scene(description, config).model


def build_scene(description: RobotDescription, config: SceneConfig = SceneConfig()) -> SimScene:
    """Build and compile the stand-in robot's scene.

    Args:
        description: the robot (URDF, joints in canonical order, limits, frames).
        config: servos, cameras, table, eyes.

    Returns:
        The compiled model with its indices and servo gains.

    Raises:
        SceneError: the URDF does not load, a description joint or frame is
            missing from it, or the servos would be unstable at this timestep.
    """
    spec = _load_urdf(description)
    link_names = [b.name for b in spec.bodies if b.name and b.name != "world"]
    for joint in description.joint_names:
        if spec.joint(joint) is None:
            raise SceneError(f"joint {joint!r} of the description is not in {description.urdf_path.name}")
    for frame in (description.base_frame, *vars(description.frames).values()):
        if spec.body(frame) is None:
            raise SceneError(f"frame {frame!r} is not a body of the MuJoCo model (was it fused?)")

    _configure_options(spec, config)
    _configure_robot(spec, description, config, link_names)
    _add_environment(spec, config)
    _add_table(spec, config)
    _add_mouse(spec)
    _add_face(spec, description, config.eyes)
    _add_cameras(spec, description, config)

    model = _compile(spec)
    gains = _servo_gains(model, description, config)
    for i, joint in enumerate(description.joint_names):
        spec.joint(joint).armature = float(gains.armature[i])
    _add_servos(spec, model, description, gains)
    model = _compile(spec)
    if gains.max_frequency * config.timestep > 1.0:
        raise SceneError(f"servos too stiff for the timestep: w_max * dt = {gains.max_frequency * config.timestep:.2f} (> 1)")

    ids = _collect_ids(model, description, link_names)
    for gids in ids.eye_geom_ids.values():
        # The compiler marks geoms whose rotation equals the body's as "same frame" and then
        # ignores geom_quat in the kinematics; the eyes rotate at run time, so clear the mark.
        model.geom_sameframe[list(gids)] = mujoco.mjtSameFrame.mjSAMEFRAME_NONE
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    T_world_base = np.eye(4)
    T_world_base[:3, :3] = data.xmat[ids.base_body_id].reshape(3, 3)
    T_world_base[:3, 3] = data.xpos[ids.base_body_id]
    T_world_base.setflags(write=False)
    return SimScene(model, ids, gains, config, T_world_base, float(config.table_height))


# --- loading and robot -------------------------------------------------------------------------


def _load_urdf(description: RobotDescription) -> mujoco.MjSpec:
    try:
        text = description.urdf_path.read_text()
    except OSError as exc:
        raise SceneError(f"cannot read {description.urdf_path}: {exc}") from None
    # The compiler options must be in the URDF itself: MuJoCo's URDF parser
    # discards visuals and fuses static links while parsing, unless told not to.
    meshdir = str(description.urdf_path.parent).replace('"', "&quot;")
    compiler = f'<mujoco><compiler fusestatic="false" discardvisual="false" angle="radian" meshdir="{meshdir}"/></mujoco>'
    text, n = re.subn(r"(<robot\b[^>]*>)", lambda m: m.group(1) + compiler, text, count=1)
    if n != 1:
        raise SceneError(f"{description.urdf_path}: no <robot> element")
    try:
        return mujoco.MjSpec.from_string(text)
    except ValueError as exc:
        raise SceneError(f"MuJoCo cannot load {description.urdf_path}: {exc}") from None


def _compile(spec: mujoco.MjSpec) -> mujoco.MjModel:
    try:
        return spec.compile()
    except ValueError as exc:
        raise SceneError(f"MuJoCo cannot compile the scene: {exc}") from None


def _configure_options(spec: mujoco.MjSpec, config: SceneConfig) -> None:
    spec.option.timestep = config.timestep_ns * 1e-9
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    if not config.contacts:
        spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    vis = spec.visual
    vis.global_.offwidth, vis.global_.offheight = config.framebuffer
    vis.quality.offsamples = config.multisamples
    vis.quality.shadowsize = 0  # no shadow map: shadows cost most of a software render
    vis.headlight.ambient = [0.35, 0.35, 0.35]
    vis.headlight.diffuse = [0.45, 0.45, 0.45]
    vis.headlight.specular = [0.05, 0.05, 0.05]


def _configure_robot(spec: mujoco.MjSpec, description: RobotDescription, config: SceneConfig, link_names: list[str]) -> None:
    for i, joint in enumerate(description.joint_names):
        j = spec.joint(joint)
        j.range = [float(description.lower[i]), float(description.upper[i])]  # the TOML may have tightened the URDF's
        j.limited = mujoco.mjtLimited.mjLIMITED_TRUE
    for name in link_names:
        body = spec.body(name)
        if config.gravity_compensation:
            body.gravcomp = 1.0
        geoms = list(body.geoms)
        has_visual = any(g.contype == 0 and g.conaffinity == 0 for g in geoms)
        for g in geoms:
            if g.contype or g.conaffinity:
                if has_visual:
                    g.group = _HIDDEN_GROUP  # the visual twin is drawn; drawing both z-fights
            else:
                g.rgba = [0.72, 0.74, 0.78, 1.0]


def _servo_gains(model: mujoco.MjModel, description: RobotDescription, config: SceneConfig) -> ServoGains:
    data = mujoco.MjData(model)
    ids = np.array([model.joint(j).id for j in description.joint_names], dtype=np.intp)
    qadr = model.jnt_qposadr[ids]
    dadr = model.jnt_dofadr[ids]
    rng = np.random.default_rng(0)
    samples = [np.asarray(description.rest)] + [rng.uniform(description.lower, description.upper) for _ in range(config.inertia_samples)]
    unit, column = np.zeros(model.nv), np.zeros(model.nv)
    mass_matrices = []
    for q in samples:
        data.qpos[:] = model.qpos0
        data.qpos[qadr] = q
        mujoco.mj_forward(model, data)
        M = np.empty((len(dadr), len(dadr)))
        for c, dof in enumerate(dadr):  # M e_j column by column (mj_fullM's signature differs across MuJoCo versions)
            unit[:] = 0.0
            unit[dof] = 1.0
            mujoco.mj_mulM(model, data, column, unit)
            M[:, c] = column[dadr]
        mass_matrices.append(M - np.diag(model.dof_armature[dadr]))
    diag = np.array([np.diag(m) for m in mass_matrices])  # (samples, n)
    armature = np.maximum(config.armature_ratio * diag.mean(axis=0), config.min_armature)
    inertia_max = diag.max(axis=0) + armature
    w, zeta = config.servo_frequency, config.servo_damping_ratio
    kp = inertia_max * w * w
    kv = 2.0 * zeta * inertia_max * w
    max_freq = 0.0
    for m in mass_matrices:
        eig = np.linalg.eigvals(np.linalg.solve(m + np.diag(armature), np.diag(kp)))
        max_freq = max(max_freq, float(np.sqrt(np.max(eig.real))))
    for arr in (kp, kv, armature, inertia_max):
        arr.setflags(write=False)
    return ServoGains(kp=kp, kv=kv, armature=armature, inertia_max=inertia_max, lead_time=2.0 * zeta / w, max_frequency=max_freq)


def _add_servos(spec: mujoco.MjSpec, model: mujoco.MjModel, description: RobotDescription, gains: ServoGains) -> None:
    for i, joint in enumerate(description.joint_names):
        act = spec.add_actuator(name=joint, target=joint, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=float(gains.kp[i]), kv=float(gains.kv[i]))
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.ctrlrange = [float(description.lower[i]), float(description.upper[i])]
        jid = model.joint(joint).id
        if model.jnt_actfrclimited[jid]:  # URDF effort
            act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
            act.forcerange = [float(v) for v in model.jnt_actfrcrange[jid]]


# --- environment, props, face, cameras -------------------------------------------------------------


def _add_environment(spec: mujoco.MjSpec, config: SceneConfig) -> None:
    spec.add_texture(
        name="floor_checker",
        type=mujoco.mjtTexture.mjTEXTURE_2D,
        builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
        rgb1=[0.42, 0.44, 0.47],
        rgb2=[0.34, 0.36, 0.39],
        width=64,
        height=64,
    )
    floor_mat = spec.add_material(name="floor", texrepeat=[8.0, 8.0], reflectance=0.0)
    floor_mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "floor_checker"
    # A plane's third size is its render grid spacing: MuJoCo draws it as (2 * 4 m / spacing)^2 quads for per-vertex
    # lighting. With directional lights a flat floor lights the same at any spacing (images within 1 grey level of
    # 0.05 m's); 0.25 m draws 1 024 quads instead of 25 600, which cost llvmpipe 1.4 ms of a 4.2 ms head-camera render
    # looking ahead and 7 ms of 12.7 looking down at the table.
    floor_grid = 0.25
    spec.worldbody.add_geom(
        name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[4.0, 4.0, floor_grid], material="floor", group=_SCENE_GROUP
    )
    spec.worldbody.add_light(
        name="sun",
        pos=[1.0, -0.5, 3.0],
        dir=[-0.2, 0.1, -1.0],
        castshadow=False,
        diffuse=[0.55, 0.55, 0.55],
        specular=[0.1, 0.1, 0.1],
        type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
    )


def _add_table(spec: mujoco.MjSpec, config: SceneConfig) -> None:
    cx, cy = config.table_center
    hx, hy = 0.5 * config.table_size[0], 0.5 * config.table_size[1]
    top_half = 0.02
    wood = [0.55, 0.40, 0.26, 1.0]
    body = spec.worldbody.add_body(name=TABLE_BODY, pos=[cx, cy, 0.0])
    body.add_geom(
        name="table_top",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[hx, hy, top_half],
        pos=[0.0, 0.0, config.table_height - top_half],
        rgba=wood,
        group=_SCENE_GROUP,
    )
    leg_half = 0.5 * (config.table_height - 2 * top_half)
    for sx in (-1, 1):
        for sy in (-1, 1):
            body.add_geom(
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[0.025, 0.025, leg_half],
                pos=[sx * (hx - 0.04), sy * (hy - 0.04), leg_half],
                rgba=[0.4, 0.3, 0.2, 1.0],
                contype=0,
                conaffinity=0,
                group=_SCENE_GROUP,
            )


def _add_mouse(spec: mujoco.MjSpec) -> None:
    """A grey mouse, about 8 cm nose to rump (plus tail), origin at its belly centre, +x forward."""
    body = spec.worldbody.add_body(name=MOUSE_BODY, mocap=True)
    fur, pink = [0.52, 0.50, 0.48, 1.0], [0.93, 0.62, 0.66, 1.0]
    sphere, ellipsoid, capsule, cylinder = (
        mujoco.mjtGeom.mjGEOM_SPHERE,
        mujoco.mjtGeom.mjGEOM_ELLIPSOID,
        mujoco.mjtGeom.mjGEOM_CAPSULE,
        mujoco.mjtGeom.mjGEOM_CYLINDER,
    )
    along_x = [math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0]  # turns a cylinder/capsule axis from z to x
    parts = [
        ("mouse_body", ellipsoid, [0.036, 0.02, 0.017], [0.0, 0.0, 0.017], [1, 0, 0, 0], fur),
        ("mouse_head", ellipsoid, [0.02, 0.014, 0.013], [0.036, 0.0, 0.021], [1, 0, 0, 0], fur),
        ("mouse_nose", sphere, [0.004, 0, 0], [0.056, 0.0, 0.021], [1, 0, 0, 0], pink),
        ("mouse_ear_l", cylinder, [0.009, 0.0012, 0], [0.03, 0.012, 0.034], along_x, pink),
        ("mouse_ear_r", cylinder, [0.009, 0.0012, 0], [0.03, -0.012, 0.034], along_x, pink),
        ("mouse_tail", capsule, [0.0025, 0.035, 0], [-0.068, 0.0, 0.006], along_x, pink),
    ]
    for name, gtype, size, pos, quat, rgba in parts:
        body.add_geom(name=name, type=gtype, size=size, pos=pos, quat=quat, rgba=rgba, contype=0, conaffinity=0, group=_SCENE_GROUP)


def _add_face(spec: mujoco.MjSpec, description: RobotDescription, layout: EyeLayout) -> None:
    from kinematics.targets import EyeParams

    body = spec.body(description.frames.face_screen)
    screen = screen_placement(layout)
    dark = [0.03, 0.03, 0.05, 1.0]
    body.add_geom(
        name="face_screen",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        pos=screen.pos,
        quat=screen.quat,
        size=screen.size,
        rgba=dark,
        contype=0,
        conaffinity=0,
        group=_SCENE_GROUP,
    )
    for side in SIDES:
        geoms = eye_geoms(EyeParams(), side, layout)
        body.add_geom(
            name=f"{side}_eye",
            type=mujoco.mjtGeom.mjGEOM_ELLIPSOID,
            pos=geoms.eye.pos,
            quat=geoms.eye.quat,
            size=geoms.eye.size,
            rgba=[0.55, 0.9, 1.0, 1.0],
            contype=0,
            conaffinity=0,
            group=_SCENE_GROUP,
        )
        for lid, placement in (("upper_lid", geoms.upper_lid), ("lower_lid", geoms.lower_lid)):
            body.add_geom(
                name=f"{side}_eye_{lid}",
                type=mujoco.mjtGeom.mjGEOM_BOX,
                pos=placement.pos,
                quat=placement.quat,
                size=placement.size,
                rgba=dark,
                contype=0,
                conaffinity=0,
                group=_SCENE_GROUP,
            )


def _add_cameras(spec: mujoco.MjSpec, description: RobotDescription, config: SceneConfig) -> None:
    # MuJoCo cameras look along their -z with +y up. The head camera frame is
    # REP-103 (x forward, y left, z up): camera x (right) = -y, y (up) = z, z = -x.
    head = spec.body(description.frames.head_camera)
    head.add_camera(
        name=HEAD_CAMERA, pos=[0.0, 0.0, 0.0], quat=_frame_quat([0, -1, 0], [0, 0, 1], [-1, 0, 0]), fovy=config.head_camera_fovy
    )
    # Face camera: in front of the face screen looking back along -x of its frame.
    face = spec.body(description.frames.face_screen)
    face.add_camera(
        name=FACE_CAMERA,
        pos=[config.face_camera_distance, 0.0, 0.0],
        quat=_frame_quat([0, 1, 0], [0, 0, 1], [1, 0, 0]),
        fovy=config.face_camera_fovy,
    )
    eye = np.asarray(config.overview_position, dtype=np.float64)
    forward = np.asarray(config.overview_target, dtype=np.float64) - eye
    if np.linalg.norm(forward) < 1e-6 or np.linalg.norm(np.cross(forward, [0, 0, 1])) < 1e-6 * np.linalg.norm(forward):
        raise SimConfigError("scene.overview_target", "must differ from overview_position and not be straight above or below it")
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    spec.worldbody.add_camera(name=OVERVIEW_CAMERA, pos=eye.tolist(), quat=_frame_quat(right, up, -forward), fovy=config.overview_fovy)


def _frame_quat(x_axis: object, y_axis: object, z_axis: object) -> list[float]:
    """MuJoCo quaternion (w, x, y, z) of the frame whose axes are the given columns."""
    R = np.column_stack([np.asarray(a, dtype=np.float64) for a in (x_axis, y_axis, z_axis)])
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, R.reshape(-1))
    return quat.tolist()


def _collect_ids(model: mujoco.MjModel, description: RobotDescription, link_names: list[str]) -> SceneIds:
    joint_ids = np.array([model.joint(j).id for j in description.joint_names], dtype=np.intp)
    actuator_ids = np.array([model.actuator(j).id for j in description.joint_names], dtype=np.intp)
    body_ids = {name: model.body(name).id for name in link_names}
    cameras = {name: model.camera(name).id for name in CAMERAS}
    eyes = {
        side: (model.geom(f"{side}_eye").id, model.geom(f"{side}_eye_upper_lid").id, model.geom(f"{side}_eye_lower_lid").id)
        for side in SIDES
    }
    mouse = model.body(MOUSE_BODY)
    mouse_geoms = tuple(int(g) for g in np.flatnonzero(model.geom_bodyid == mouse.id))
    for arr in (joint_ids, actuator_ids):
        arr.setflags(write=False)
    qpos_adr = model.jnt_qposadr[joint_ids].astype(np.intp)
    dof_adr = model.jnt_dofadr[joint_ids].astype(np.intp)
    qpos_adr.setflags(write=False)
    dof_adr.setflags(write=False)
    return SceneIds(
        joint_ids=joint_ids,
        qpos_adr=qpos_adr,
        dof_adr=dof_adr,
        actuator_ids=actuator_ids,
        body_ids=MappingProxyType(body_ids),
        base_body_id=body_ids[description.base_frame],
        camera_ids=MappingProxyType(cameras),
        screen_geom_id=model.geom("face_screen").id,
        eye_geom_ids=MappingProxyType(eyes),
        mouse_body_id=int(mouse.id),
        mouse_mocap_id=int(model.body_mocapid[mouse.id]),
        mouse_geom_ids=mouse_geoms,
    )
