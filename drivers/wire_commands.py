"""The runtime's per-tick command messages, encoded without building a ROS message each time.

A group's command is a ``std_msgs/msg/Float64MultiArray`` (docs/drivers.md,
:func:`drivers.protocol.encode_command`). For a given group and size, every
byte of its CDR before the ``data`` values is the same (encapsulation
header, ``layout.dim`` labels, sizes and strides, ``data_offset``, the
sequence length and the padding that aligns the doubles to 8): the
:class:`CommandEncoder` takes that prefix once from ``encode_command``
itself (the rosbags serializer) and then writes ``prefix + values`` (little
endian doubles). The bytes are those of ``encode_command`` for the same
values (checked at construction and in tests/test_drivers_protocol.py);
encoding a tick's five commands costs a few microseconds instead of the
serializer's ~0.1 ms, time the publisher thread held the interpreter lock
that the control loop needs.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from numpy.typing import NDArray

from drivers.protocol import EYE_PARAM_COUNT, encode_command, encode_eye_params
from kinematics.description import RobotDescription

FloatArray = NDArray[np.float64]
_LE_F64 = np.dtype("<f8")


class GroupCommandEncoder:
    """One group's command message from its positions (and velocity feed-forward)."""

    def __init__(self, group: str, n: int, with_velocity: bool) -> None:
        """Raises:
        RuntimeError: the serializer's bytes do not end with the values (then this shortcut would be wrong).
        """
        if n < 1:
            raise ValueError(f"group {group!r} must have at least one joint, got {n}")
        probe = np.arange(1.0, (2 * n if with_velocity else n) + 1.0, dtype=np.float64)  # distinct values: a misplaced one shows
        reference = encode_command(group, probe[:n], probe[n:] if with_velocity else None)
        data = probe.astype(_LE_F64).tobytes()
        if not reference.endswith(data):
            raise RuntimeError(f"the CDR of group {group!r}'s command does not end with its values; cannot precompute its prefix")
        self.group = group
        self.size = probe.size  # values in ``data``
        self.with_velocity = with_velocity
        self._prefix = reference[: len(reference) - len(data)]

    def encode(self, values: FloatArray) -> bytes:
        """The message of ``values`` (``size`` of them: positions, then velocities when ``with_velocity``).

        Raises:
            ValueError: not ``size`` values.
        """
        data = np.asarray(values, dtype=_LE_F64)
        if data.shape != (self.size,):
            raise ValueError(f"group {self.group!r}: expected {self.size} values, got shape {data.shape}")
        return self._prefix + data.tobytes()


class CommandEncoder:
    """Every group's command of one tick, in the description's group order."""

    def __init__(self, description: RobotDescription, feedforward: Mapping[str, bool]) -> None:
        """Args:
        description: the robot (its groups and their joints).
        feedforward: group -> send velocities after the positions (missing: False).
        """
        n = description.n_joints
        self._parts: list[tuple[str, GroupCommandEncoder, NDArray[np.intp]]] = []
        for group in description.groups:
            idx = description.group_indices(group)
            ff = bool(feedforward.get(group, False))
            take = np.concatenate([idx, idx + n]) if ff else idx  # indices into [positions, velocities]
            self._parts.append((group, GroupCommandEncoder(group, idx.size, ff), take))
        self._n = n

    def encode(self, position: FloatArray, velocity: FloatArray) -> list[tuple[str, bytes]]:
        """(group, message) for every group, from the canonical-order command.

        Raises:
            ValueError: position or velocity not of the description's joint count.
        """
        both = np.concatenate([position, velocity])
        if both.shape != (2 * self._n,):
            raise ValueError(f"expected {self._n} positions and {self._n} velocities, got {np.shape(position)} and {np.shape(velocity)}")
        return [(group, enc.encode(both.take(take))) for group, enc, take in self._parts]


class EyeParamsEncoder:
    """The eye-display message (:func:`drivers.protocol.encode_eye_params`) from its twelve values, by the same prefix."""

    def __init__(self) -> None:
        """Raises:
        RuntimeError: the serializer's bytes do not end with the values.
        """
        probe = np.arange(1.0, 2 * EYE_PARAM_COUNT + 1.0, dtype=np.float64)
        reference = encode_eye_params(probe[:EYE_PARAM_COUNT], probe[EYE_PARAM_COUNT:])
        data = probe.astype(_LE_F64).tobytes()
        if not reference.endswith(data):
            raise RuntimeError("the CDR of the eye-display message does not end with its values; cannot precompute its prefix")
        self._prefix = reference[: len(reference) - len(data)]

    def encode(self, left: FloatArray, right: FloatArray) -> bytes:
        """The message of ``left`` then ``right`` (six values each).

        Raises:
            ValueError: not six values each.
        """
        data = np.concatenate([np.asarray(left, dtype=_LE_F64), np.asarray(right, dtype=_LE_F64)])
        if data.shape != (2 * EYE_PARAM_COUNT,):
            raise ValueError(f"expected {EYE_PARAM_COUNT} values per eye, got {np.shape(left)} and {np.shape(right)}")
        return self._prefix + data.tobytes()
