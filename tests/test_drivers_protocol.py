"""The driver wire protocol: keys, CDR round trips against the rosbags library, the attachment."""

from __future__ import annotations

import numpy as np
import pytest

from drivers import protocol as p
from kinematics.description import RobotDescription


def test_keys_follow_the_ros2dds_bridge_naming() -> None:
    k = p.Keys("robot")
    assert k.joint_states == "robot/joint_states"
    assert k.commands("left_arm") == "robot/left_arm_controller/commands"
    assert k.image("head") == "robot/head/image_raw/compressed"
    assert k.camera_info("head") == "robot/head/camera_info"
    assert k.eye_display == "robot/eye_display/commands"
    assert k.liveliness("sim") == "robot/drivers/sim"
    assert k.camera_of_image_key("robot/head/image_raw/compressed") == "head"
    assert k.driver_of_liveliness_key("robot/drivers/sim") == "sim"
    assert p.Keys("lab/robot1").joint_states == "lab/robot1/joint_states"
    for bad in ("", "/robot", "robot/", "ro*bot", "@robot"):
        with pytest.raises(ValueError):
            p.Keys(bad)


def test_joint_state_round_trips_and_is_the_library_encoding(description: RobotDescription) -> None:
    n = description.n_joints
    q, v = np.linspace(-1, 1, n), np.linspace(0, 0.5, n)
    raw = p.encode_joint_state(1_700_000_000_123_456_789, description.joint_names, q, v)
    msg = p.decode_joint_state(raw)
    assert msg.names == description.joint_names and msg.stamp_ns == 1_700_000_000_123_456_789
    np.testing.assert_array_equal(msg.position, q)
    np.testing.assert_array_equal(msg.velocity, v)
    lib = p.typestore().deserialize_cdr(raw, p.JOINT_STATE)  # the library reads what we wrote
    assert list(lib.name) == list(description.joint_names) and lib.header.stamp.nanosec == 123_456_789


def test_commands_positions_or_positions_plus_velocities() -> None:
    q, v = np.array([0.1, 0.2, 0.3]), np.array([1.0, 2.0, 3.0])
    np.testing.assert_array_equal(p.decode_float64_array(p.encode_command("neck", q)), q)
    np.testing.assert_array_equal(p.decode_float64_array(p.encode_command("neck", q, v)), np.concatenate([q, v]))
    lib = p.typestore().deserialize_cdr(p.encode_command("neck", q), p.FLOAT64_MULTI_ARRAY)
    assert lib.layout.dim[0].label == "neck" and lib.layout.dim[0].size == 3


def test_eye_params_message() -> None:
    left, right = np.array([-0.5, 0.2, 0.1, 0.8, 0.3, -0.3]), np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0])
    got = p.decode_eye_params(p.encode_eye_params(left, right))
    np.testing.assert_array_equal(got[0], left)
    np.testing.assert_array_equal(got[1], right)
    with pytest.raises(p.ProtocolError):
        p.decode_eye_params(p.encode_float64_array(np.zeros(11)))
    with pytest.raises(p.ProtocolError):
        p.decode_eye_params(p.encode_float64_array(np.full(12, np.nan)))


def test_images_camera_info_and_pose() -> None:
    raw = p.encode_compressed_image(5_000_000_001, "head_camera_optical", b"\xff\xd8jpeg")
    msg = p.decode_compressed_image(raw)
    assert (msg.stamp_ns, msg.frame_id, msg.format, msg.data) == (5_000_000_001, "head_camera_optical", "jpeg", b"\xff\xd8jpeg")
    info = p.decode_camera_info(p.encode_camera_info(1, "f", 640, 480, 400.0, 401.0, 319.5, 239.5))
    assert info == (640, 480, 400.0, 401.0, 319.5, 239.5)
    stamp, pos, quat = p.decode_pose_stamped(p.encode_pose_stamped(7, "base", np.array([1.0, 2.0, 3.0]), np.array([0, 0, 0, 1.0])))
    assert stamp == 7 and pos.tolist() == [1, 2, 3] and quat.tolist() == [0, 0, 0, 1]


@pytest.mark.parametrize("raw", [b"", b"\x00\x01\x00\x00", b"\x07\x07\x00\x00" + bytes(40), b"\x00\x01\x00\x00" + b"\xff" * 40])
def test_garbage_raises_protocol_error(raw: bytes) -> None:
    with pytest.raises(p.ProtocolError):
        p.decode_float64_array(raw)
    with pytest.raises(p.ProtocolError):
        p.decode_joint_state(raw)


def test_joint_state_with_mismatched_sizes_is_rejected() -> None:
    raw = p.encode_joint_state(0, ["a", "b"], np.zeros(3), np.zeros(0))
    with pytest.raises(p.ProtocolError):
        p.decode_joint_state(raw)
    raw = p.encode_joint_state(0, ["a", "a"], np.zeros(2), np.zeros(2))
    with pytest.raises(p.ProtocolError):
        p.decode_joint_state(raw)
    ok = p.decode_joint_state(p.encode_joint_state(0, ["a", "b"], np.ones(2), np.zeros(0)))  # velocity may be empty
    assert ok.velocity.tolist() == [0.0, 0.0]


def test_attachment_layout() -> None:
    a = p.Attachment(42, 1_700_000_000_000_000_000)
    assert a.encode() == (42).to_bytes(8, "little") + (1_700_000_000_000_000_000).to_bytes(8, "little")
    assert p.Attachment.decode(a.encode()) == a
    s = p.Attachment(1, 2, ack=41)
    assert len(s.encode()) == 24 and p.Attachment.decode(s.encode()) == s
    assert p.Attachment.decode(None) is None and p.Attachment.decode(b"\x01\x02") is None


def test_decode_command_takes_the_layout_from_the_message_not_the_length() -> None:
    import math

    from drivers.protocol import ProtocolError, decode_command, encode_command, encode_float64_array

    q, v = decode_command(encode_command("neck", np.array([0.1, 0.2, 0.3])), 3)
    assert v is None and np.allclose(q, [0.1, 0.2, 0.3])
    q, v = decode_command(encode_command("neck", np.array([0.1, 0.2, 0.3]), np.array([1.0, 2.0, 3.0])), 3)
    assert v is not None and np.allclose(q, [0.1, 0.2, 0.3]) and np.allclose(v, [1.0, 2.0, 3.0])
    q, v = decode_command(encode_float64_array(np.array([0.5])), 1)  # no layout at all: positions
    assert v is None and q.tolist() == [0.5]
    for raw, n in (
        (encode_float64_array(np.array([0.5, 0.1])), 1),  # 2 values, no 'interface': not position + velocity
        (encode_float64_array(np.array([0.5, 0.1]), [("interface", 3, 2)]), 1),  # interface of another size
        (encode_float64_array(np.array([0.5, 0.1, 0.2]), [("interface", 2, 2)]), 1),  # interface, wrong count
        (encode_float64_array(np.zeros(0)), 2),  # empty (check's probe)
        (encode_float64_array(np.array([0.1, math.inf])), 2),  # non-finite
        (b"\x00\x01garbage", 1),
    ):
        with pytest.raises(ProtocolError):
            decode_command(raw, n)


@pytest.mark.parametrize("feedforward", [False, True])
def test_the_command_encoder_writes_the_serializers_bytes(description: RobotDescription, feedforward: bool) -> None:
    """drivers.wire_commands: byte for byte what encode_command (rosbags) writes, for every group and odd values."""
    from drivers.protocol import decode_command, encode_command
    from drivers.wire_commands import CommandEncoder

    d = description
    enc = CommandEncoder(d, {g: feedforward for g in d.groups})
    rng = np.random.default_rng(3)
    n = d.n_joints
    for values in (rng.normal(size=2 * n), np.full(2 * n, -0.0), np.full(2 * n, 1e300), np.full(2 * n, 5e-324)):
        q, v = values[:n], values[n:]
        got = dict(enc.encode(q, v))
        assert list(got) == list(d.groups)
        for g in d.groups:
            idx = d.group_indices(g)
            assert got[g] == encode_command(g, q[idx], v[idx] if feedforward else None), g
            dq, dv = decode_command(got[g], idx.size, g)
            np.testing.assert_array_equal(dq, q[idx])
            assert (dv is not None) == feedforward
    strided = np.arange(4 * n, dtype=np.float64)[::2]  # a non-contiguous view is encoded by value
    assert enc.encode(strided[:n], strided[n:]) == enc.encode(strided[:n].copy(), strided[n:].copy())
    with pytest.raises(ValueError, match="expected 20 positions"):
        enc.encode(np.zeros(n - 1), np.zeros(n))
