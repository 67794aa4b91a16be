"""Training windows from a LeRobot dataset, and the policy's observation / action layouts.

Per frame (10 Hz), from the dataset's columns (``docs/dataset.md``):

* observation (:data:`OBS_NAMES`, 33): from ``observation.state`` (measured)
  the head orientation (6D), left / right end-effector position (3) + 6D;
  from ``observation.target_pose`` the mouse position (3) + 6D.
* action (:data:`ACTION_NAMES`, 38): from ``action`` (the ``BodyTargets``
  sent to IK) the head orientation (6D), left / right end-effector position +
  6D, ears (2), left / right eye parameters (6 + 6).

6D rotation = the first two columns of the rotation matrix (Zhou et al.),
computed here from the stored quaternions ``(x, y, z, w)``; back to a
quaternion by Gram-Schmidt (:func:`kinematics.rotations.rotation_6d_to_quaternion`)
when a chunk step becomes :class:`~kinematics.targets.BodyTargets`.

A window at frame ``i`` of an episode: the observation frames
``i-H+1 .. i`` (the first frame repeated before the episode's start) and the
action frames ``i .. i+Tp-1`` (the last frame repeated after its end), as in
Diffusion Policy's padded sampler. Validation: the last ``val_fraction`` of
every episode (so all moods appear in both splits); training windows end
before it.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray

from kinematics.rotations import rotation_6d_to_quaternion
from kinematics.targets import BodyTargets
from policy.dataset.features import MOODS, TASK_SLICES
from policy.dataset.lerobot import DatasetError, LeRobotReader
from policy.dataset.targets import targets_from_action
from policy.flow.errors import TrainError

R6 = ("r00", "r10", "r20", "r01", "r11", "r21")
OBS_NAMES: tuple[str, ...] = tuple(
    [f"head.{n}" for n in R6]
    + [f"left_ee.{n}" for n in ("x", "y", "z", *R6)]
    + [f"right_ee.{n}" for n in ("x", "y", "z", *R6)]
    + [f"target.{n}" for n in ("x", "y", "z", *R6)]
)
ACTION_NAMES: tuple[str, ...] = tuple(
    [f"head.{n}" for n in R6]
    + [f"left_ee.{n}" for n in ("x", "y", "z", *R6)]
    + [f"right_ee.{n}" for n in ("x", "y", "z", *R6)]
    + ["left_ear", "right_ear"]
    + [f"left_eye.{n}" for n in ("upper_lid", "lower_lid", "rotation", "scale", "gaze_x", "gaze_y")]
    + [f"right_eye.{n}" for n in ("upper_lid", "lower_lid", "rotation", "scale", "gaze_x", "gaze_y")]
)
OBS_DIM = len(OBS_NAMES)  # 33
ACTION_DIM = len(ACTION_NAMES)  # 38


def quat_to_6d(q: ArrayLike) -> NDArray[np.float64]:
    """(..., 4) quaternions (x, y, z, w), normalised here -> (..., 6) first two rotation-matrix columns."""
    arr = np.asarray(q, dtype=np.float64)
    arr = arr / np.linalg.norm(arr, axis=-1, keepdims=True)
    x, y, z, w = arr[..., 0], arr[..., 1], arr[..., 2], arr[..., 3]
    c0 = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y + z * w), 2 * (x * z - y * w)], axis=-1)
    c1 = np.stack([2 * (x * y - z * w), 1 - 2 * (x * x + z * z), 2 * (y * z + x * w)], axis=-1)
    return np.concatenate([c0, c1], axis=-1)


def _pose9(pose7: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.concatenate([pose7[..., :3], quat_to_6d(pose7[..., 3:7])], axis=-1)


def observation_vectors(state: ArrayLike, target_pose: ArrayLike) -> NDArray[np.float64]:
    """(n, 33) policy observations from ``observation.state`` (n, 32) and ``observation.target_pose`` (n, 7)."""
    s = np.atleast_2d(np.asarray(state, dtype=np.float64))
    tp = np.atleast_2d(np.asarray(target_pose, dtype=np.float64))
    return np.concatenate(
        [quat_to_6d(s[:, TASK_SLICES["head"]]), _pose9(s[:, TASK_SLICES["left_ee"]]), _pose9(s[:, TASK_SLICES["right_ee"]]), _pose9(tp)],
        axis=1,
    )


def action_vectors(action: ArrayLike) -> NDArray[np.float64]:
    """(n, 38) policy actions from dataset ``action`` rows (n, 32)."""
    a = np.atleast_2d(np.asarray(action, dtype=np.float64))
    return np.concatenate(
        [
            quat_to_6d(a[:, TASK_SLICES["head"]]),
            _pose9(a[:, TASK_SLICES["left_ee"]]),
            _pose9(a[:, TASK_SLICES["right_ee"]]),
            a[:, TASK_SLICES["ears"]],
            a[:, TASK_SLICES["left_eye"]],
            a[:, TASK_SLICES["right_eye"]],
        ],
        axis=1,
    )


def action_row(vec: ArrayLike) -> NDArray[np.float64]:
    """A policy action (38,) back to the dataset's 32-value ``action`` layout (quaternions by Gram-Schmidt; ears clipped to [-pi, pi]).

    Raises:
        kinematics.errors.InvalidTargetError: a degenerate 6D rotation (non-finite or parallel columns).
    """
    v = np.asarray(vec, dtype=np.float64)
    out = np.empty(32)
    out[TASK_SLICES["head"]] = rotation_6d_to_quaternion(v[0:6])
    out[4:7] = v[6:9]
    out[7:11] = rotation_6d_to_quaternion(v[9:15])
    out[11:14] = v[15:18]
    out[14:18] = rotation_6d_to_quaternion(v[18:24])
    out[TASK_SLICES["ears"]] = np.clip(v[24:26], -math.pi, math.pi)
    out[TASK_SLICES["left_eye"]] = v[26:32]
    out[TASK_SLICES["right_eye"]] = v[32:38]
    return out


def body_targets(vec: ArrayLike, stamp_ns: int = 0) -> BodyTargets:
    """:class:`BodyTargets` of one policy action (38,) (eye parameters clipped into their ranges)."""
    return targets_from_action(action_row(vec), (True, True), stamp_ns)


def dataset_fingerprint(root: str | Path) -> str:
    """sha256 over the episodes (index, tasks, length, data checksum; the data file's bytes where no checksum is stored)."""
    reader = LeRobotReader(root)
    h = hashlib.sha256()
    h.update(repr(sorted(reader.info.get("features", {}))).encode())
    for e in reader.episodes:
        digest = e.get("teleop/data_sha256") or hashlib.sha256(reader.episode_file(e["episode_index"]).read_bytes()).hexdigest()
        h.update(f"{e['episode_index']}|{','.join(e.get('tasks') or [])}|{e.get('length')}|{digest}\n".encode())
    return h.hexdigest()


@dataclass
class Episode:
    mood: int
    obs: NDArray[np.float32]  # (n, OBS_DIM)
    actions: NDArray[np.float32]  # (n, ACTION_DIM)


def load_episodes(root: str | Path) -> list[Episode]:
    """Every episode of a dataset as policy observations / actions.

    Raises:
        TrainError: not a dataset, no episodes, a missing column, or an episode whose task is not one of the seven moods.
    """
    try:
        reader = LeRobotReader(root)
    except DatasetError as exc:
        raise TrainError(str(exc)) from None
    if not reader.episodes:
        raise TrainError(f"{root}: the dataset has no episodes")
    out = []
    for e in reader.episodes:
        tasks = e.get("tasks") or []
        if len(tasks) != 1 or tasks[0] not in MOODS:
            raise TrainError(f"{root}: episode {e['episode_index']} has tasks {tasks}; expected exactly one of {', '.join(MOODS)}")
        arr = reader.episode_arrays(e["episode_index"])
        missing = [k for k in ("observation.state", "observation.target_pose", "action") if k not in arr]
        if missing:
            raise TrainError(f"{root}: episode {e['episode_index']} lacks column(s) {', '.join(missing)}")
        out.append(
            Episode(
                mood=MOODS.index(tasks[0]),
                obs=observation_vectors(arr["observation.state"], arr["observation.target_pose"]).astype(np.float32),
                actions=action_vectors(arr["action"]).astype(np.float32),
            )
        )
    return out


class WindowSet:
    """All windows of a list of episodes for one (history, horizon), gathered by index arrays (no copies per window)."""

    def __init__(self, episodes: Sequence[Episode], history: int, horizon: int, val_fraction: float = 0.1) -> None:
        self.history, self.horizon = history, horizon
        obs_parts, act_parts = [], []
        hist_idx: dict[str, list[NDArray[np.int64]]] = {"train": [], "val": []}
        act_idx: dict[str, list[NDArray[np.int64]]] = {"train": [], "val": []}
        moods: dict[str, list[NDArray[np.int64]]] = {"train": [], "val": []}
        offset = 0
        for ep in episodes:
            n = len(ep.obs)
            obs_parts.append(ep.obs)
            act_parts.append(ep.actions)
            i = np.arange(n)
            h = np.clip(i[:, None] + np.arange(-history + 1, 1)[None, :], 0, n - 1) + offset
            a = np.clip(i[:, None] + np.arange(horizon)[None, :], 0, n - 1) + offset
            cut = n - int(round(n * val_fraction)) if val_fraction > 0 else n
            train = i + horizon <= cut if cut < n else np.ones(n, dtype=bool)
            val = i >= cut
            for split, mask in (("train", train), ("val", val)):
                hist_idx[split].append(h[mask])
                act_idx[split].append(a[mask])
                moods[split].append(np.full(int(mask.sum()), ep.mood))
            offset += n
        self.obs = torch.from_numpy(np.concatenate(obs_parts))
        self.actions = torch.from_numpy(np.concatenate(act_parts))
        self._idx = {
            s: (
                torch.from_numpy(np.concatenate(hist_idx[s])),
                torch.from_numpy(np.concatenate(act_idx[s])),
                torch.from_numpy(np.concatenate(moods[s])),
            )
            for s in ("train", "val")
        }

    def size(self, split: str = "train") -> int:
        return int(self._idx[split][2].shape[0])

    def batch(self, index: torch.Tensor, split: str = "train") -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(mood (B,), obs (B, history, OBS_DIM), actions (B, horizon, ACTION_DIM)) of the windows ``index``."""
        h, a, m = self._idx[split]
        return m[index], self.obs[h[index]], self.actions[a[index]]
