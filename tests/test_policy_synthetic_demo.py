"""The synthetic demonstrator produces what the robot on the stand-in produces (issue #7).

The closed-loop evaluation starts the policy at the stand-in's rest pose; if that observation is far outside the
demonstrations' distribution, every roll-out measures robustness to the mismatch rather than imitation. The old
demonstrator (hand frames ~90 deg off the robot's FK frames, head always turned, mouse 2 cm too high) put the rest
observation 5.6 std (RMS) from the nearest demonstration frame, 24 std on single dimensions.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from kinematics.description import RobotDescription
from kinematics.fk import ForwardKinematics
from kinematics.rotations import matrix_to_quaternion
from kinematics.targets import EyeParams
from policy.dataset.lerobot import LeRobotReader
from policy.flow import synthetic_demo as sd
from policy.flow.data import load_episodes, observation_vectors

REST_Z_BOUND = 3.0  # per-dimension |z| of the rest observation against the demonstrations' mean / std
REST_NN_BOUND = 1.0  # RMS distance (std units) from the rest observation to its nearest demonstration frame


def standin_rest_observation(description: RobotDescription, mouse_seed: int = 0) -> np.ndarray:
    """The policy's first observation in ``teleop-rt evaluate``: the stand-in at rest, read as PolicySource reads it."""
    from sim_backend import MouseConfig, SimBackend, SimConfig
    from teleop_rt.policy_source import ObservationBuilder

    with SimBackend(description, SimConfig(realtime=False, mouse=MouseConfig(seed=mouse_seed))) as sim:
        state, mouse = ObservationBuilder(description).row(sim, (EyeParams(), EyeParams()))
    return observation_vectors(state[None], mouse[None])[0]


def rest_shift(generate: Callable[..., object], root: Path, rest: np.ndarray) -> tuple[np.ndarray, float]:
    """(per-dimension z-scores, nearest-neighbour RMS distance) of ``rest`` against demonstrations written by ``generate``."""
    generate(root, episodes_per_mood=1, seconds=20.0, seed=0)
    obs = np.concatenate([e.obs for e in load_episodes(root)]).astype(np.float64)
    mean, std = obs.mean(0), np.maximum(obs.std(0), 0.01)  # the policy's normalisation (std floored at 0.01)
    z = (rest - mean) / std
    nn = float(np.sqrt((((obs - rest) / std) ** 2).mean(1)).min())
    return z, nn


def test_rest_observation_of_the_standin_lies_in_the_demonstrations(description: RobotDescription, tmp_path: Path) -> None:
    rest = standin_rest_observation(description)
    z, nn = rest_shift(sd.generate, tmp_path / "demo", rest)
    worst = int(np.argmax(np.abs(z)))
    from policy.flow.data import OBS_NAMES

    assert np.abs(z).max() < REST_Z_BOUND, f"{OBS_NAMES[worst]}: z = {z[worst]:.1f}"
    assert nn < REST_NN_BOUND, nn


def test_standin_constants_match_the_sim_backend(description: RobotDescription) -> None:
    from sim_backend import MouseConfig, SceneConfig, SimBackend, SimConfig

    scene, mouse = SceneConfig(), MouseConfig()
    assert (scene.table_center, scene.table_size, scene.table_height) == (
        sd.STANDIN_TABLE_CENTER,
        sd.STANDIN_TABLE_SIZE,
        sd.STANDIN_TABLE_HEIGHT,
    )
    assert (mouse.margin, mouse.max_speed) == (sd.STANDIN_MOUSE_MARGIN, sd.STANDIN_MOUSE_MAX_SPEED)
    with SimBackend(description, SimConfig(realtime=False)) as sim:
        T = np.linalg.inv(sim.scene.T_world_base)  # base <- world
        x0, x1, y0, y1 = scene.table_bounds(mouse.margin)
        corners = np.array([[x0, y0, sim.scene.table_top_z, 1.0], [x1, y1, sim.scene.table_top_z, 1.0]]) @ T.T
        p = sim.target_pose()
        assert p is not None
        assert p.position[2] == pytest.approx(sd.TABLE_Z, abs=1e-6)  # the mouse's height in the base frame
    np.testing.assert_allclose(
        corners[:, :3], [[sd.TABLE_X[0], sd.TABLE_Y[0], sd.TABLE_Z], [sd.TABLE_X[1], sd.TABLE_Y[1], sd.TABLE_Z]], atol=1e-9
    )


def test_observation_state_is_fk_of_the_recorded_joints(description: RobotDescription, tmp_path: Path) -> None:
    root = tmp_path / "demo"
    sd.generate(root, episodes_per_mood=1, seconds=4.0, seed=2, moods=("angry", "fear"))
    reader = LeRobotReader(root)
    fk = ForwardKinematics(description)
    f = description.frames
    for e in reader.episodes:
        arr = reader.episode_arrays(e["episode_index"])
        q, s = np.asarray(arr["observation.joint_position"], float), np.asarray(arr["observation.state"], float)
        np.testing.assert_allclose(q[0], description.rest, atol=1e-6)  # every episode starts at the rest pose
        assert np.abs(np.diff(q, axis=0)).max() > 1e-3  # and the robot moves
        for k in range(0, len(q), 7):
            fk.update(q[k])
            for sl, frame in ((slice(4, 7), f.left_end_effector), (slice(11, 14), f.right_end_effector)):
                np.testing.assert_allclose(s[k, sl], fk.transform(frame)[:3, 3], atol=1e-5)
            for sl, frame in ((slice(0, 4), f.head), (slice(7, 11), f.left_end_effector), (slice(14, 18), f.right_end_effector)):
                qa, qb = s[k, sl], matrix_to_quaternion(fk.transform(frame)[:3, :3])
                assert abs(float(np.dot(qa, qb))) == pytest.approx(1.0, abs=1e-6)


def test_hand_targets_are_relative_to_the_robots_rest_frames(description: RobotDescription) -> None:
    rig = sd.Rig.of(description)
    rng = np.random.default_rng(0)
    mouse = sd.mouse_path(40, rng)
    for mood in ("calm", "sad"):
        a = sd.demonstrate(mood, mouse, np.random.default_rng(1), rig=rig)
        np.testing.assert_allclose(a[0, 4:7], rig.left, atol=1e-9)  # frame 0: the rest pose
        np.testing.assert_allclose(a[0, 11:14], rig.right, atol=1e-9)
        q_rest = matrix_to_quaternion(rig.left_rotation)
        assert abs(float(np.dot(a[0, 7:11], q_rest))) == pytest.approx(1.0, abs=1e-9)


def test_generation_is_deterministic(tmp_path: Path) -> None:
    arrays = []
    for name in ("a", "b"):
        sd.generate(tmp_path / name, episodes_per_mood=1, seconds=2.0, seed=5, moods=("curious",))
        r = LeRobotReader(tmp_path / name)
        arrays.append(r.episode_arrays(r.episodes[0]["episode_index"]))
    for key in ("action", "observation.state", "observation.joint_position", "observation.target_pose"):
        np.testing.assert_array_equal(np.asarray(arrays[0][key]), np.asarray(arrays[1][key]))


def test_the_face_varies_within_a_mood_and_follows_it() -> None:
    """Issue #17: the eye parameters were constant per mood (std 0 within a mood), so seeing them told the mood for free."""
    rig = sd.default_rig()
    rng = np.random.default_rng(3)
    mouse = sd.mouse_path(300, rng)
    means = []
    for mood in sd.MOODS:
        eye = sd.demonstrate(mood, mouse, rng, rig=rig)[20:, 20:26]  # past the start ramp; left eye
        assert np.all(eye[:, :5].std(0) > 0.02), (mood, eye.std(0))  # lids, rotation, openness and horizontal gaze move
        lo, hi = np.array([EyeParams.RANGES[n] for n in EyeParams.RANGES]).T
        assert np.all(eye >= lo - 1e-9) and np.all(eye <= hi + 1e-9)
        means.append(eye[:, :4].mean(0))
    # ... and the moods still differ in their faces (mean lids / rotation / openness)
    d = np.linalg.norm(np.array(means)[:, None] - np.array(means)[None], axis=2)
    assert d[~np.eye(len(means), dtype=bool)].min() > 0.05
