"""Eye display: the pure mapping from :class:`EyeParams` to geom placements.

Each eye on the face screen is three visual-only geoms in the face-screen
frame (``description.frames.face_screen``: x the outward normal, y to the
robot's left, z up):

- the eye: a flattened ellipsoid (an elliptical disc seen from the front),
  ``half_width`` wide and ``half_height * scale`` high;
- an upper and a lower lid: thin boxes in the screen's colour, just in front
  of the eye, that hide the part of the disc above the upper edge and below
  the lower edge. ``upper_lid = -1`` brings the upper edge down to the
  centre, ``lower_lid = 1`` brings the lower edge up to it: both at once is
  a closed eye.

The three rotate together by ``rotation`` about the face normal
(counter-clockwise as a viewer in front of the robot sees it) and move
together by ``gaze_x`` (towards the robot's left, the viewer's right) and
``gaze_y`` (up). MuJoCo renders from ``model.geom_pos/size/quat``, so
changing them at run time is safe for visual-only geoms.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from kinematics.targets import EyeParams
from sim_backend.errors import SimConfigError

FloatArray = NDArray[np.float64]

SIDES = ("left", "right")  # +y and -y of the face frame


@dataclass(frozen=True)
class EyeLayout:
    """Where the eyes sit on the face screen and how far they travel [m]."""

    spacing: float = 0.09  # between the eye centres; the head is 0.2 m wide
    center_z: float = 0.0  # of the eye centres above the face-screen origin
    half_width: float = 0.022  # of an open eye
    half_height: float = 0.028  # of an open eye at scale 1: a slightly tall oval, like the paper's eyes
    gaze_travel_y: float = 0.016  # sideways shift at gaze_x = +-1; keeps both eyes on the screen
    gaze_travel_z: float = 0.012  # vertical shift at gaze_y = +-1
    screen_half_y: float = 0.095  # of the dark display; the head front is 0.2 x 0.16 m
    screen_half_z: float = 0.058
    screen_offset: float = 0.0005  # in front of the face-screen origin (the head box ends 1 mm behind it)
    eye_offset: float = 0.0015  # eye disc centre in front of the screen
    lid_offset: float = 0.003  # lids in front of the eye disc, so they occlude it
    thickness: float = 0.0004  # half-thickness of the eye disc and lids
    lid_margin: float = 0.004  # lids overhang the disc by this much, so no sliver of it shows at the edges

    def __post_init__(self) -> None:
        for name, value in vars(self).items():
            if not (isinstance(value, (int, float)) and math.isfinite(value)):
                raise SimConfigError(f"eyes.{name}", f"must be a finite number, got {value!r}")
        for name in ("spacing", "half_width", "half_height", "screen_half_y", "screen_half_z", "thickness", "lid_margin"):
            if getattr(self, name) <= 0:
                raise SimConfigError(f"eyes.{name}", "must be > 0")
        ordered = (
            self.screen_offset + self.thickness < self.eye_offset - self.thickness
            and self.eye_offset + self.thickness < self.lid_offset - self.thickness
        )
        if not ordered:
            raise SimConfigError("eyes.lid_offset", "need screen < eye < lids along the face normal, without overlap")


@dataclass(frozen=True)
class GeomPlacement:
    """One geom in its body frame, in MuJoCo's conventions.

    Attributes:
        pos: (3,) [m].
        quat: (4,) ``(w, x, y, z)`` (MuJoCo order, not the runtime's xyzw).
        size: (3,) MuJoCo size (semi-axes of an ellipsoid, half-sizes of a box).
    """

    pos: FloatArray
    quat: FloatArray
    size: FloatArray


@dataclass(frozen=True)
class EyeGeoms:
    """The three geoms of one eye."""

    eye: GeomPlacement  # ellipsoid
    upper_lid: GeomPlacement  # box
    lower_lid: GeomPlacement  # box


def screen_placement(layout: EyeLayout) -> GeomPlacement:
    """The dark display box on the face."""
    return GeomPlacement(
        pos=np.array([layout.screen_offset, 0.0, 0.0]),
        quat=np.array([1.0, 0.0, 0.0, 0.0]),
        size=np.array([layout.thickness, layout.screen_half_y, layout.screen_half_z]),
    )


def eye_geoms(params: EyeParams, side: str, layout: EyeLayout = EyeLayout()) -> EyeGeoms:
    """Geom placements that draw ``params`` for one eye.

    Args:
        params: the eye's shape, scale, rotation and gaze (validated by ``EyeParams``).
        side: ``"left"`` (+y of the face frame) or ``"right"``.
        layout: where the eyes sit.

    Returns:
        The eye disc and both lids in the face-screen frame.

    Raises:
        SimConfigError: unknown side.
    """
    if side not in SIDES:
        raise SimConfigError("side", f"expected one of {SIDES}, got {side!r}")
    sign = 1.0 if side == "left" else -1.0
    cy = sign * 0.5 * layout.spacing + params.gaze_x * layout.gaze_travel_y
    cz = layout.center_z + params.gaze_y * layout.gaze_travel_z
    h = layout.half_height * params.scale
    w = layout.half_width
    m = layout.lid_margin
    c, s = math.cos(params.rotation), math.sin(params.rotation)
    quat = np.array([math.cos(0.5 * params.rotation), math.sin(0.5 * params.rotation), 0.0, 0.0])  # about +x

    def at(local_z: float, depth: float) -> FloatArray:
        # (0, 0, local_z) in the eye's rotated frame -> face frame
        return np.array([depth, cy - s * local_z, cz + c * local_z])

    upper_edge = h * (1.0 + params.upper_lid)  # h (open) .. 0 (centre)
    lower_edge = -h * (1.0 - params.lower_lid)  # -h (open) .. 0 (centre)
    upper_half = 0.5 * (h + m - upper_edge)
    lower_half = 0.5 * (lower_edge + h + m)
    lid_half_y = w + m
    t = layout.thickness
    return EyeGeoms(
        eye=GeomPlacement(at(0.0, layout.eye_offset), quat, np.array([t, w, h])),
        upper_lid=GeomPlacement(at(upper_edge + upper_half, layout.lid_offset), quat.copy(), np.array([t, lid_half_y, upper_half])),
        lower_lid=GeomPlacement(at(lower_edge - lower_half, layout.lid_offset), quat.copy(), np.array([t, lid_half_y, lower_half])),
    )
