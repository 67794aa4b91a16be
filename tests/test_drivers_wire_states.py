"""drivers/wire_states.py: the driver's JointState template and command prefix decoder give the serializer's results."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.protocol import ProtocolError, decode_command, decode_joint_state, encode_command, encode_float64_array, encode_joint_state
from drivers.wire_states import CommandDecoder, JointStateDecoder, JointStateEncoder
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
        values = decoder.decode_values(raw)  # the same doubles as Python floats
        assert values[0] == want[0].tolist() and values[1] == (None if want[1] is None else want[1].tolist())
        assert all(type(x) is float for x in values[0] + (values[1] or []))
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
        with pytest.raises(ProtocolError):
            decoder.decode_values(raw)
    with pytest.raises(ValueError):
        CommandDecoder("neck", 0)


def test_joint_state_decoder_matches_decode_joint_state(description: RobotDescription) -> None:
    rng = np.random.default_rng(5)
    names = description.joint_names
    decoder = JointStateDecoder()

    def same(raw: bytes) -> None:
        got, want = decoder.decode(raw), decode_joint_state(raw)
        assert (got.stamp_ns, got.names) == (want.stamp_ns, want.names)
        assert np.array_equal(got.position, want.position, equal_nan=True) and np.array_equal(got.velocity, want.velocity, equal_nan=True)

    for stamp in (1_766_000_000_123_456_789, 5, 1_766_000_000_999_999_999):  # the first learns the template, the rest use it
        same(encode_joint_state(stamp, names, rng.normal(size=len(names)), rng.normal(size=len(names))))
    same(
        encode_joint_state(3, names, np.full(len(names), np.nan), np.zeros(len(names)))
    )  # non-finite: decoded as is (the assembler refuses it)
    swapped = (names[1], names[0], *names[2:])  # the same size, other bytes where the names are
    same(encode_joint_state(7, swapped, np.arange(len(names), dtype=np.float64), np.zeros(len(names))))
    same(encode_joint_state(7, names, np.ones(len(names)), np.ones(len(names)), frame_id="base"))
    same(encode_joint_state(8, names[:3], np.ones(3), np.ones(3)))
    good = encode_joint_state(9, names, np.ones(len(names)), np.ones(len(names)))
    for bad in (good[:-8], good[:40], b"nonsense", good[:-1] + b"\x01"):
        with pytest.raises(ProtocolError):
            decode_joint_state(bad)
        with pytest.raises(ProtocolError):
            decoder.decode(bad)
    for k in range(1, 3 * JointStateDecoder.MAX_TEMPLATES):  # publishers of many sizes: decoded right, templates bounded
        same(encode_joint_state(k, tuple(f"j{i}" for i in range(k)), np.ones(k), np.zeros(k)))
    assert len(decoder._templates) <= JointStateDecoder.MAX_TEMPLATES
