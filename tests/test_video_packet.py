"""The binary video packet: round trip, the documented layout, and clear errors on bad packets."""

from __future__ import annotations

import re
import struct
from pathlib import Path

import numpy as np
import pytest

from kinematics.robot_interface import CameraIntrinsics
from kinematics.rotations import axis_angle_to_quaternion, robot_quaternion_to_unity
from video.errors import PacketError
from video.head import robot_head_message
from video.packet import FIELDS, HEADER_SIZE, MAGIC, Flags, FrameHeader, pack_frame, parse_frame

DOC = Path(__file__).resolve().parents[1] / "docs" / "video_stream.md"


def header(**kw) -> FrameHeader:
    base = dict(
        frame_id=42,
        capture_ns=1_718_031_234_567_890_123,
        send_ns=1_718_031_234_577_890_123,
        intrinsics=CameraIntrinsics(width=640, height=480, fx=457.1, fy=457.1, cx=319.5, cy=239.5),
        q_robot=axis_angle_to_quaternion([0, 0, 1], 0.2),
        q_operator=axis_angle_to_quaternion([0, 0, 1], 0.5),
        q_diff=axis_angle_to_quaternion([0, 0, 1], -0.3),
        flags=Flags.BRAKED | Flags.EXTRAPOLATED,
        raw_angle_deg=17.2,
        operator_sent_ns=1_718_031_234_550_000_000,
        operator_seq=1842,
    )
    base.update(kw)
    return FrameHeader(**base)


def test_round_trip() -> None:
    h = header()
    data = pack_frame(h, b"\xff\xd8jpeg\xff\xd9")
    assert data[:4] == MAGIC and len(data) == HEADER_SIZE + 8
    p = parse_frame(data)
    g = p.header
    assert p.payload == b"\xff\xd8jpeg\xff\xd9"
    assert (g.frame_id, g.capture_ns, g.send_ns, g.operator_sent_ns, g.operator_seq) == (
        42,
        h.capture_ns,
        h.send_ns,
        h.operator_sent_ns,
        1842,
    )
    assert g.flags == Flags.BRAKED | Flags.EXTRAPOLATED and not g.flags & Flags.FAULTED
    assert (g.intrinsics.width, g.intrinsics.height) == (640, 480)
    assert g.intrinsics.fx == pytest.approx(457.1, rel=1e-6)
    for a, b in ((g.q_robot, h.q_robot), (g.q_operator, h.q_operator), (g.q_diff, h.q_diff)):
        assert np.allclose(a, b, atol=1e-6)  # float32 on the wire
    assert g.raw_angle_deg == pytest.approx(17.2, rel=1e-6)
    assert np.allclose(g.q_diff_unity(), robot_quaternion_to_unity(h.q_diff), atol=1e-6)


def test_layout_is_little_endian_at_the_documented_offsets() -> None:
    data = pack_frame(header(), b"xy")
    assert struct.unpack_from("<H", data, 4)[0] == 1
    assert struct.unpack_from("<H", data, 6)[0] == HEADER_SIZE == 136
    assert struct.unpack_from("<I", data, 12)[0] == 2
    assert struct.unpack_from("<Q", data, 16)[0] == 42
    assert struct.unpack_from("<q", data, 48)[0] == 1842
    assert struct.unpack_from("<HH", data, 56) == (640, 480)
    assert data[60] == 1
    assert struct.unpack_from("<4f", data, 112) == pytest.approx(tuple(axis_angle_to_quaternion([0, 0, 1], -0.3)), abs=1e-6)
    # Fields tile the header without gaps.
    end = 0
    for _, offset, size in FIELDS:
        assert offset == end
        end = offset + size
    assert end == HEADER_SIZE


def test_the_documented_table_matches_the_code() -> None:
    text = DOC.read_text()
    rows = re.findall(r"^\|\s*(\d+)\s*\|\s*(\d+)\s*\|\s*[^|]*\|\s*`?([a-z_]+)`?", text, flags=re.M)
    documented = [(name, int(off), int(size)) for off, size, name in rows]
    assert documented == list(FIELDS)
    for flag in Flags:
        if flag.name and flag is not Flags.NONE:
            assert f"`{flag.name}`" in text, f"flag {flag.name} is not documented"
            assert f"| {flag.value.bit_length() - 1} |" in text


@pytest.mark.parametrize(
    "mutate, reason",
    [
        (lambda d: d[:100], "shorter than"),
        (lambda d: b"XXXX" + d[4:], "bad magic"),
        (lambda d: d[:4] + struct.pack("<H", 2) + d[6:], "unsupported version"),
        (lambda d: d[:-1], "sizes disagree"),
        (lambda d: d + b"!", "sizes disagree"),
        (lambda d: d[:80] + struct.pack("<f", float("nan")) + d[84:], "non-finite"),
        (lambda d: d[:80] + struct.pack("<4f", 0.5, 0.5, 0.5, 0.9) + d[96:], "unit quaternion"),
        (lambda d: d[:56] + struct.pack("<HH", 0, 480) + d[60:], "image model"),
    ],
)
def test_bad_packets_are_refused_with_a_reason(mutate, reason) -> None:
    data = pack_frame(header(), b"\xff\xd8\xff\xd9")
    with pytest.raises(PacketError, match=reason):
        parse_frame(mutate(data))


def test_pack_refuses_what_does_not_fit() -> None:
    with pytest.raises(PacketError):
        pack_frame(header(q_diff=np.array([np.nan, 0, 0, 1.0])), b"")
    with pytest.raises(PacketError):
        pack_frame(header(intrinsics=CameraIntrinsics(width=70000, height=10, fx=1.0, fy=1.0, cx=0.0, cy=0.0)), b"")


def test_robot_head_message_shape() -> None:
    m = robot_head_message(123, axis_angle_to_quaternion([0, 0, 1], 0.1), Flags.BRAKED | Flags.REPROJECTED)
    assert m["type"] == "robot_head" and m["stamp_ns"] == 123 and m["frame"] == "head_camera_link"
    assert set(m["orientation"]) == {"x", "y", "z", "w"}
    assert m["braked"] and not m["faulted"]
    assert m["flags"] == int(Flags.BRAKED | Flags.REPROJECTED)
    import json

    json.dumps(m)  # plain JSON types only
