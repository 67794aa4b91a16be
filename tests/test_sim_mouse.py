"""The mouse prop's path: bounded, smooth, seeded (pure: no MuJoCo, no clock)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_backend.errors import SimBackendError, SimConfigError
from sim_backend.mouse import MouseConfig, MouseTrajectory

BOUNDS = (0.51, 0.99, -0.44, 0.44)
Z = 0.75
DT = 0.005


def sample(traj: MouseTrajectory, duration: float = 200.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    ts = np.arange(0.0, duration, DT)
    states = [traj.state_at(float(t)) for t in ts]
    P = np.array([s.position for s in states])
    V = np.array([s.velocity for s in states])
    A = np.array([s.acceleration for s in states])
    yaw = np.array([s.yaw for s in states])
    return ts, P, V, A, yaw


@pytest.fixture(scope="module")
def path() -> tuple[MouseTrajectory, tuple[np.ndarray, ...]]:
    traj = MouseTrajectory(BOUNDS, Z, MouseConfig(seed=7))
    return traj, sample(traj)


def test_stays_on_the_table(path) -> None:
    _, (_, P, _, _, _) = path
    x_min, x_max, y_min, y_max = BOUNDS
    assert P[:, 0].min() >= x_min and P[:, 0].max() <= x_max
    assert P[:, 1].min() >= y_min and P[:, 1].max() <= y_max
    assert np.all(P[:, 2] == Z)
    # and it uses the table, not one corner
    assert np.ptp(P[:, 0]) > 0.5 * (x_max - x_min) and np.ptp(P[:, 1]) > 0.5 * (y_max - y_min)


def test_speed_and_acceleration_are_bounded(path) -> None:
    traj, (_, _, V, A, _) = path
    speed = np.linalg.norm(V, axis=1)
    assert speed.max() <= traj.max_speed + 1e-12
    assert np.linalg.norm(A, axis=1).max() <= traj.max_acceleration + 1e-9
    assert traj.max_acceleration == pytest.approx(2 * 0.25 / 0.35)
    # it scurries and it pauses
    assert speed.mean() > 0.03
    assert np.mean(speed < 1e-9) > 0.02


def test_derivatives_are_consistent_and_continuous(path) -> None:
    traj, (ts, P, V, A, _) = path
    # central differences of position / velocity match the analytic derivatives
    np.testing.assert_allclose((P[2:] - P[:-2]) / (2 * DT), V[1:-1], atol=traj.max_acceleration * DT)
    np.testing.assert_allclose((V[2:] - V[:-2]) / (2 * DT), A[1:-1], atol=5 * traj.max_acceleration * DT / 0.35)
    # C2 across knots: no jump in velocity or acceleration at a segment boundary
    T = traj.config.segment_duration
    for k in range(1, 200):
        before, after = traj.state_at(k * T - 1e-9), traj.state_at(k * T + 1e-9)
        np.testing.assert_allclose(before.velocity, after.velocity, atol=1e-6)
        np.testing.assert_allclose(before.acceleration, after.acceleration, atol=1e-6)


def test_heading_follows_the_velocity(path) -> None:
    _, (_, _, V, _, yaw) = path
    moving = np.linalg.norm(V, axis=1) > 1e-3
    direction = np.arctan2(V[moving, 1], V[moving, 0])
    np.testing.assert_allclose(np.angle(np.exp(1j * (yaw[moving] - direction))), 0.0, atol=1e-9)
    _, quat = MouseTrajectory(BOUNDS, Z, MouseConfig(seed=7)).pose_at(12.3)
    assert quat.shape == (4,) and np.linalg.norm(quat) == pytest.approx(1.0)
    assert quat[0] == 0.0 and quat[1] == 0.0  # yaw only


def test_heading_turns_smoothly_through_stops(path) -> None:
    _, (_, _, V, _, yaw) = path
    still = np.linalg.norm(V, axis=1) < 1e-9
    turn = np.abs(np.angle(np.exp(1j * np.diff(yaw))))
    # while sitting still the mouse turns on the spot, at most ~pi in one segment (smoothstep peak 1.5/segment)
    assert turn[still[:-1] & still[1:]].max() < 1.5 * math.pi / 0.35 * DT + 1e-9


def test_same_seed_same_path_whatever_was_asked_before() -> None:
    a = MouseTrajectory(BOUNDS, Z, MouseConfig(seed=3))
    b = MouseTrajectory(BOUNDS, Z, MouseConfig(seed=3))
    late = b.pose_at(95.0)  # b generates far ahead first
    for t in np.linspace(0.0, 100.0, 301):
        pa, qa = a.pose_at(float(t))
        pb, qb = b.pose_at(float(t))
        assert np.array_equal(pa, pb) and np.array_equal(qa, qb)
    assert np.array_equal(a.pose_at(95.0)[0], late[0])


def test_different_seeds_differ() -> None:
    a = MouseTrajectory(BOUNDS, Z, MouseConfig(seed=1))
    b = MouseTrajectory(BOUNDS, Z, MouseConfig(seed=2))
    gaps = [np.linalg.norm(a.pose_at(t)[0] - b.pose_at(t)[0]) for t in np.linspace(0.0, 30.0, 61)]
    assert max(gaps) > 0.1


@pytest.mark.parametrize("t", [-0.1, float("nan"), float("inf")])
def test_bad_time_is_refused(t: float) -> None:
    traj = MouseTrajectory(BOUNDS, Z)
    with pytest.raises(SimConfigError):
        traj.pose_at(t)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"max_speed": 0.0},
        {"segment_duration": -1.0},
        {"pause_probability": 1.0},
        {"seed": -1},
        {"min_step_fraction": 0.0},
        {"max_pause_segments": 0},
    ],
)
def test_bad_config_is_refused(kwargs: dict) -> None:
    with pytest.raises(SimConfigError) as info:
        MouseConfig(**kwargs)
    assert isinstance(info.value, SimBackendError)


def test_empty_bounds_are_refused() -> None:
    with pytest.raises(SimConfigError):
        MouseTrajectory((1.0, 0.5, 0.0, 1.0), Z)
