"""`SimBackend`: the MuJoCo stand-in behind the robot backend contract.

It implements :class:`kinematics.robot_interface.RobotBackend`, so the
control loop drives it exactly as it drives the Zenoh drivers.

Two modes (``SimConfig.realtime``):

- **real time**: :meth:`SimBackend.connect` starts a physics thread that
  steps ``chunk_steps`` physics steps per wake-up on absolute monotonic
  deadlines (sim time tracks the wall clock; a backlog beyond ``max_lag_s``
  is dropped and counted, never raced through), and a render thread that
  renders the streamed cameras at ``camera_fps`` into one latest-wins slot
  per camera (an unread frame that is replaced counts as dropped), handing
  each to the frame listeners at once (:meth:`SimBackend.add_frame_listener`:
  the sim driver publishes from there, no polling). MuJoCo's
  bindings release the GIL inside ``mj_step`` and the GL calls (a thread
  calling them back to back still left a pure-Python thread 70-80 % of its
  time here), and the threads sleep between wake-ups, so the 120 Hz loop in
  another thread of the process keeps running. :meth:`SimBackend.advance_to_now` takes a
  reading on demand (what the sim driver does after a command): the physics steps to the
  present (the due whole steps, or one shorter step), and the chunks go on from there.
- **lock-step** (tests): no threads; the caller advances time with
  :meth:`SimBackend.step` and renders with :meth:`SimBackend.render`.

Clock: every stamp is ``anchor_ns + sim_time_ns``. In real time the anchor
is ``time.monotonic_ns()`` at connect (moved forward when a backlog is
dropped), so a joint state is stamped with the monotonic time its sim time
was scheduled for, and a frame with the sim time of the state it shows:
the two agree exactly, which the head-orientation interpolation at capture
time relies on. In lock-step the anchor is the fixed
``SimConfig.lockstep_start_ns``, so stamps are deterministic.

Commands: the caller's thread validates and clips, then offers the command
to a :class:`~kinematics.command_follower.CommandFollower` under a lock that
guards nothing else. At every physics wake-up (one chunk, 4 ms by default)
the follower gives the servo reference: the newest command at its
``effective_ns`` (mapped onto the sim's clock), extrapolated by its velocity
to the chunk's end, moved toward with every joint's velocity and
acceleration limits (96 % of them: the servo tracking it overshoots a
little; the runtime's smoother plans at 95 %). So however commands arrive (bunched after a stall, late,
duplicated, reordered), the stand-in never moves faster than its limits;
what it had to limit or drop is counted (:meth:`SimBackend.command_counters`).
Velocity feed-forward enters as ``ctrl = q_ref + lead_time * v_ref`` (see
:mod:`sim_backend.scene`), which makes the position servo apply ``kp (q_ref
- q) + kv (v_ref - qdot)``; the reference's acceleration is applied as the
computed torque ``M(q) a_ref``, so the joints do not throw each other.

Threads share ``MjModel``/``MjData`` under one lock held for a physics
chunk (< 0.1 ms) or a scene update (~0.1 ms), never for the GL work.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace

import mujoco
import numpy as np
from numpy.typing import NDArray

from kinematics.command_follower import CommandFollower, FollowerConfig, FollowerCounters
from kinematics.description import RobotDescription
from kinematics.robot_interface import CameraFrame, CameraIntrinsics, CommandAck, ComponentHealth, Expression, JointCommand, JointState
from kinematics.rotations import matrix_to_quaternion, quaternion_to_matrix
from kinematics.support.throttle import LogThrottle
from kinematics.targets import Pose
from sim_backend import render as _render  # sets the MUJOCO_GL / LP_NUM_THREADS defaults before any GL context exists
from sim_backend.errors import InvalidCommandError, NotConnectedError, RenderError, SimBackendError, SimConfigError
from sim_backend.eyes import SIDES, eye_geoms
from sim_backend.mouse import MouseConfig, MouseTrajectory
from sim_backend.scene import CAMERAS, HEAD_CAMERA, SceneConfig, SimScene, build_scene

logger = logging.getLogger(__name__)

#: ``listener(frame, rendered_ns)``: a consumer of every streamed frame, called in the render thread
FrameListener = Callable[[CameraFrame, int], None]

FloatArray = NDArray[np.float64]

PHYSICS_COMPONENT = "sim.physics"
RENDER_COMPONENT = "sim.renderer"
MIN_STEP_NS = 1_000  # [ns] the shortest step of a reading on demand (SimBackend.advance_to_now)


@dataclass(frozen=True)
class SimConfig:
    """How the stand-in runs."""

    realtime: bool = True  # threads pace physics and camera on the monotonic clock; False: lock-step, the caller steps
    scene: SceneConfig = field(default_factory=SceneConfig)  # servos, cameras, table, eyes
    mouse: MouseConfig = field(default_factory=MouseConfig)  # the prop's path (seed)
    chunk_steps: int = 2  # physics steps per wake-up: 4 ms at 2 ms steps, so a 120 Hz command waits <= 4 ms; 250 wake-ups/s
    camera_fps: float = 30.0  # [Hz] streamed cameras in real time; the operator's video rate
    width: int = 640  # [px] of the streamed and rendered images (the video budget's size)
    height: int = 480  # [px]
    stream_cameras: tuple[str, ...] = (HEAD_CAMERA,)  # rendered by the render thread; add "overview" for the demo's outside view
    max_lag_s: float = 0.1  # physics further behind than this drops the backlog (counted) instead of running fast to catch up
    lockstep_start_ns: int = 1_000_000_000  # lock-step stamp at sim time 0: fixed, so tests see the same stamps every run
    join_timeout_s: float = 2.0  # [s] disconnect waits this long for each thread (a chunk or a frame takes milliseconds)
    initial_position: tuple[float, ...] | None = None  # [rad] canonical order; None: the description's rest pose
    follower: FollowerConfig = field(default_factory=FollowerConfig)  # how commands are followed in time and limited

    def __post_init__(self) -> None:
        for name in ("chunk_steps", "width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                raise SimConfigError(name, f"must be an int > 0, got {value!r}")
        for name in ("camera_fps", "max_lag_s", "join_timeout_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
                raise SimConfigError(name, f"must be a finite number > 0, got {value!r}")
        unknown = [c for c in self.stream_cameras if c not in CAMERAS]
        if unknown:
            raise SimConfigError("stream_cameras", f"unknown cameras {unknown}; known: {CAMERAS}")
        if isinstance(self.lockstep_start_ns, bool) or not isinstance(self.lockstep_start_ns, int) or self.lockstep_start_ns < 0:
            raise SimConfigError("lockstep_start_ns", "must be an int >= 0")


class SimBackend:
    """The in-process MuJoCo robot: a :class:`~kinematics.robot_interface.RobotBackend`."""

    def __init__(self, description: RobotDescription, config: SimConfig = SimConfig()) -> None:
        """Build the scene and put the robot in its initial pose (nothing starts until :meth:`connect`).

        Args:
            description: the robot, the same one the IK uses.
            config: mode, rates, scene, mouse.

        Raises:
            SceneError: the scene cannot be built from the description.
            SimConfigError: a bad initial position or image size.
        """
        self.description = description
        self.config = config
        fb_w, fb_h = config.scene.framebuffer
        scene_cfg = replace(config.scene, framebuffer=(max(fb_w, config.width), max(fb_h, config.height)))
        self.scene: SimScene = build_scene(description, scene_cfg)
        self._model = self.scene.model
        self._data = mujoco.MjData(self._model)
        ids = self.scene.ids
        self._qadr, self._dadr, self._act = ids.qpos_adr, ids.dof_adr, ids.actuator_ids
        self._lower, self._upper, self._vmax = description.lower, description.upper, description.velocity
        self._neg_vmax = -self._vmax
        self._lead = self.scene.gains.lead_time
        self._accel_full = np.zeros(self._model.nv)  # reference accelerations at the robot's dofs, for M(q) a
        self._torque_full = np.zeros(self._model.nv)
        self._dt_ns = scene_cfg.timestep_ns
        self._mouse = MouseTrajectory(scene_cfg.table_bounds(config.mouse.margin), z=self.scene.table_top_z, config=config.mouse)
        self._R_base_world = self.scene.T_world_base[:3, :3].T.copy()
        self._p_world_base = self.scene.T_world_base[:3, 3].copy()

        self._lock = threading.Lock()  # MjModel + MjData
        self._swap = threading.Lock()  # reference swaps only: command, expression, state, frames
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._connected = False
        self._sim_ns = 0  # simulated time [ns]: whole steps, plus the shorter steps of readings on demand (advance_to_now)
        self._anchor_ns = config.lockstep_start_ns
        self._overruns = 0

        q0 = self._initial_position()
        self._data.qpos[self._qadr] = q0
        d = description
        self._follower = CommandFollower(d.lower, d.upper, d.velocity, d.acceleration, config.follower)  # guarded by _swap
        self._follower.reset(q0)
        self._braking = False
        self._last_command: JointCommand | None = None
        self._expression = Expression()
        self._applied_expression: Expression | None = None
        self._state: JointState | None = None
        self._peak_speed = np.zeros(description.n_joints)  # highest |joint velocity| seen since the last reset_peak_speed()
        self._mouse_world: tuple[FloatArray, FloatArray] | None = None
        with self._lock:
            self._apply_pending(0)
            self._set_mouse(0.0)
            mujoco.mj_forward(self._model, self._data)

        self._intrinsics: Mapping[str, CameraIntrinsics] = {
            cam: _render.camera_intrinsics(self._model, ids.camera_ids[cam], config.width, config.height) for cam in CAMERAS
        }
        self._frames: dict[str, CameraFrame] = {}
        self._unread: dict[str, bool] = {}
        self._frame_ids = {cam: 0 for cam in CAMERAS}
        self._dropped = {cam: 0 for cam in CAMERAS}
        self._late_frames = 0
        self._render_s = 0.0  # last GL render time
        self._renderer: _render.HeadlessRenderer | None = None  # lock-step renderer, owned by the thread that first rendered
        self._renderer_thread: int | None = None
        self._physics_error: str | None = None
        self._physics_thread: threading.Thread | None = None
        self._render_error: str | None = None
        # (camera, frame, rendered_ns) consumers called in the render thread the moment a frame is rendered
        self._frame_listeners: tuple[FrameListener, ...] = ()
        self._listener_errors = 0
        self._listener_log = LogThrottle(5.0)

    # --- the contract --------------------------------------------------------------------------

    def connect(self) -> None:
        """Start the backend: in real time the render thread (its GL context first), then the physics thread; idempotent.

        Raises:
            SimBackendError: threads of a previous connection are still running.
        """
        if self._connected:
            return
        stuck = [t.name for t in self._threads if t.is_alive()]
        if stuck:
            raise SimBackendError(f"cannot reconnect: {stuck} from the last connection did not stop")
        self._physics_error = self._render_error = None
        if self.config.realtime:
            self._anchor_ns = time.monotonic_ns() - self._sim_ns
        with self._lock:
            self._publish_state()
        self._connected = True
        if not self.config.realtime:
            return
        self._stop.clear()
        self._threads = []
        if self.config.stream_cameras:
            # The GL context is created first (0.1-0.3 s, parts of it hold the GIL), so the
            # physics thread does not start with a backlog to drop.
            ready = threading.Event()
            render = threading.Thread(target=self._render_loop, args=(ready,), name="sim-render", daemon=True)
            self._threads.append(render)
            render.start()
            ready.wait(self.config.join_timeout_s)
            self._anchor_ns = time.monotonic_ns() - self._sim_ns  # sim time starts now
            with self._lock:
                self._publish_state()
        physics = threading.Thread(target=self._physics_loop, name="sim-physics", daemon=True)
        self._threads.append(physics)
        self._physics_thread = physics
        physics.start()

    def disconnect(self) -> None:
        """Brake, stop the threads (each join bounded by ``join_timeout_s``); idempotent."""
        if not self._connected:
            return
        self.brake()
        self._stop.set()
        for t in self._threads:
            t.join(self.config.join_timeout_s)
            if t.is_alive():
                logger.error("%s did not stop within %.1f s", t.name, self.config.join_timeout_s)
        self._threads = [t for t in self._threads if t.is_alive()]
        if not self._threads:
            with self._lock:
                self._apply_pending(0)  # the brake holds when the sim resumes
        if self._renderer is not None and self._renderer_thread == threading.get_ident():
            self._renderer.close()
            self._renderer = None
        self._connected = False

    @property
    def is_connected(self) -> bool:
        """True between :meth:`connect` and :meth:`disconnect`."""
        return self._connected

    def read_state(self) -> JointState | None:
        """The newest joint state (read-only arrays), or None before the first :meth:`connect`."""
        return self._state

    def send_command(self, command: JointCommand) -> JointCommand:
        """Command every joint (latest wins); applied at the next physics wake-up.

        Positions are clipped to the position limits, velocities to the
        velocity limits; a command releases a :meth:`brake`.

        Args:
            command: positions and velocity feed-forward in canonical order.

        Returns:
            What the servos are given: the clipped command (read-only arrays), same stamp.

        Raises:
            NotConnectedError: not connected.
            InvalidCommandError: not a JointCommand, wrong shape, non-numeric
                or non-finite values; nothing is changed.
        """
        if not self._connected:
            raise NotConnectedError("send_command: backend is not connected")
        if not isinstance(command, JointCommand):
            raise InvalidCommandError("command", f"expected JointCommand, got {type(command).__name__}")
        if isinstance(command.stamp_ns, bool) or not isinstance(command.stamp_ns, (int, np.integer)):
            raise InvalidCommandError("command.stamp_ns", f"expected an int [ns], got {type(command.stamp_ns).__name__}")
        position = self._joint_vector(command.position, "command.position")
        velocity = self._joint_vector(command.velocity, "command.velocity")
        effective = command.effective_ns
        if effective is not None and (isinstance(effective, bool) or not isinstance(effective, (int, np.integer))):
            raise InvalidCommandError("command.effective_ns", f"expected an int [ns] or None, got {type(effective).__name__}")
        # np.clip without its Python wrapper (5 us each on the driver's command path): the same doubles, the
        # bound on a tie (the inputs are finite).
        position = np.minimum(np.maximum(position, self._lower), self._upper)
        velocity = np.minimum(np.maximum(velocity, self._neg_vmax), self._vmax)
        position.setflags(write=False)
        velocity.setflags(write=False)
        arrival = self._now_ns()
        applied = JointCommand(
            stamp_ns=int(command.stamp_ns), position=position, velocity=velocity, effective_ns=None if effective is None else int(effective)
        )
        with self._swap:
            if self._follower.submit(position, velocity, arrival if effective is None else int(effective), arrival):
                self._braking = False
                self._last_command = applied
        return applied

    def set_expression(self, expression: Expression) -> None:
        """Show eye parameters on the face display (latest wins; applied at the next step or frame).

        Raises:
            InvalidCommandError: not an Expression (nothing is changed).
        """
        if not isinstance(expression, Expression):
            raise InvalidCommandError("expression", f"expected Expression, got {type(expression).__name__}")
        with self._swap:
            self._expression = expression

    def brake(self) -> None:
        """Stop every joint within its acceleration limit and hold there, until the next command. Never raises."""
        with self._swap:
            self._follower.brake()
            held = self._follower.limiter.position.copy()
            self._braking = True
        held.setflags(write=False)
        zeros = np.zeros_like(held)
        zeros.setflags(write=False)
        with self._swap:
            self._last_command = JointCommand(stamp_ns=self._now_ns(), position=held, velocity=zeros)

    def brake_joints(self, indices: object) -> None:
        """Brake only these joints (canonical indices) within their acceleration limits and hold them; the others go on."""
        with self._swap:
            self._follower.brake_joints(np.asarray(indices, dtype=np.intp))

    def peak_speed(self) -> FloatArray:
        """The highest measured |velocity| of every joint [rad/s], at every physics chunk, since :meth:`reset_peak_speed` (a copy)."""
        return self._peak_speed.copy()

    def reset_peak_speed(self) -> None:
        self._peak_speed = np.zeros(self.description.n_joints)

    def command_counters(self) -> FollowerCounters:
        """What the command follower accepted, dropped as stale, saw late and had to limit (a copy)."""
        with self._swap:
            return replace(self._follower.counters)

    def add_frame_listener(self, listener: FrameListener) -> None:
        """Call ``listener(frame, rendered_ns)`` in the render thread as soon as each streamed frame is rendered.

        ``rendered_ns``: ``time.monotonic_ns()`` when the GL read-back returned (``frame.stamp_ns`` stays the
        sim time of the state the image shows: the simulated exposure). A driver publishes the frame from
        here instead of polling :meth:`latest_frame` (which waited up to a poll period). A frame a listener
        took counts as read. Keep it short (it delays the next render); an exception is logged at most
        every 5 s, counted (:meth:`listener_errors`) and the rendering goes on.
        """
        if not callable(listener):
            raise TypeError(f"a frame listener must be callable, got {type(listener).__name__}")
        with self._swap:
            self._frame_listeners = (*self._frame_listeners, listener)

    def remove_frame_listener(self, listener: FrameListener) -> None:
        """Stop calling ``listener`` (a call in progress finishes); unknown listeners are ignored."""
        with self._swap:
            self._frame_listeners = tuple(f for f in self._frame_listeners if f is not listener)

    def listener_errors(self) -> int:
        """Exceptions raised by frame listeners since the backend was built."""
        return self._listener_errors

    def latest_frame(self, camera: str = HEAD_CAMERA) -> CameraFrame | None:
        """The newest frame of ``camera`` (read-only image), or None if there is none (or no such camera)."""
        with self._swap:
            frame = self._frames.get(camera)
            if frame is not None:
                self._unread[camera] = False
        return frame

    def target_pose(self) -> Pose | None:
        """Pose of the mouse in the base frame, or None before the first :meth:`connect`."""
        if self._state is None or self._mouse_world is None:
            return None
        p_world, q_world = self._mouse_world
        p_base = self._R_base_world @ (p_world - self._p_world_base)
        q_base = matrix_to_quaternion(self._R_base_world @ quaternion_to_matrix(q_world))
        return Pose.make(p_base, q_base, "mouse")

    def health(self) -> list[ComponentHealth]:
        """Liveness of the physics and of the renderer; ``alive=False`` is a fault."""
        connected = self._connected
        badqacc = int(self._data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number)
        physics_thread_ok = not self.config.realtime or any(t.name == "sim-physics" and t.is_alive() for t in self._threads)
        physics_alive = connected and physics_thread_ok and self._physics_error is None and badqacc == 0
        detail = f"sim_time={self.sim_time_s:.3f}s overruns={self._overruns}" + (" braking" if self._braking else "")
        if not connected:
            detail = "not connected"
        elif self._physics_error:
            detail = f"physics failed: {self._physics_error}"
        elif not physics_thread_ok:
            detail = "physics thread stopped"
        elif badqacc:
            detail += f" unstable (MuJoCo reset the state {badqacc} times)"
        render_thread_ok = (
            not self.config.realtime
            or not self.config.stream_cameras
            or any(t.name == "sim-render" and t.is_alive() for t in self._threads)
        )
        render_alive = connected and render_thread_ok and self._render_error is None
        frames = " ".join(f"{c}:{self._frame_ids[c]}/dropped {self._dropped[c]}" for c in CAMERAS if self._frame_ids[c])
        rdetail = f"frames {frames or 'none'} late={self._late_frames} last_render={self._render_s * 1e3:.1f}ms"
        if not connected:
            rdetail = "not connected"
        elif self._render_error:
            rdetail = f"renderer failed: {self._render_error}"
        elif not render_thread_ok:
            rdetail = "render thread stopped"
        return [ComponentHealth(PHYSICS_COMPONENT, physics_alive, detail), ComponentHealth(RENDER_COMPONENT, render_alive, rdetail)]

    def command_ack(self) -> CommandAck | None:
        """None: commands are applied in this process, directly; nothing acknowledges them."""
        return None

    # --- beyond the contract -------------------------------------------------------------------

    @property
    def sim_time_s(self) -> float:
        """[s] simulated time since construction."""
        return self._sim_ns * 1e-9

    @property
    def model(self) -> mujoco.MjModel:
        """The MuJoCo model (for tests and tools; while threads run, hold :attr:`lock` to read it)."""
        return self._model

    @property
    def data(self) -> mujoco.MjData:
        """The MuJoCo data (for tests and tools; while threads run, hold :attr:`lock` to read it)."""
        return self._data

    @property
    def lock(self) -> threading.Lock:
        """The lock that guards :attr:`model` and :attr:`data`."""
        return self._lock

    @property
    def last_command(self) -> JointCommand | None:
        """The latest command handed to the servos (by :meth:`send_command` or :meth:`brake`)."""
        return self._last_command

    @property
    def mouse(self) -> MouseTrajectory:
        """The mouse's path (world frame, sim time)."""
        return self._mouse

    def dropped_frames(self, camera: str = HEAD_CAMERA) -> int:
        """Frames of ``camera`` replaced in their slot before anyone read them (0 for unknown cameras)."""
        return self._dropped.get(camera, 0)

    def intrinsics(self, camera: str = HEAD_CAMERA) -> CameraIntrinsics:
        """Pinhole model of ``camera``'s images.

        Raises:
            RenderError: unknown camera.
        """
        try:
            return self._intrinsics[camera]
        except KeyError:
            raise RenderError(f"unknown camera {camera!r}; known: {CAMERAS}") from None

    def step(self, duration_s: float) -> JointState:
        """Lock-step only: advance the simulation by ``duration_s`` (rounded to whole physics steps).

        Returns:
            The joint state at the new time.

        Raises:
            NotConnectedError: not connected, or in real-time mode (the physics thread steps).
            SimConfigError: negative or non-finite duration.
        """
        self._require_lockstep("step")
        if isinstance(duration_s, bool) or not isinstance(duration_s, (int, float)) or not (math.isfinite(duration_s) and duration_s >= 0):
            raise SimConfigError("duration_s", f"expected a finite duration >= 0, got {duration_s!r}")
        remaining = int(round(duration_s * 1e9 / self._dt_ns))
        while remaining > 0:
            n = min(remaining, self.config.chunk_steps)
            self._advance(n)
            remaining -= n
        state = self._state
        if state is None:  # cannot happen: connect publishes one
            raise NotConnectedError("step: no state published")
        return state

    def render(self, camera: str = HEAD_CAMERA) -> CameraFrame:
        """Lock-step only: render ``camera`` now (it also becomes its :meth:`latest_frame`).

        The first call creates the GL context in the calling thread; render from that thread only.

        Raises:
            NotConnectedError: not connected, or in real-time mode (use :meth:`latest_frame`).
            RenderError: unknown camera, no OpenGL, or another thread.
        """
        self._require_lockstep("render")
        frame = self._render_frame(self._lockstep_renderer(), self._camera_id(camera), camera)
        self._publish_frame(frame)
        return frame

    def render_segmentation(self, camera: str = HEAD_CAMERA) -> NDArray[np.int32]:
        """Lock-step only: geom ids seen by ``camera`` (height, width), -1 for background.

        Raises:
            NotConnectedError: not connected, or in real-time mode.
            RenderError: unknown camera, no OpenGL, or another thread.
        """
        self._require_lockstep("render_segmentation")
        renderer = self._lockstep_renderer()
        cid = self._camera_id(camera)
        with self._lock:
            self._prepare_render()
            renderer.update_scene(self._data, cid)
        return renderer.render_segmentation(self.config.width, self.config.height)

    def __enter__(self) -> SimBackend:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()

    # --- physics -------------------------------------------------------------------------------

    def _advance(self, nsteps: int) -> None:
        """Apply the latest command/expression, move the mouse, step ``nsteps``, publish the state."""
        with self._lock:
            self._step_locked(nsteps * self._dt_ns, nsteps)

    def _step_locked(self, duration_ns: int, nsteps: int = 1) -> None:
        """``nsteps`` equal steps over ``duration_ns`` (caller holds ``_lock``): the model's timestep, or one shorter
        step of a reading on demand (the timestep is put back after it); then the state is published.

        Each step gets its own servo reference (:meth:`_apply_pending`). One reference for a whole chunk (the one
        at its end, held over both steps) made the servos overshoot the followed speed by up to ~5 % (the light
        wrists, after stalls and bunched commands: 1.004 x a wrist's limit with the follower at 0.96 of it)."""
        self._set_mouse((self._sim_ns + duration_ns) * 1e-9)
        step_ns = duration_ns // nsteps
        if step_ns != self._dt_ns:
            self._model.opt.timestep = step_ns * 1e-9
        try:
            for k in range(nsteps):
                self._apply_pending(step_ns, self._sim_ns + k * step_ns)
                mujoco.mj_step(self._model, self._data)
        finally:
            if step_ns != self._dt_ns:
                self._model.opt.timestep = self._dt_ns * 1e-9
        self._sim_ns += duration_ns
        self._publish_state()

    def advance_to_now(self) -> JointState | None:
        """Real time only: a reading on demand. Steps the physics toward the present: the whole timesteps that are
        due (at most one chunk), or, when less than one is, one shorter step to now; publishes and returns that state.

        A driver calls it after applying a command, so the state acknowledging the command is a new reading taken
        after it, within the step's ~25 us instead of up to one physics chunk (4 ms) later. The physics thread's
        chunks go on from the new sim time. While the physics thread is not running (stopped, failed) it steps
        nothing and returns None: a dead simulation must look frozen (no new readings), not be stood in for.
        """
        thread = self._physics_thread
        if not (self.config.realtime and self._connected and thread is not None and thread.is_alive() and self._physics_error is None):
            return None
        if not self._lock.acquire(timeout=0.05):  # the physics thread holds it for a chunk (< 0.1 ms); stuck: no reading
            return None
        try:
            gap_ns = time.monotonic_ns() - (self._anchor_ns + self._sim_ns)
            whole = min(max(gap_ns, 0) // self._dt_ns, self.config.chunk_steps)
            if whole:  # the whole steps that are due (the rest, < one step, waits for the next chunk, as always)
                self._step_locked(whole * self._dt_ns, whole)
            else:
                # Less than a step since the last: one shorter step, never under 1 us so that the stamp moves on (a
                # state is never repeated); the sim runs ahead of the wall clock by at most that, the chunks wait.
                self._step_locked(max(gap_ns, MIN_STEP_NS))
            return self._state
        finally:
            self._lock.release()

    def _apply_pending(self, duration_ns: int, sim_ns: int | None = None) -> None:
        """The servo reference for the ``duration_ns`` of physics from sim time ``sim_ns`` (None: now), and the latest
        expression, to MuJoCo (caller holds ``_lock``)."""
        end_ns = self._anchor_ns + (self._sim_ns if sim_ns is None else sim_ns) + duration_ns
        with self._swap:
            q_start = self._follower.limiter.position
            q_ref, v_ref = self._follower.step(end_ns, duration_ns * 1e-9)
            a_ref = self._follower.acceleration if duration_ns else np.zeros_like(v_ref)
            expression = self._expression
        # Velocity feed-forward through the position target, and the reference's acceleration as computed torque
        # M(q) a_ref: the servo tracks the reference without lag, and one joint's acceleration does not throw
        # another (the light wrists overshot their speed limit by 20 % when the big joints accelerated). The
        # position target is the reference at the step's start: implicitfast integrates the servo's stiffness
        # explicitly, on the step's start position. Aimed at the step's end, the servo saw a step of travel as
        # error and drove the joint faster by kp / kv * v * dt (4 % of v at 2 ms): the followed speed was
        # overshot by 1.5-2 % (5 % with one reference held over a chunk); now by 0.2-0.4 %.
        self._data.ctrl[self._act] = np.minimum(np.maximum(q_start + self._lead * v_ref, self._lower), self._upper)  # np.clip's doubles
        self._accel_full[:] = 0.0
        self._accel_full[self._dadr] = a_ref
        mujoco.mj_mulM(self._model, self._data, self._torque_full, self._accel_full)
        data = self._data
        # + Coriolis and centrifugal forces (the bias less gravity, which gravcomp carries), from the last step.
        coriolis = data.qfrc_bias[self._dadr] - data.qfrc_gravcomp[self._dadr] if self.scene.config.gravity_compensation else 0.0
        data.qfrc_applied[self._dadr] = self._torque_full[self._dadr] + coriolis
        if expression is not self._applied_expression:
            m, eye_ids = self._model, self.scene.ids.eye_geom_ids
            layout = self.scene.config.eyes
            for side, params in zip(SIDES, (expression.left_eye, expression.right_eye)):
                geoms = eye_geoms(params, side, layout)
                for gid, placement in zip(eye_ids[side], (geoms.eye, geoms.upper_lid, geoms.lower_lid)):
                    m.geom_pos[gid] = placement.pos
                    m.geom_quat[gid] = placement.quat
                    m.geom_size[gid] = placement.size
                    m.geom_rbound[gid] = float(np.linalg.norm(placement.size))  # culling radius follows the size
            self._applied_expression = expression

    def _set_mouse(self, t_s: float) -> None:
        position, quat_xyzw = self._mouse.pose_at(t_s)
        mid = self.scene.ids.mouse_mocap_id
        self._data.mocap_pos[mid] = position
        self._data.mocap_quat[mid] = (quat_xyzw[3], quat_xyzw[0], quat_xyzw[1], quat_xyzw[2])
        self._mouse_world = (position, quat_xyzw)

    def _publish_state(self) -> None:
        q = self._data.qpos[self._qadr]  # fancy indexing copies
        v = self._data.qvel[self._dadr]
        q.setflags(write=False)
        v.setflags(write=False)
        self._state = JointState(stamp_ns=self._anchor_ns + self._sim_ns, position=q, velocity=v)
        self._peak_speed = np.maximum(self._peak_speed, np.abs(v))

    def _physics_loop(self) -> None:
        chunk = self.config.chunk_steps
        max_lag_ns = int(self.config.max_lag_s * 1e9)
        try:
            while not self._stop.is_set():
                delay = self._anchor_ns + self._sim_ns + chunk * self._dt_ns - time.monotonic_ns()
                if delay > 0:
                    if self._stop.wait(delay * 1e-9):
                        break
                    continue  # look again: a reading on demand (advance_to_now) may have moved sim time on
                with self._lock:
                    due = self._anchor_ns + self._sim_ns + chunk * self._dt_ns
                    late = time.monotonic_ns() - due
                    if late < 0:
                        continue  # a reading on demand came in between
                    if late > max_lag_ns:
                        self._anchor_ns += late  # drop the backlog: sim time jumps nowhere, stamps move on
                        self._overruns += 1
                    self._step_locked(chunk * self._dt_ns, chunk)
        except Exception as exc:  # a dead physics thread must show in health(), not vanish
            self._physics_error = f"{type(exc).__name__}: {exc}"
            logger.exception("sim physics thread failed")

    # --- rendering -----------------------------------------------------------------------------

    def _render_loop(self, ready: threading.Event) -> None:
        renderer: _render.HeadlessRenderer | None = None
        period_ns = int(round(1e9 / self.config.camera_fps))
        try:
            try:
                renderer = _render.HeadlessRenderer(self._model, self.config.width, self.config.height)
            finally:
                ready.set()
            cams = [(cam, self._camera_id(cam)) for cam in self.config.stream_cameras]
            next_ns = time.monotonic_ns()
            while not self._stop.is_set():
                for cam, cid in cams:
                    frame = self._render_frame(renderer, cid, cam)
                    rendered_ns = time.monotonic_ns()
                    self._publish_frame(frame, bool(self._frame_listeners))
                    self._notify_listeners(frame, rendered_ns)
                next_ns += period_ns
                now = time.monotonic_ns()
                if next_ns < now:  # slower than the rate: skip to the next period boundary, never render back to back
                    skipped = (now - next_ns) // period_ns + 1
                    next_ns += skipped * period_ns
                    self._late_frames += int(skipped)
                if self._stop.wait((next_ns - now) * 1e-9):
                    break
        except Exception as exc:
            self._render_error = f"{type(exc).__name__}: {exc}"
            logger.exception("sim render thread failed")
        finally:
            if renderer is not None:
                renderer.close()

    def _render_frame(self, renderer: _render.HeadlessRenderer, camera_id: int, camera: str) -> CameraFrame:
        # Real time: the physics to the present first (readings on demand: the whole steps due, then one shorter step
        # for the rest), so the image shows the state of now, as a camera's shutter would; otherwise it showed the last
        # chunk's, 2.0-2.5 ms old at the median and up to 4-5 ms, and that age was part of every frame's capture ->
        # socket. The stamp stays the sim time of the state shown. Lock-step: both return None, nothing is stepped.
        if self.advance_to_now() is not None:
            self.advance_to_now()
        with self._lock:
            self._prepare_render()
            stamp = self._anchor_ns + self._sim_ns
            renderer.update_scene(self._data, camera_id)
        t0 = time.perf_counter()
        image = renderer.render(self.config.width, self.config.height)
        self._render_s = time.perf_counter() - t0
        image.setflags(write=False)
        self._frame_ids[camera] += 1
        return CameraFrame(
            stamp_ns=stamp, image=image, camera=camera, intrinsics=self._intrinsics[camera], frame_id=self._frame_ids[camera]
        )

    def _prepare_render(self) -> None:
        """Kinematics at the current qpos (after mj_step they lag one step) and pending eyes (caller holds ``_lock``)."""
        self._apply_pending(0)
        mujoco.mj_kinematics(self._model, self._data)
        mujoco.mj_camlight(self._model, self._data)

    def _publish_frame(self, frame: CameraFrame, taken: bool = False) -> None:
        """Into the camera's latest-wins slot; ``taken``: a listener takes it now (it is read, not dropped)."""
        with self._swap:
            if self._unread.get(frame.camera):
                self._dropped[frame.camera] += 1
            self._frames[frame.camera] = frame
            self._unread[frame.camera] = not taken

    def _notify_listeners(self, frame: CameraFrame, rendered_ns: int) -> None:
        for listener in self._frame_listeners:
            try:
                listener(frame, rendered_ns)
            except Exception as exc:  # a consumer's bug must not stop the camera
                self._listener_errors += 1
                if self._listener_log.admit(type(exc).__name__).log:
                    logger.exception("sim frame listener failed (%d so far)", self._listener_errors)

    def _lockstep_renderer(self) -> _render.HeadlessRenderer:
        if self._renderer is None:
            try:
                self._renderer = _render.HeadlessRenderer(self._model, self.config.width, self.config.height)
            except RenderError as exc:
                self._render_error = str(exc)
                raise
            self._renderer_thread = threading.get_ident()
        return self._renderer

    # --- helpers -------------------------------------------------------------------------------

    def _camera_id(self, camera: str) -> int:
        try:
            return self.scene.ids.camera_ids[camera]
        except KeyError:
            raise RenderError(f"unknown camera {camera!r}; known: {CAMERAS}") from None

    def _require_lockstep(self, what: str) -> None:
        if self.config.realtime:
            raise NotConnectedError(f"{what}() is for lock-step mode (SimConfig(realtime=False)); in real time the threads step and render")
        if not self._connected:
            raise NotConnectedError(f"{what}: backend is not connected")

    def _now_ns(self) -> int:
        return time.monotonic_ns() if self.config.realtime else self._anchor_ns + self._sim_ns

    def _joint_vector(self, value: object, name: str) -> FloatArray:
        n = self.description.n_joints
        if type(value) is np.ndarray and value.dtype == np.float64 and value.shape == (n,):  # a driver's every command: no wrappers
            if not np.isfinite(value).all():
                bad = [self.description.joint_names[i] for i in np.flatnonzero(~np.isfinite(value))]
                raise InvalidCommandError(name, f"non-finite values for {bad}")
            return value.copy()
        try:
            arr = np.asarray(value)
        except (TypeError, ValueError) as exc:
            raise InvalidCommandError(name, f"not an array: {exc}") from None
        if arr.dtype.kind not in "fiu":
            raise InvalidCommandError(name, f"expected numbers, got dtype {arr.dtype}")
        if arr.shape != (n,):
            raise InvalidCommandError(name, f"expected shape ({n},), got {arr.shape}")
        arr = arr.astype(np.float64)
        if not np.all(np.isfinite(arr)):
            bad = [self.description.joint_names[i] for i in np.flatnonzero(~np.isfinite(arr))]
            raise InvalidCommandError(name, f"non-finite values for {bad}")
        return arr

    def _initial_position(self) -> FloatArray:
        if self.config.initial_position is None:
            return np.array(self.description.rest, dtype=np.float64)
        try:
            q = np.asarray(self.config.initial_position, dtype=np.float64)
        except (TypeError, ValueError):
            raise SimConfigError("initial_position", "expected numbers") from None
        if q.shape != (self.description.n_joints,) or not np.all(np.isfinite(q)):
            raise SimConfigError("initial_position", f"expected {self.description.n_joints} finite joint positions")
        if not self.description.within_limits(q):
            raise SimConfigError("initial_position", "outside the joint limits")
        return q
