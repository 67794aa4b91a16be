"""A joint driver's per-message CDR without the serializer: the joint state it publishes, the commands it decodes.

Both sit on the command -> acknowledging state path of every tick (docs/drivers.md, "Joint states"), where
the rosbags serializer cost ~25 us per JointState and ~15 us per group command of interpreter time (x5
commands a tick). The bytes are exactly the serializer's:

- :class:`JointStateEncoder`: for a fixed list of joint names (and ``frame_id``), every byte of a
  ``sensor_msgs/JointState`` but the stamp and the position and velocity values is the same; it takes
  that template from :func:`drivers.protocol.encode_joint_state` itself (checked against it at
  construction with a second probe) and fills in the three holes.
- :class:`JointStateDecoder` (the runtime's side): a JointState whose bytes are those of a template it
  learned from an earlier message of the same size (decoded by :func:`drivers.protocol.decode_joint_state`
  and re-encoded to the same bytes) is read straight from its stamp and values; anything else is decoded
  by the serializer.
- :class:`CommandDecoder`: a group command whose bytes are those of
  :func:`drivers.protocol.encode_command` for the group's size (positions, or positions then velocities:
  what the runtime's :mod:`drivers.wire_commands` sends) is read straight from its values; anything else
  (another publisher's layout, labels, padding, garbage) goes to :func:`drivers.protocol.decode_command`,
  which decides. Same results and errors either way (tests/test_drivers_wire_states.py).
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from math import isfinite

import numpy as np
from numpy.typing import NDArray

from drivers.protocol import JointStateMsg, ProtocolError, decode_command, decode_joint_state, encode_command, encode_joint_state

FloatArray = NDArray[np.float64]
_LE_F64 = np.dtype("<f8")
_STAMP = struct.Struct("<iI")  # builtin_interfaces/Time: int32 sec, uint32 nanosec, right after the 4-byte CDR header
_INT32_MAX = 2**31 - 1


class JointStateEncoder:
    """``encode_joint_state(stamp, names, position, velocity, frame_id)`` for fixed ``names`` and ``frame_id``."""

    def __init__(self, names: Sequence[str], frame_id: str = "") -> None:
        """Raises:
        RuntimeError: the serializer's bytes are not a template with the stamp and values as holes.
        """
        self.names = tuple(names)
        self.frame_id = frame_id
        n = len(self.names)
        self._n = n
        stamp = 1_234_567_890_987_654_321
        pos: FloatArray = np.arange(1.0, n + 1.0, dtype=np.float64)
        vel: FloatArray = np.arange(-1.0, -n - 1.0, -1.0, dtype=np.float64)  # distinct, non-zero: a misplaced one shows
        ref = encode_joint_state(stamp, self.names, pos, vel, frame_id)
        pos_b, vel_b = pos.astype(_LE_F64).tobytes(), vel.astype(_LE_F64).tobytes()
        p_at = ref.find(pos_b, 12)
        v_at = ref.find(vel_b, p_at + len(pos_b))
        if ref[4:12] != _STAMP.pack(*divmod(stamp, 1_000_000_000)) or p_at < 0 or v_at < 0:
            raise RuntimeError("the CDR of a JointState does not hold the stamp and values where expected; cannot use a template")
        self._head, self._mid, self._tail = ref[:4], ref[12:p_at], ref[p_at + len(pos_b) : v_at]
        self._end = ref[v_at + len(vel_b) :]
        # a second probe: the template is not a coincidence
        stamp2, pos2, vel2 = (
            987_654_321_123_456_789,
            np.asarray(pos * 0.5 - 3.0, dtype=np.float64),
            np.asarray(vel * 0.25 + 7.0, dtype=np.float64),
        )
        if self.encode(stamp2, pos2, vel2) != encode_joint_state(stamp2, self.names, pos2, vel2, frame_id):
            raise RuntimeError("the JointState template does not reproduce the serializer's bytes")

    def encode(self, stamp_ns: int, position: FloatArray, velocity: FloatArray) -> bytes:
        """The message (the serializer's bytes; a stamp outside int32 seconds goes through the serializer).

        Raises:
            ValueError: not one position and one velocity per name.
        """
        p = np.asarray(position, dtype=_LE_F64)
        v = np.asarray(velocity, dtype=_LE_F64)
        if p.shape != (self._n,) or v.shape != (self._n,):
            raise ValueError(f"expected {self._n} positions and velocities, got shapes {p.shape} and {v.shape}")
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        if not 0 <= sec <= _INT32_MAX:
            return encode_joint_state(stamp_ns, self.names, p, v, self.frame_id)
        return b"".join((self._head, _STAMP.pack(sec, nsec), self._mid, p.tobytes(), self._tail, v.tobytes(), self._end))

    def read(self, raw: bytes) -> JointStateMsg | None:
        """The message, if ``raw`` is this template's bytes with some stamp and values in its holes (else None)."""
        p_at = 12 + len(self._mid)
        v_at = p_at + 8 * self._n + len(self._tail)
        if not (
            len(raw) == v_at + 8 * self._n + len(self._end)
            and raw.startswith(self._head)
            and raw[12:p_at] == self._mid
            and raw[p_at + 8 * self._n : v_at] == self._tail
            and raw.endswith(self._end)
        ):
            return None
        sec, nsec = _STAMP.unpack_from(raw, 4)
        pos = np.frombuffer(raw, dtype=_LE_F64, count=self._n, offset=p_at).astype(np.float64)
        vel = np.frombuffer(raw, dtype=_LE_F64, count=self._n, offset=v_at).astype(np.float64)
        return JointStateMsg(sec * 1_000_000_000 + nsec, self.names, pos, vel)


class JointStateDecoder:
    """``decode_joint_state(raw)``, reading messages that match a template learned from earlier ones straight."""

    MAX_TEMPLATES = 8  # message sizes with a template (a driver each, typically); a publisher varying its size gets no more

    def __init__(self) -> None:
        self._templates: dict[int, JointStateEncoder] = {}

    def decode(self, raw: bytes) -> JointStateMsg:
        """As :func:`drivers.protocol.decode_joint_state`.

        Raises:
            ProtocolError: as :func:`drivers.protocol.decode_joint_state`.
        """
        template = self._templates.get(len(raw))
        if template is not None:
            msg = template.read(raw)
            if msg is not None:
                return msg
        msg = decode_joint_state(raw)
        if template is None and msg.names and len(self._templates) < self.MAX_TEMPLATES:
            try:
                learned = JointStateEncoder(msg.names)
                if learned.encode(msg.stamp_ns, msg.position, msg.velocity) == raw:  # the publisher's bytes are canonical
                    self._templates[len(raw)] = learned
            except (RuntimeError, ValueError, struct.error):  # no template for this one: the serializer goes on decoding it
                pass
        return msg


class CommandDecoder:
    """``decode_command(raw, n, group)``, reading the canonical layouts straight from their values."""

    def __init__(self, group: str, n: int) -> None:
        """Raises:
        RuntimeError: the serializer's bytes do not end with the values (then this shortcut would be wrong).
        """
        if n < 1:
            raise ValueError(f"group {group!r} must have at least one joint, got {n}")
        self.group, self.n = group, n
        self._layouts: dict[int, tuple[bytes, bool]] = {}  # message length -> (every byte before the values, with velocities)
        for with_velocity in (False, True):
            probe: FloatArray = np.arange(1.0, (2 * n if with_velocity else n) + 1.0, dtype=np.float64)
            ref = encode_command(group, probe[:n], probe[n:] if with_velocity else None)
            data = probe.astype(_LE_F64).tobytes()
            if not ref.endswith(data):
                raise RuntimeError(f"the CDR of group {group!r}'s command does not end with its values; cannot decode by prefix")
            if len(ref) in self._layouts:  # cannot happen (the velocity layout has one more dim); a check, not a guess
                raise RuntimeError(f"group {group!r}: both command layouts are {len(ref)} bytes long")
            self._layouts[len(ref)] = (ref[: len(ref) - len(data)], with_velocity)
        self._values = {k: struct.Struct(f"<{2 * n if v else n}d") for k, (_, v) in self._layouts.items()}  # length -> the values

    def decode(self, raw: bytes) -> tuple[FloatArray, FloatArray | None]:
        """(positions, velocities or None), as :func:`drivers.protocol.decode_command`.

        Raises:
            ProtocolError: as :func:`drivers.protocol.decode_command` (malformed, a size the layout does not say, non-finite).
        """
        layout = self._layouts.get(len(raw))
        if layout is None or not raw.startswith(layout[0]):
            return decode_command(raw, self.n, self.group)
        data = np.frombuffer(raw, dtype=_LE_F64, offset=len(layout[0])).astype(np.float64)  # a copy: writable, native order
        if not np.isfinite(data).all():
            raise ProtocolError(f"{self.group}: non-finite values")
        n = self.n
        return (data[:n], data[n:]) if layout[1] else (data, None)

    def decode_values(self, raw: bytes) -> tuple[list[float], list[float] | None]:
        """:meth:`decode` as Python floats (the same doubles): a driver's per-group checks on a handful of joints
        cost less in plain Python than in numpy calls.

        Raises:
            ProtocolError: as :meth:`decode`.
        """
        layout = self._layouts.get(len(raw))
        if layout is None or not raw.startswith(layout[0]):
            q, v = decode_command(raw, self.n, self.group)
            return q.tolist(), None if v is None else v.tolist()
        data = self._values[len(raw)].unpack_from(raw, len(layout[0]))
        if not all(map(isfinite, data)):
            raise ProtocolError(f"{self.group}: non-finite values")
        n = self.n
        return (list(data[:n]), list(data[n:])) if layout[1] else (list(data), None)


__all__ = ["CommandDecoder", "JointStateDecoder", "JointStateEncoder"]
