"""The MuJoCo stand-in: scene, servos, commands, eyes, rendering, threads (real MuJoCo, no mocks).

No timing thresholds: real-time tests only wait (with a generous deadline)
for things to happen, and check that disconnect finishes.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless OpenGL, before MuJoCo is imported
os.environ.setdefault("LP_NUM_THREADS", "1")

import math  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from kinematics.command_follower import FollowerConfig  # noqa: E402
from kinematics.fk import ForwardKinematics  # noqa: E402
from kinematics.robot_interface import BackendError, CameraFrame, Expression, JointCommand, RobotBackend  # noqa: E402
from kinematics.targets import EyeParams, Pose  # noqa: E402
from sim_backend import (  # noqa: E402
    CAMERAS,
    HEAD_CAMERA,
    OVERVIEW_CAMERA,
    InvalidCommandError,
    NotConnectedError,
    SceneConfig,
    SimBackend,
    SimConfig,
    build_scene,
    eye_geoms,
)

LOCKSTEP = SimConfig(realtime=False)


@pytest.fixture(scope="module")
def scene(description):
    return build_scene(description)


@pytest.fixture
def sim(description):
    with SimBackend(description, LOCKSTEP) as backend:
        yield backend


@pytest.fixture(scope="module")
def render_sim(description):
    """One lock-step backend for the rendering tests (its GL context lives in pytest's thread)."""
    with SimBackend(description, LOCKSTEP) as backend:
        yield backend


def command(q: np.ndarray, v: np.ndarray | None = None, stamp_ns: int = 0) -> JointCommand:
    velocity = np.zeros(len(q)) if v is None else np.asarray(v, dtype=float)
    return JointCommand(stamp_ns=stamp_ns, position=np.asarray(q, dtype=float), velocity=velocity)


def random_configurations(description, n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.uniform(description.lower, description.upper) for _ in range(n)]


# --- the scene -----------------------------------------------------------------------------------


def test_model_has_every_joint_with_the_description_limits(description, scene) -> None:
    m, ids = scene.model, scene.ids
    assert m.nu == description.n_joints
    for i, name in enumerate(description.joint_names):
        jid = m.joint(name).id
        assert ids.joint_ids[i] == jid
        assert m.jnt_type[jid] == mujoco.mjtJoint.mjJNT_HINGE
        np.testing.assert_array_equal(m.jnt_range[jid], [description.lower[i], description.upper[i]])
        act = ids.actuator_ids[i]
        assert m.actuator_trnid[act, 0] == jid
        np.testing.assert_array_equal(m.actuator_ctrlrange[act], [description.lower[i], description.upper[i]])
        assert m.actuator_forcerange[act, 1] > 0  # the URDF effort


def test_static_links_are_kept_as_bodies(description, scene) -> None:
    m = scene.model
    for frame in (description.base_frame, *vars(description.frames).values()):
        assert m.body(frame).id == scene.ids.body_ids[frame]
    assert m.cam_bodyid[scene.ids.camera_ids[HEAD_CAMERA]] == m.body(description.frames.head_camera).id
    assert all(m.geom_bodyid[g] == m.body(description.frames.face_screen).id for g in scene.ids.eye_geom_ids["left"])


def test_world_poses_match_the_ik_forward_kinematics(description, scene) -> None:
    m, ids = scene.model, scene.ids
    data = mujoco.MjData(m)
    fk = ForwardKinematics(description)
    T_base_world = np.linalg.inv(scene.T_world_base)
    frames = (
        description.frames.head_camera,
        description.frames.head_camera_optical,
        description.frames.face_screen,
        description.frames.left_end_effector,
        description.frames.right_end_effector,
    )
    for q in [description.rest, *random_configurations(description, 6)]:
        data.qpos[ids.qpos_adr] = q
        mujoco.mj_kinematics(m, data)
        for frame in frames:
            bid = ids.body_ids[frame]
            T_world = np.eye(4)
            T_world[:3, :3] = data.xmat[bid].reshape(3, 3)
            T_world[:3, 3] = data.xpos[bid]
            np.testing.assert_allclose(T_base_world @ T_world, fk.frame_transform(q, frame), atol=1e-6, err_msg=frame)


def test_head_camera_looks_along_the_frame_x_axis(description, scene) -> None:
    m, ids = scene.model, scene.ids
    data = mujoco.MjData(m)
    data.qpos[ids.qpos_adr] = random_configurations(description, 1, seed=5)[0]
    mujoco.mj_kinematics(m, data)
    mujoco.mj_camlight(m, data)
    R_cam = data.cam_xmat[ids.camera_ids[HEAD_CAMERA]].reshape(3, 3)
    R_frame = data.xmat[ids.body_ids[description.frames.head_camera]].reshape(3, 3)
    np.testing.assert_allclose(-R_cam[:, 2], R_frame[:, 0], atol=1e-9)  # MuJoCo looks along -z
    np.testing.assert_allclose(R_cam[:, 1], R_frame[:, 2], atol=1e-9)  # image up = frame z
    assert m.cam_fovy[ids.camera_ids[HEAD_CAMERA]] == pytest.approx(SceneConfig().head_camera_fovy)


def test_servo_gains_are_stable_at_the_timestep(scene) -> None:
    gains = scene.gains
    assert gains.max_frequency * scene.model.opt.timestep < 0.5
    np.testing.assert_allclose(gains.kv / gains.kp, gains.lead_time)
    assert scene.model.opt.gravity[2] == pytest.approx(-9.81)


# --- servos --------------------------------------------------------------------------------------


def time_to_reach(distance: np.ndarray, description, margin: float = FollowerConfig().margin) -> np.ndarray:
    """The time-optimal duration of a rest-to-rest move of ``distance`` under the velocity and acceleration limits."""
    v, a = description.velocity * margin, description.acceleration * margin
    d = np.abs(distance)
    return np.where(d < v**2 / a, 2 * np.sqrt(d / a), d / v + v / a)


def test_a_step_on_every_joint_settles_within_the_time_its_limits_allow(description, sim) -> None:
    q0 = np.array(sim.read_state().position)
    target = q0 + np.where(q0 + 0.25 <= description.upper, 0.25, -0.25)  # arms, torso, neck, ears: every joint
    applied = sim.send_command(command(target))
    np.testing.assert_array_equal(applied.position, target)
    np.testing.assert_allclose(sim.step(float(time_to_reach(target - q0, description).max()) + 0.3).position, target, atol=2e-3)


@pytest.mark.parametrize("joint", ["torso_yaw", "left_joint_2", "right_joint_4", "left_joint_6", "neck_pitch", "right_ear"])
def test_one_joint_step_settles_without_overshoot(description, sim, joint) -> None:
    i = description.index(joint)
    q0 = np.array(sim.read_state().position)
    target = q0.copy()
    target[i] += 0.2 if q0[i] + 0.2 <= description.upper[i] else -0.2
    sim.send_command(command(target))
    steps = int((time_to_reach(target - q0, description)[i] + 0.3) / 0.002)
    progress = np.array([(sim.step(0.002).position[i] - q0[i]) / (target[i] - q0[i]) for _ in range(steps)])
    assert progress.max() < 1.02  # the followed reference brakes onto the target; the servo tracks it without overshoot
    assert abs(progress[-1] - 1.0) < 0.01  # within 2 mrad, 0.3 s after the limits' own time


def test_the_stand_in_never_moves_faster_than_its_limits(description, sim) -> None:
    """A 1.8 rad neck-yaw step (27 rad/s in the stand-in before commands were followed), then bunched commands:
    after a 100 ms silence, twelve commands at once, each a full tick of motion at 1.4 x the limit."""
    i = description.index("neck_yaw")
    vmax = description.velocity
    q = np.array(sim.read_state().position)
    q[i] = -0.9
    sim.send_command(command(q))
    speeds = [np.abs(sim.step(0.002).velocity) for _ in range(1000)]
    target = np.array(q)
    zeros = np.zeros(description.n_joints)
    for _ in range(4):
        sim.step(0.1)
        now = sim.read_state().stamp_ns
        for k in range(12):  # the backlog: each meant for its own tick, all in the past
            target[i] = min(target[i] + 1.4 * vmax[i] / 120.0, description.upper[i])
            sim.send_command(JointCommand(stamp_ns=now, position=target.copy(), velocity=zeros, effective_ns=now - (11 - k) * 8_333_333))
        speeds += [np.abs(sim.step(0.002).velocity) for _ in range(100)]
    speeds = np.array(speeds)
    assert np.all(speeds <= vmax), (speeds.max(axis=0) / vmax).round(3).tolist()
    assert speeds[:, i].max() > 0.9 * vmax[i]  # it did move as fast as allowed
    counters = sim.command_counters()
    assert counters.limited_steps > 0 and counters.accepted == 1 + 48 and counters.late > 0


def test_stalls_and_bunched_commands_on_every_joint_stay_within_the_speed_limits(description, sim) -> None:
    """Full swings on every joint at once, and every 40 ticks a stall of 2-13 ticks whose commands then come at
    once. With one servo reference held over each physics chunk the servos overshot the followed speed by up to
    ~5 % (the left wrist reached 1.004 x its limit here, the follower at 0.96 of it); with one per step aimed at
    the step's end, ~1.5 %; aimed at its start (the explicit stiffness's), 0.2-0.4 %."""
    vmax, zeros = description.velocity, np.zeros(description.n_joints)
    lo, hi = description.lower, description.upper
    rng = np.random.default_rng(0)
    sim.reset_peak_speed()
    for n in range(1, 120 * 20):
        now = sim.read_state().stamp_ns
        target = 0.5 * (lo + hi) + (0.35 if (n // 72) % 2 else -0.35) * (hi - lo)
        if n % 40 == 0:
            gap = int(rng.integers(2, 14))
            sim.step(gap / 120)
            arrival = sim.read_state().stamp_ns
            for k in range(gap):  # each meant for its own tick, from the stall's start
                sim.send_command(JointCommand(stamp_ns=arrival, position=target, velocity=zeros, effective_ns=now + (k + 1) * 8_333_333))
        sim.send_command(JointCommand(stamp_ns=now, position=target, velocity=zeros, effective_ns=now + 8_333_333))
        sim.step(1 / 120)
    ratio = sim.peak_speed() / vmax
    assert np.all(ratio <= 1.0), dict(zip(description.joint_names, ratio.round(3)))
    assert ratio.max() <= 1.01 * FollowerConfig().margin  # the servos follow the follower's speed, not faster
    assert ratio.max() > 0.9  # they did swing as fast as allowed
    assert sim.command_counters().late > 0


def test_a_late_stale_or_repeated_command_changes_nothing_it_should_not(description, sim) -> None:
    i = description.index("neck_yaw")
    q_new, q_old = np.array(description.rest), np.array(description.rest)
    q_new[i], q_old[i] = 0.3, -0.3
    t = sim.read_state().stamp_ns
    sim.send_command(JointCommand(stamp_ns=t, position=q_new, velocity=np.zeros(description.n_joints), effective_ns=t + 8_000_000))
    sim.send_command(JointCommand(stamp_ns=t, position=q_old, velocity=np.zeros(description.n_joints), effective_ns=t))  # reordered: older
    assert sim.command_counters().stale == 1
    assert sim.step(1.5).position[i] == pytest.approx(0.3, abs=2e-3)
    with pytest.raises(InvalidCommandError):
        sim.send_command(JointCommand(stamp_ns=t, position=q_new, velocity=np.zeros(description.n_joints), effective_ns=1.5))  # type: ignore[arg-type]


def test_the_rest_pose_holds_under_gravity(description, sim) -> None:
    assert sim.model.opt.gravity[2] < -9.0
    state = sim.step(2.0)
    np.testing.assert_allclose(state.position, description.rest, atol=1e-6)
    np.testing.assert_allclose(state.velocity, 0.0, atol=1e-6)


def test_servos_hold_the_arms_even_without_gravity_compensation(description) -> None:
    config = replace(LOCKSTEP, scene=SceneConfig(gravity_compensation=False))
    with SimBackend(description, config) as backend:
        state = backend.step(2.0)
    # stiffness alone: the light wrists (kp ~ 28 N m/rad) sag most, ~0.03 rad
    np.testing.assert_allclose(state.position, description.rest, atol=0.05)


def test_a_ramp_is_tracked_without_lag_with_or_without_velocity_in_the_command(description) -> None:
    """The servo's velocity feed-forward is the followed trajectory's own velocity, so a position-only stream (a
    plain ros2_control user) is tracked as closely as one that carries its velocity."""

    def worst_error(feed_forward: bool) -> float:
        with SimBackend(description, LOCKSTEP) as backend:
            i = description.index("neck_yaw")
            speed, errors = 0.5, []  # [rad/s] a ramp
            for k in range(150):
                t = k * 0.004
                q, v = np.array(description.rest), np.zeros(description.n_joints)
                q[i] += speed * t
                v[i] = speed if feed_forward else 0.0
                now = backend.read_state().stamp_ns
                backend.send_command(JointCommand(stamp_ns=now, position=q, velocity=v, effective_ns=now))
                state = backend.step(0.004)
                errors.append(abs(state.position[i] - (q[i] + speed * 0.004)))
            return max(errors[100:])

    with_v, without_v = worst_error(True), worst_error(False)
    assert with_v < 2e-3 and without_v < 2e-3, (with_v, without_v)  # 4 ms of the ramp


def test_lockstep_runs_are_identical(description) -> None:
    def run() -> list:
        out = []
        with SimBackend(description, LOCKSTEP) as backend:
            rng = np.random.default_rng(11)
            for _ in range(20):
                q = description.rest + rng.uniform(-0.2, 0.2, description.n_joints)
                backend.send_command(command(np.clip(q, description.lower, description.upper)))
                state = backend.step(0.02)
                pose = backend.target_pose()
                out.append((state.stamp_ns, state.position.copy(), state.velocity.copy(), pose.position.copy(), pose.orientation.copy()))
        return out

    a, b = run(), run()
    for ra, rb in zip(a, b):
        assert ra[0] == rb[0]
        for xa, xb in zip(ra[1:], rb[1:]):
            assert np.array_equal(xa, xb)


def test_state_stamps_follow_sim_time(sim) -> None:
    s0 = sim.read_state()
    s1 = sim.step(0.1)
    assert s0.stamp_ns == LOCKSTEP.lockstep_start_ns
    assert s1.stamp_ns - s0.stamp_ns == 100_000_000
    assert sim.sim_time_s == pytest.approx(0.1)
    assert not s1.position.flags.writeable


# --- commands ------------------------------------------------------------------------------------


def _bad_commands(n: int) -> list:
    good = np.zeros(n)
    nan = good.copy()
    nan[3] = np.nan
    return [
        JointCommand(0, nan, good),
        JointCommand(0, good, np.full(n, np.inf)),
        JointCommand(0, np.zeros(n - 1), good),
        JointCommand(0, np.zeros((n, 1)), good),
        JointCommand(0, ["a"] * n, good),
        JointCommand(0, [None] * n, good),
        JointCommand(1.5, good, good),
        {"position": good, "velocity": good},
        good,
        None,
    ]


def test_malformed_commands_are_refused_and_change_nothing(description, sim) -> None:
    before = sim.send_command(command(description.rest))
    sim.step(0.01)
    ctrl = sim.data.ctrl.copy()
    for bad in _bad_commands(description.n_joints):
        with pytest.raises(InvalidCommandError) as info:
            sim.send_command(bad)
        assert isinstance(info.value, BackendError)
        assert str(info.value)
    assert sim.last_command is before
    sim.step(0.01)
    np.testing.assert_array_equal(sim.data.ctrl, ctrl)


def test_out_of_limit_commands_are_clipped_and_reported(description, sim) -> None:
    q = np.array(description.rest)
    v = np.zeros(description.n_joints)
    i, j = description.index("neck_pitch"), description.index("left_ear")
    q[i] = description.upper[i] + 1.0
    v[j] = -10 * description.velocity[j]
    applied = sim.send_command(command(q, v, stamp_ns=42))
    assert applied.stamp_ns == 42
    assert applied.position[i] == description.upper[i]
    assert applied.velocity[j] == -description.velocity[j]
    assert description.within_limits(applied.position)
    ctrl = []
    for _ in range(400):
        sim.step(0.004)
        ctrl.append(sim.data.ctrl[sim.scene.ids.actuator_ids[i]])
    assert max(ctrl) <= description.upper[i] and ctrl[-1] == pytest.approx(description.upper[i])


def test_commands_need_a_connection(description) -> None:
    backend = SimBackend(description, LOCKSTEP)
    with pytest.raises(NotConnectedError):
        backend.send_command(command(description.rest))
    assert backend.read_state() is None and backend.target_pose() is None
    assert not any(h.alive for h in backend.health())


def test_brake_stops_within_the_acceleration_limit_and_holds(description, sim) -> None:
    i = description.index("left_joint_1")
    q = np.array(description.rest)
    q[i] += 1.0
    sim.send_command(command(q))
    moving = sim.step(0.3)
    v0 = moving.velocity[i]
    assert abs(v0) > 0.5
    sim.brake()
    held = sim.last_command
    np.testing.assert_array_equal(held.velocity, 0.0)
    velocities = np.array([sim.step(0.002).velocity[i] for _ in range(500)])
    state = sim.read_state()
    a = description.acceleration[i]
    stop = int(np.argmax(np.abs(velocities) < 1e-3))
    assert abs(v0 - velocities[stop]) / (0.002 * (stop + 1)) <= 1.05 * a  # on average, the reference's deceleration (0.96 a)
    # At the switch from cruising to braking the servo overshoots the reference's deceleration for a few ms (its
    # acceleration feed-forward is sized for the joint's largest inertia): 20 ms windows stay within 1.25 a
    # (the old brake, a position hold, decelerated at 9.4 a).
    assert np.max(np.abs(velocities[10:] - velocities[:-10])) / 0.02 <= 1.25 * a
    assert abs(state.position[i] - moving.position[i]) <= v0**2 / (2 * 0.96 * a) + 0.01  # the stopping distance
    np.testing.assert_allclose(state.velocity, 0.0, atol=1e-3)
    assert "braking" in sim.health()[0].detail
    sim.send_command(command(q))  # the next command releases the brake
    np.testing.assert_allclose(sim.step(1.5).position[i], q[i], atol=2e-3)


def test_it_is_a_robot_backend(sim) -> None:
    assert isinstance(sim, RobotBackend)
    assert all(h.alive for h in sim.health())


def test_target_pose_is_the_mouse_in_the_base_frame(description, sim) -> None:
    sim.step(3.0)
    pose = sim.target_pose()
    assert isinstance(pose, Pose)
    position, quat = sim.mouse.pose_at(sim.sim_time_s)
    T_base_world = np.linalg.inv(sim.scene.T_world_base)
    np.testing.assert_allclose(pose.position, (T_base_world @ np.append(position, 1.0))[:3], atol=1e-12)
    np.testing.assert_allclose(abs(np.dot(pose.orientation, quat)), 1.0, atol=1e-12)
    x_min, x_max, y_min, y_max = sim.scene.config.table_bounds()
    assert x_min <= position[0] <= x_max and y_min <= position[1] <= y_max
    np.testing.assert_allclose(sim.data.mocap_pos[sim.scene.ids.mouse_mocap_id], position)


# --- eyes ----------------------------------------------------------------------------------------


def test_eye_parameters_move_the_eye_geoms(description, sim) -> None:
    m = sim.model
    eye, upper, lower = sim.scene.ids.eye_geom_ids["left"]
    open_eye = {g: (m.geom_pos[g].copy(), m.geom_size[g].copy(), m.geom_quat[g].copy()) for g in (eye, upper, lower)}
    sim.set_expression(Expression(left_eye=EyeParams(upper_lid=-0.5, lower_lid=0.5, rotation=0.4, scale=0.5, gaze_x=1.0, gaze_y=-1.0)))
    sim.step(0.002)
    assert m.geom_size[eye][2] == pytest.approx(0.5 * open_eye[eye][1][2])  # scale: half as tall
    assert m.geom_pos[eye][1] > open_eye[eye][0][1] and m.geom_pos[eye][2] < open_eye[eye][0][2]  # gaze: to its left, down
    assert m.geom_quat[eye][1] == pytest.approx(math.sin(0.2))  # rotation about the face normal (x)
    # ... and the kinematics (what is rendered) follows it
    face = sim.data.xmat[sim.scene.ids.body_ids[description.frames.face_screen]].reshape(3, 3)
    for g in (eye, upper, lower):
        R_face_geom = face.T @ sim.data.geom_xmat[g].reshape(3, 3)
        np.testing.assert_allclose(
            R_face_geom, [[1, 0, 0], [0, math.cos(0.4), -math.sin(0.4)], [0, math.sin(0.4), math.cos(0.4)]], atol=1e-9
        )
    assert m.geom_size[upper][2] > open_eye[upper][1][2] and m.geom_size[lower][2] > open_eye[lower][1][2]  # lids cover more
    right_eye = sim.scene.ids.eye_geom_ids["right"][0]
    np.testing.assert_allclose(m.geom_size[right_eye], open_eye[eye][1])  # the other eye stays open


def test_closed_lids_cover_the_whole_eye() -> None:
    for rotation in (0.0, 0.7):
        g = eye_geoms(EyeParams(upper_lid=-1.0, lower_lid=1.0, rotation=rotation), "right")
        # in the eye's own frame: the upper lid reaches down to the centre, the lower lid up to it
        for lid, sign in ((g.upper_lid, 1.0), (g.lower_lid, -1.0)):
            offset = lid.pos[1:] - g.eye.pos[1:]
            local_z = -math.sin(rotation) * offset[0] + math.cos(rotation) * offset[1]
            assert sign * local_z - lid.size[2] == pytest.approx(0.0, abs=1e-12)
            assert sign * local_z + lid.size[2] >= g.eye.size[2]  # and past the eye's edge
            assert lid.size[1] > g.eye.size[1]
            assert lid.pos[0] > g.eye.pos[0]  # in front of the disc


def _eye_pixels(image: np.ndarray) -> np.ndarray:
    r, g, b = (image[..., k].astype(int) for k in range(3))
    return (b > 120) & (g > 100) & (b > r + 40)  # the light-blue eyes on the dark screen


def test_rendered_face_follows_the_expression(render_sim) -> None:
    render_sim.set_expression(Expression())
    open_pixels = _eye_pixels(render_sim.render("face").image)
    closed = EyeParams(upper_lid=-1.0, lower_lid=1.0)
    render_sim.set_expression(Expression(left_eye=closed, right_eye=closed))
    closed_pixels = _eye_pixels(render_sim.render("face").image)
    render_sim.set_expression(Expression(left_eye=EyeParams(scale=0.5), right_eye=EyeParams(scale=0.5)))
    half_pixels = _eye_pixels(render_sim.render("face").image)
    render_sim.set_expression(Expression(left_eye=EyeParams(gaze_x=1.0), right_eye=EyeParams(gaze_x=1.0)))
    gaze_pixels = _eye_pixels(render_sim.render("face").image)
    render_sim.set_expression(Expression())
    assert open_pixels.sum() > 2000
    assert closed_pixels.sum() < 0.02 * open_pixels.sum()
    assert 0.4 < half_pixels.sum() / open_pixels.sum() < 0.6
    # gaze_x > 0: towards the robot's left, which a viewer facing it sees on the image's right
    assert np.nonzero(gaze_pixels)[1].mean() > np.nonzero(open_pixels)[1].mean() + 10


def test_expression_must_be_an_expression(sim) -> None:
    with pytest.raises(InvalidCommandError):
        sim.set_expression(EyeParams())


# --- rendering -----------------------------------------------------------------------------------


def test_head_camera_frame(render_sim) -> None:
    frame = render_sim.render(HEAD_CAMERA)
    assert isinstance(frame, CameraFrame)
    assert frame.image.shape == (480, 640, 3) and frame.image.dtype == np.uint8
    assert frame.image.std() > 10
    assert frame.camera == HEAD_CAMERA
    assert frame.stamp_ns == render_sim.read_state().stamp_ns
    fy = 240.0 / math.tan(math.radians(SceneConfig().head_camera_fovy) / 2)
    k = frame.intrinsics
    assert (k.width, k.height) == (640, 480)
    assert k.fx == pytest.approx(fy) and k.fy == pytest.approx(fy)
    assert (k.cx, k.cy) == (319.5, 239.5)
    dropped = render_sim.dropped_frames(HEAD_CAMERA)
    again = render_sim.render(HEAD_CAMERA)  # replaces an unread frame: one dropped
    assert again.frame_id == frame.frame_id + 1
    assert render_sim.dropped_frames(HEAD_CAMERA) == dropped + 1
    assert render_sim.latest_frame(HEAD_CAMERA) is again
    assert not again.image.flags.writeable  # shared with every reader


def test_the_mouse_appears_where_the_intrinsics_project_it(description, render_sim) -> None:
    fk = ForwardKinematics(description)
    q = np.array(render_sim.read_state().position)
    q[description.index("neck_pitch")] = 0.55  # look down at the table
    render_sim.send_command(command(q))
    render_sim.step(0.6)
    q_now = np.array(render_sim.read_state().position)
    frame = render_sim.render(HEAD_CAMERA)
    seg = render_sim.render_segmentation(HEAD_CAMERA)
    body_geom = render_sim.model.geom("mouse_body").id
    rows, cols = np.nonzero(seg == body_geom)
    assert len(rows) > 30, "the mouse is not in view"
    data = render_sim.data
    centre_world = data.geom_xpos[body_geom]
    T_base_optical = fk.frame_transform(q_now, description.frames.head_camera_optical)
    p_world = np.append(centre_world, 1.0)
    p_optical = np.linalg.inv(T_base_optical) @ np.linalg.inv(render_sim.scene.T_world_base) @ p_world
    uvw = frame.intrinsics.matrix() @ p_optical[:3]
    u, v = uvw[:2] / uvw[2]
    assert abs(cols.mean() - u) < 2.0 and abs(rows.mean() - v) < 2.0


def test_overview_and_face_cameras_render(render_sim) -> None:
    for camera in CAMERAS:
        frame = render_sim.render(camera)
        assert frame.image.shape == (480, 640, 3) and frame.image.std() > 10
    seg = render_sim.render_segmentation(OVERVIEW_CAMERA)
    assert np.isin(seg, render_sim.scene.ids.mouse_geom_ids).any()  # the mouse is in the outside view


def test_rendering_is_lockstep_only_and_knows_its_cameras(description, render_sim) -> None:
    with pytest.raises(BackendError):
        render_sim.render("nope")
    assert render_sim.latest_frame("nope") is None
    realtime = SimBackend(description, SimConfig(realtime=True))
    with pytest.raises(NotConnectedError):
        realtime.render(HEAD_CAMERA)
    with pytest.raises(NotConnectedError):
        realtime.step(0.1)


# --- real time -----------------------------------------------------------------------------------


def _wait_for(condition, deadline_s: float = 30.0) -> bool:
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        if condition():
            return True
        time.sleep(0.01)
    return False


def test_realtime_threads_step_render_and_stop(description) -> None:
    backend = SimBackend(description, SimConfig(realtime=True, stream_cameras=(HEAD_CAMERA, OVERVIEW_CAMERA)))
    backend.connect()
    try:
        backend.connect()  # idempotent
        first = backend.read_state()
        assert first is not None
        assert _wait_for(lambda: backend.sim_time_s > 0.2)
        assert _wait_for(lambda: backend.latest_frame(HEAD_CAMERA) is not None and backend.latest_frame(OVERVIEW_CAMERA) is not None)
        assert all(h.alive for h in backend.health()), backend.health()
        frame = backend.latest_frame(HEAD_CAMERA)
        assert frame.image.shape == (480, 640, 3) and frame.stamp_ns <= time.monotonic_ns()
        state = backend.read_state()
        assert state.stamp_ns > first.stamp_ns
        i = description.index("neck_yaw")
        q = np.array(state.position)
        q[i] += 0.3
        backend.send_command(command(q, stamp_ns=time.monotonic_ns()))
        assert _wait_for(lambda: abs(backend.read_state().position[i] - q[i]) < 1e-2)
        assert _wait_for(lambda: backend.latest_frame(HEAD_CAMERA).frame_id > frame.frame_id)
    finally:
        backend.disconnect()
    assert not backend.is_connected
    assert not [t.name for t in threading.enumerate() if t.name.startswith("sim-")]
    assert not np.any(backend.last_command.velocity)  # disconnect braked first
    backend.disconnect()  # idempotent
    assert not any(h.alive for h in backend.health())
    stopped_at = backend.sim_time_s
    with pytest.raises(NotConnectedError):
        backend.send_command(command(description.rest))
    assert backend.sim_time_s == stopped_at
