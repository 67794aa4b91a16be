"""What one headset message means, in robot axes, after validation.

Both wire protocols (the authors' Unity app, and the project's v1 schema)
parse into :class:`OperatorSample`. Positions and rotations are already
converted from Unity to robot axes (REP-103, by
:mod:`kinematics.rotations`), expressed in the headset's tracking space
(its floor origin), not yet retargeted.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

#: The seven Quest Pro blend-shapes the retargeting uses (paper, "Facial-Expression Mapping").
BLEND_SHAPES = ("EyesClosedL", "EyesClosedR", "DimplerL", "DimplerR", "ChinRaiserB", "BrowLowererL", "BrowLowererR")

#: Emotion labels; the one-hot order of the authors' recordings.
MOODS = ("calm", "angry", "sad", "happy", "curious", "fear", "bored")


@dataclass(frozen=True)
class TrackedPose:
    """A tracked pose in robot axes (headset tracking space).

    Attributes:
        position: (3,) [m].
        orientation: (4,) unit quaternion (x, y, z, w).
        tracked: False when the headset reports lost tracking; then the pose is the last known.
    """

    position: FloatArray
    orientation: FloatArray
    tracked: bool = True


@dataclass(frozen=True)
class ControllerInput:
    """One hand controller."""

    pose: TrackedPose
    trigger: float = 0.0  # [0, 1] index trigger (v1; the legacy app sends none)
    grip: float = 0.0  # [0, 1] grip (the clutch)


@dataclass(frozen=True)
class OperatorSample:
    """One validated headset message.

    Attributes:
        receive_ns: ``time.monotonic_ns()`` when the server received it.
        protocol: which wire protocol it came in.
        seq: the sender's sequence number (v1), else a server-side counter.
        sent_ns: sender's realtime-clock send time [ns] (v1), else None.
        head: operator head pose (only its orientation drives the robot).
        left, right: hand controllers (None if the message had none).
        face: the seven blend-shapes by name (:data:`BLEND_SHAPES`), raw, not clamped.
        gaze: eye-gaze orientation (4,) quaternion in robot axes, or None.
        mood: emotion label (one of :data:`MOODS`) or None.
        target_object: pose of the tracked target object (the mouse) if sent.
        recentre: True when the operator asks to take the current head pose as neutral (v1 button).
    """

    receive_ns: int
    protocol: Literal["legacy", "v1"]
    seq: int
    sent_ns: int | None
    head: TrackedPose
    left: ControllerInput | None
    right: ControllerInput | None
    face: dict[str, float]
    gaze: FloatArray | None = None
    mood: str | None = None
    target_object: TrackedPose | None = None
    recentre: bool = False
