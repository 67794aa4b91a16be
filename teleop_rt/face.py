"""Face -> eyes and ears: the paper's mapping of seven Quest Pro blend-shapes and gaze.

Per side s (left/right eye and ear), with C = EyesClosed_s, D = Dimpler_s,
H_b = BrowLowerer_s and H_c = ChinRaiserB::

    lower_lid (vertexLow_y) = min(D, lower_lid_max)
    upper_lid (vertexUp_y)  = max(-(H_c + H_b) / 2, upper_lid_min)
    rotation  (r_Eye)       = (H_c + H_b) * pi / 6        (mirrored on the right eye)
    ear       (r_Ear)       = pi / 2 * (-H_c + H_b)       (mirrored on the right ear)
    scale     (s_Eye)       = 1 - 0.9 * C
    (gaze_x, gaze_y)        = clamp(-(theta_x, theta_y) / theta_max, -1, 1)

theta_x and theta_y are the paper's gaze angles in the headset's convention
(theta_x: yaw, positive looking right; theta_y: pitch, positive looking
down), so the robot's eyes move toward the side the operator looks at.
Blend-shapes outside [0, 1] are clamped and counted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from kinematics.rotations import quaternion_to_matrix
from kinematics.targets import EyeParams


@dataclass(frozen=True)
class FaceMappingConfig:
    """Bounds of the face mapping."""

    lower_lid_max: float = 0.6  # vertexLow_y bound: a full smile closes 60 % from below, the eye stays readable
    upper_lid_min: float = -0.6  # vertexUp_y bound: the brow closes at most 60 % from above
    gaze_max: float = math.radians(30.0)  # theta_max: human eyes rarely rotate further while the head is free


@dataclass(frozen=True)
class FaceTargets:
    """Eyes and ears for one sample."""

    left_eye: EyeParams
    right_eye: EyeParams
    ears: tuple[float, float]  # (left, right) [rad]
    clamped: int  # blend-shape values that were outside [0, 1]


def gaze_angles(gaze: NDArray[np.float64], head: NDArray[np.float64]) -> tuple[float, float]:
    """(theta_x, theta_y) [rad] of a gaze orientation relative to the head, both in robot axes.

    theta_x is the yaw (positive: looking to the operator's right), theta_y
    the pitch (positive: looking down), as the headset reports them.
    """
    R_rel = quaternion_to_matrix(head).T @ quaternion_to_matrix(gaze)
    d = R_rel[:, 0]  # gaze direction in the head frame (x forward, y left, z up)
    yaw_left = math.atan2(d[1], d[0])
    pitch_down = math.atan2(-d[2], math.hypot(d[0], d[1]))
    return -yaw_left, pitch_down


def map_face(face: dict[str, float], gaze: tuple[float, float] | None, config: FaceMappingConfig | None = None) -> FaceTargets:
    """Eyes and ears from the seven blend-shapes and gaze angles.

    Args:
        face: blend-shape values by name (missing names count as 0).
        gaze: (theta_x, theta_y) [rad] or None (eyes centred).
        config: bounds of the mapping.
    """
    cfg = config or FaceMappingConfig()
    clamped = 0

    def value(name: str) -> float:
        nonlocal clamped
        raw = float(face.get(name, 0.0))
        if not math.isfinite(raw):
            clamped += 1
            return 0.0
        if raw < 0.0 or raw > 1.0:
            clamped += 1
        return min(1.0, max(0.0, raw))

    chin = value("ChinRaiserB")
    if gaze is None:
        gx = gy = 0.0
    else:
        gx = min(1.0, max(-1.0, -gaze[0] / cfg.gaze_max))
        gy = min(1.0, max(-1.0, -gaze[1] / cfg.gaze_max))
    eyes = []
    ears = []
    for side, mirror in (("L", 1.0), ("R", -1.0)):
        closed, dimple, brow = value(f"EyesClosed{side}"), value(f"Dimpler{side}"), value(f"BrowLowerer{side}")
        eyes.append(
            EyeParams(
                upper_lid=max(-(chin + brow) / 2.0, cfg.upper_lid_min),
                lower_lid=min(dimple, cfg.lower_lid_max),
                rotation=mirror * (chin + brow) * math.pi / 6.0,
                scale=max(0.1, 1.0 - 0.9 * closed),  # EyeParams floor, without rounding below it
                gaze_x=gx,
                gaze_y=gy,
            )
        )
        ears.append(mirror * math.pi / 2.0 * (-chin + brow))
    return FaceTargets(left_eye=eyes[0], right_eye=eyes[1], ears=(ears[0], ears[1]), clamped=clamped)
