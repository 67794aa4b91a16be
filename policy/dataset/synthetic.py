"""Synthetic rows that fit the features (tests, the crash drill, examples): smooth, finite, valid quaternions."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from kinematics.rotations import axis_angle_to_quaternion
from policy.dataset.features import TASK_SLICES, row_keys


def synthetic_row(features: dict[str, dict[str, Any]], k: int, fps: int = 10) -> dict[str, Any]:
    """Row ``k`` of a synthetic episode (head yawing slowly, hands circling, eyes blinking)."""
    t = k / fps
    row: dict[str, Any] = {}
    for key in row_keys(features):
        spec = features[key]
        n = spec["shape"][0]
        if spec["dtype"] == "bool":
            row[key] = np.ones(n, dtype=bool) if n > 1 else True
        elif spec["dtype"] == "int64":
            row[key] = k
        else:
            row[key] = np.sin(t + np.arange(n)) * 0.1 if n > 1 else 0.01 * k
    task = np.zeros(32)
    task[TASK_SLICES["head"]] = axis_angle_to_quaternion([0, 0, 1], 0.3 * math.sin(t))
    task[4:7] = [0.5 + 0.05 * math.cos(t), 0.25, 1.0]
    task[7:11] = [0, 0, 0, 1]
    task[11:14] = [0.5, -0.25 + 0.05 * math.sin(t), 1.0]
    task[14:18] = [0, 0, 0, 1]
    task[18:20] = [0.2 * math.sin(t), -0.2 * math.sin(t)]
    eye = [-0.1, 0.1, 0.0, 0.9 if int(t * 2) % 5 else 0.2, 0.1 * math.sin(t), 0.0]
    task[20:26] = eye
    task[26:32] = eye
    for key in ("observation.state", "action"):
        if key in row:
            row[key] = task.copy()
    for key in ("operator.head", "operator.target_object", "observation.target_pose"):
        if key in row:
            row[key] = np.array([0.0, 0.0, 1.6, 0.0, 0.0, 0.0, 1.0])
    if "operator.gaze" in row:
        row["operator.gaze"] = np.array([0.0, 0.0, 0.0, 1.0])
    for key in ("operator.left_controller", "operator.right_controller"):
        if key in row:
            row[key] = np.array([0.3, 0.2, 1.2, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0])
    if "operator.mood_index" in row:
        row["operator.mood_index"] = 3
    return row
