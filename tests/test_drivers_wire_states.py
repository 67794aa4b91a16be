"""drivers/wire_states.py: the driver's JointState template and command prefix decoder give the serializer's results."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.protocol import ProtocolError, decode_command, decode_joint_state, encode_command, encode_float64_array, encode_joint_state
from drivers.wire_states import CommandDecoder, JointStateEncoder
from kinematics.description import RobotDescription


def test_joint_state_encoder_gives_the_serializers_bytes(description: RobotDescription) -> None:
    rng = np.random.default_rng(3)
    names = description.joint_names
    encoder = JointStateEncoder(names)
    for stamp in (0, 1, 1_766_000_000_123_456_789, (2**31 - 1) * 1_000_000_000 + 999_999_999, -5):
        q, v = rng.normal(size=len(names)), rng.normal(size=len(names))
        assert encoder.encode(stamp, q, v) == encode_joint_state(stamp, names, q, v)
    msg = decode_joint_state(encoder.encode(42, np.full(len(names), 0.5), np.full(len(names), -0.25)))
    assert msg.stamp_ns == 42 and msg.names == names and msg.position.tolist() == [0.5] * len(names)
    for odd_names, frame in ((("a",), "base"), (("joint_with_a_long_name", "b", "cc"), "")):  # other paddings
        e = JointStateEncoder(odd_names, frame)
        q = np.arange(len(odd_names), dtype=np.float64)
        assert e.encode(7, q, -q) == encode_joint_state(7, odd_names, q, -q, frame)
    for fails in (encode_joint_state, lambda *a: encoder.encode(*a[:1], *a[2:])):  # past int32 seconds: the serializer's error
        with pytest.raises(Exception, match="format requires"):
            fails(2**31 * 1_000_000_000, names, np.zeros(len(names)), np.zeros(len(names)))
    with pytest.raises(ValueError, match="expected"):
        encoder.encode(1, np.zeros(3), np.zeros(3))


def test_command_decoder_matches_decode_command_on_good_and_bad_messages() -> None:
    n = 3
    decoder = CommandDecoder("neck", n)
    q, v = np.array([0.1, -0.2, 0.3]), np.array([1.0, 2.0, -3.0])
    cases = [
        encode_command("neck", q),  # positions (the prefix path)
        encode_command("neck", q, v),  # positions then velocities (the prefix path)
        encode_command("other_label", q, v),  # another group's labels: the serializer decides (same values)
        encode_float64_array(q),  # no layout: a plain ros2_control publisher
    ]
    for raw in cases:
        got, want = decoder.decode(raw), decode_command(raw, n, "neck")
        assert np.array_equal(got[0], want[0]) and ((got[1] is None and want[1] is None) or np.array_equal(got[1], want[1]))  # type: ignore[arg-type]
    bad = [
        encode_command("neck", np.array([0.1, np.nan, 0.3])),  # non-finite, on the prefix path
        encode_command("neck", q, np.array([np.inf, 0.0, 0.0])),
        encode_command("neck", q[:2]),  # wrong size
        encode_float64_array(np.concatenate([q, v])),  # six values without the interface layout
        b"nonsense",
        encode_command("neck", q)[:-3],  # truncated
    ]
    for raw in bad:
        with pytest.raises(ProtocolError):
            decode_command(raw, n, "neck")
        with pytest.raises(ProtocolError):
            decoder.decode(raw)
    with pytest.raises(ValueError):
        CommandDecoder("neck", 0)
