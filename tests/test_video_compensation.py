"""Head-rotation compensation: the screen placed from the streamed numbers vs the true camera direction at capture.

The trace: an operator's head with slow sways and fast turns; the neck
follows through a 0.1 s delay and a 0.2 s servo (300 ms lag on slow
motion) and saturates at its 1.5 rad/s limit on the turns. Everything
runs in lock-step on a synthetic clock through the real streamer, and
every packet is parsed as a client would.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from kinematics.robot_interface import CameraIntrinsics
from kinematics.rotations import axis_angle_to_quaternion, quaternion_multiply, robot_quaternion_to_unity, unity_quaternion_to_robot
from video.compensation import (
    ComfortConfig,
    ScreenCompensator,
    angle_deg,
    rms,
    rotation_angle,
    rotation_difference,
    screen_orientation,
    screen_quad,
)
from video.packet import Flags, parse_frame
from video.streamer import VideoStreamConfig
from video.trace import NeckTrace, NeckTraceConfig, ReplayConfig, replay_lockstep


@pytest.fixture(scope="module")
def trace(description) -> NeckTrace:
    return NeckTrace(description, NeckTraceConfig(duration_s=10.0, seed=0))


@pytest.fixture(scope="module")
def replay(trace):
    return replay_lockstep(trace, ReplayConfig(state_hz=250.0))


def test_the_trace_lags_300_ms_and_saturates(trace) -> None:
    assert 0.28 <= trace.lag_s(0) <= 0.45  # 0.3 s of delay + servo; saturated turns add to it
    speed = trace.neck_speed()
    assert speed[:, 0].max() == pytest.approx(trace.velocity_limit[0])  # yaw saturates at its limit
    saturated = np.mean(speed[:, 0] > 0.999 * trace.velocity_limit[0])
    assert saturated > 0.05  # for a good part of the trace


def test_screen_from_streamed_numbers_matches_camera_at_capture_head_locked_is_off_by_the_lag(replay) -> None:
    assert len(replay.packets) > 250
    comp = replay.compensated_rms_deg
    locked = replay.head_locked_rms_deg
    lag = rms(replay.lag_deg)
    assert comp < 0.5  # the budget: < 0.5 deg RMS
    assert lag > 10.0  # the neck really lags (tens of degrees during turns)
    assert locked >= 0.9 * lag  # head-locked: off by the full lag (and the frame's age on top)
    assert locked > 50 * comp
    # A client without a head-pose history (current head * q_diff) lands in between: its own motion over the link.
    assert comp < rms(replay.current_head_deg) < locked


def test_loop_rate_states_with_extrapolation_still_meet_the_budget(trace) -> None:
    # 120 Hz states and frames taken 3 ms after capture: some captures are newer than the newest state.
    r = replay_lockstep(trace, ReplayConfig(state_hz=120.0, processing_s=0.003, camera_phase_s=0.001))
    flags = [parse_frame(p).header.flags for p in r.packets]
    assert any(f & Flags.EXTRAPOLATED for f in flags)
    assert r.compensated_rms_deg < 0.5
    assert r.head_locked_rms_deg > 50 * r.compensated_rms_deg


def test_latest_state_instead_of_the_capture_time_is_worse(trace, description) -> None:
    # The same frames stamped with the newest joint state at processing time (30 ms after capture).
    r_ok = replay_lockstep(trace, ReplayConfig(processing_s=0.03))
    assert r_ok.compensated_rms_deg < 0.5
    from video.history import JointStateHistory
    from video.trace import TraceOrientations

    orient = TraceOrientations(trace, JointStateHistory(description))
    errs = []
    for data in r_ok.packets:
        h = parse_frame(data).header
        t_cap = (h.capture_ns - 1_000_000_000) * 1e-9
        errs.append(angle_deg(orient.camera(t_cap + 0.03), orient.camera(t_cap)))
    assert rms(errs) > 5 * r_ok.compensated_rms_deg


def test_convention_q_diff_is_the_camera_seen_from_the_head() -> None:
    q_head = axis_angle_to_quaternion([0, 0, 1], 0.5)
    q_cam = axis_angle_to_quaternion([0, 0, 1], 0.2)  # the neck lags 0.3 rad behind a left turn
    d = rotation_difference(q_head, q_cam)
    assert rotation_angle(d) == pytest.approx(0.3)
    assert np.allclose(d, axis_angle_to_quaternion([0, 0, 1], -0.3))  # the screen sits 0.3 rad to the right of the head's forward
    assert angle_deg(screen_orientation(q_head, d), q_cam) < 1e-9
    # Unity head-local: a rotation about robot -z (to the right) is a positive rotation about Unity's y.
    du = robot_quaternion_to_unity(d)
    assert np.allclose(du, axis_angle_to_quaternion([0, 1, 0], 0.3))
    assert np.allclose(unity_quaternion_to_robot(du), d)
    # Composition holds in Unity axes too: unity(q_head) * unity(q_diff) = unity(q_cam).
    lhs = quaternion_multiply(robot_quaternion_to_unity(q_head), du)
    assert angle_deg(lhs, robot_quaternion_to_unity(q_cam)) < 1e-9


def test_screen_quad_subtends_the_field_of_view() -> None:
    k = CameraIntrinsics(width=640, height=480, fx=400.0, fy=400.0, cx=319.5, cy=239.5)
    quad = screen_quad(k, 2.0)
    assert quad.width_m == pytest.approx(3.2) and quad.height_m == pytest.approx(2.4)
    assert np.allclose(quad.centre_m, [2.0, 0.0, 0.0])
    off = screen_quad(CameraIntrinsics(640, 480, 400.0, 400.0, 339.5, 239.5), 2.0)
    assert off.centre_m[1] == pytest.approx(0.1)  # principal point 20 px right of centre: the image centre is 20 px left of the axis


def test_comfort_rate_limit_turns_a_glitch_into_a_bounded_turn() -> None:
    comp = ScreenCompensator(ComfortConfig(max_screen_rate_deg_s=180.0))
    head = np.array([0, 0, 0, 1.0])
    c0 = comp.update(0, head, head)
    assert not c0.rate_limited
    glitch = axis_angle_to_quaternion([0, 0, 1], math.radians(40))
    c1 = comp.update(33_000_000, glitch, head)  # 40 deg in one frame: a fault, not a neck
    assert c1.rate_limited
    assert angle_deg(c1.q_screen, head) == pytest.approx(180.0 * 0.033, rel=1e-6)
    steps = [angle_deg(c1.q_screen, head)]
    prev = c1.q_screen
    for k in range(2, 12):
        c = comp.update(k * 33_000_000, glitch, head)
        steps.append(angle_deg(c.q_screen, prev))
        prev = c.q_screen
    assert max(steps) <= 180.0 * 0.033 + 1e-6
    assert angle_deg(prev, glitch) < 1e-6  # it arrives


def test_comfort_holds_when_the_orientation_is_unknown_and_bounds_the_correction() -> None:
    comp = ScreenCompensator(ComfortConfig(max_correction_deg=30.0))
    cam = axis_angle_to_quaternion([0, 0, 1], math.radians(10))
    comp.update(0, cam, cam)
    held = comp.update(33_000_000, None, axis_angle_to_quaternion([0, 0, 1], math.radians(20)))
    assert held.orientation_held and angle_deg(held.q_screen, cam) < 1e-9
    assert rotation_angle(held.q_diff) == pytest.approx(math.radians(10))
    far = comp.update(66_000_000, cam, axis_angle_to_quaternion([0, 0, 1], math.radians(70)))
    assert far.angle_limited
    assert rotation_angle(far.q_diff) == pytest.approx(math.radians(30))
    assert far.raw_angle_deg == pytest.approx(60.0)
    # No operator head ever: head-locked numbers (identity), flagged.
    fresh = ScreenCompensator().update(0, cam, None)
    assert fresh.no_operator and rotation_angle(fresh.q_diff) < 1e-9


def test_bounds_do_not_act_on_the_lagging_neck_trace(replay) -> None:
    flags = [parse_frame(p).header.flags for p in replay.packets]
    assert not any(f & (Flags.RATE_LIMITED | Flags.ANGLE_LIMITED | Flags.ORIENTATION_HELD) for f in flags)


def test_stream_config_is_validated() -> None:
    from video.errors import VideoConfigError

    with pytest.raises(VideoConfigError):
        VideoStreamConfig(rate_hz=0)
    with pytest.raises(VideoConfigError):
        ComfortConfig(max_correction_deg=0)
