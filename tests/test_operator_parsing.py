"""Operator link, pure parts: schemas, documented examples, strict JSON, both parsers, the robot -> Unity encoder."""

from __future__ import annotations

import copy
import json
import math
import re
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from jsonschema import Draft202012Validator

from kinematics.rotations import axis_angle_to_quaternion, quaternion_angle, quaternion_to_matrix
from kinematics.targets import Pose
from teleop_rt.operator import BLEND_SHAPES, MOODS, OperatorSample, RejectedMessage, decode_json, legacy_robot_frame, parse_legacy, parse_v1
from teleop_rt.operator.legacy import LegacyControl
from teleop_rt.operator.v1 import Episode, Hello, Ping
from teleop_rt.operator.wire import LEGACY_SCHEMA_FILE, V1_SCHEMA_FILE, CompiledSchema, load_schema
from tests import helpers
from tests.helpers import P_HEAD, Q_ID

DOC = Path(__file__).resolve().parents[1] / "docs" / "operator_link.md"
rng = np.random.default_rng(11)

FACE = helpers.face(0.25)


# The shared builders (tests/helpers.py) with this module's defaults: a fuller sample, a happy legacy frame.
v1_sample = partial(
    helpers.v1_sample,
    sent_ns=1_718_000_000_000_000_000,
    left={"position": {"x": -0.2, "y": 1.0, "z": 0.3}, "orientation": dict(Q_ID), "tracked": True, "trigger": 0.5, "grip": 1.0},
    face=dict(FACE),
    mood="calm",
)
legacy_frame = partial(helpers.legacy_frame, mood="happy", face_value=0.25)


def doc_examples(tag: str) -> list[Any]:
    blocks = re.findall(r"```json " + re.escape(tag) + r"\n(.*?)```", DOC.read_text(encoding="utf-8"), flags=re.S)
    return [json.loads(block) for block in blocks]


# ---------------------------------------------------------------- schemas and documentation


@pytest.mark.parametrize("filename", [V1_SCHEMA_FILE, LEGACY_SCHEMA_FILE])
def test_schema_files_are_valid_draft_2020_12(filename: str) -> None:
    schema = load_schema(filename)
    assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    Draft202012Validator.check_schema(schema)


def test_schemas_name_the_moods_and_blend_shapes_of_sample_py() -> None:
    v1 = load_schema(V1_SCHEMA_FILE)["$defs"]
    assert [m for m in v1["mood"]["enum"] if m is not None] == list(MOODS)
    assert v1["face"]["required"] == list(BLEND_SHAPES)
    legacy = load_schema(LEGACY_SCHEMA_FILE)["$defs"]
    assert legacy["face"]["required"] == list(BLEND_SHAPES)


def test_documented_v1_client_examples_validate_and_parse() -> None:
    examples = doc_examples("v1-client")
    assert {e["type"] for e in examples} == {"hello", "sample", "episode", "ping"}
    schema = CompiledSchema(V1_SCHEMA_FILE)
    for example in examples:
        schema.check(example)
        schema.check_without_shortcut(example)
        parse_v1(example, receive_ns=1)


def test_documented_v1_server_examples_validate() -> None:
    examples = doc_examples("v1-server")
    assert {e["type"] for e in examples} == {"welcome", "pong", "error", "status", "robot_head"}
    schema = CompiledSchema(V1_SCHEMA_FILE, "server_message")
    for example in examples:
        schema.check(example)
    with pytest.raises(RejectedMessage):
        schema.check({"type": "pong", "t": 1})


def test_documented_legacy_examples_validate_and_parse() -> None:
    (client,) = doc_examples("legacy-client")
    sample = parse_legacy(json.dumps(client), receive_ns=1, seq=0)
    assert isinstance(sample, OperatorSample) and sample.mood == "happy"
    (server,) = doc_examples("legacy-server")
    CompiledSchema(LEGACY_SCHEMA_FILE, "robot_frame").check(server)


def bad_v1_messages() -> list[tuple[Any, str]]:
    quat_norm = v1_sample(head={"position": dict(P_HEAD), "orientation": {"x": 1.0, "y": 1.0, "z": 1.0, "w": 0.0}, "tracked": True})
    return [
        (v1_sample(head={"position": {"x": 1e9, "y": 0.0, "z": 0.0}, "orientation": dict(Q_ID), "tracked": True}), "out of range"),
        (
            v1_sample(head={"position": dict(P_HEAD), "orientation": {"x": 1.5, "y": 1.5, "z": 1.5, "w": 1.5}, "tracked": True}),
            "out of range",
        ),
        (quat_norm, "quaternion norm"),
        (v1_sample(mood="joyful"), "unknown mood"),
        (v1_sample(seq="7"), "wrong type"),
        (v1_sample(seq=True), "wrong type"),
        (v1_sample(seq=-1), "out of range"),
        (v1_sample(face={**FACE, "DimplerL": 1e6}), "out of range"),
        (v1_sample(face={k: v for k, v in FACE.items() if k != "DimplerL"}), "missing field"),
        (
            v1_sample(left={"position": dict(P_HEAD), "orientation": dict(Q_ID), "tracked": True, "trigger": 1.5, "grip": 0.0}),
            "out of range",
        ),
        (v1_sample(extra=1), "unknown field"),
        ({k: v for k, v in v1_sample().items() if k != "head"}, "missing field"),
        ({"type": "teleport"}, "unknown message type"),
        ({"seq": 1}, "missing field"),
        ([1, 2, 3], "wrong type"),
        ({"type": "hello", "version": 2, "token": "x"}, "unsupported version"),
        ({"type": "episode", "action": "pause"}, "invalid value"),
        ({"type": "episode", "action": "start", "mood": "Happy"}, "unknown mood"),
    ]


@pytest.mark.parametrize(("message", "reason"), bad_v1_messages())
def test_v1_rejections_have_stable_reasons(message: Any, reason: str) -> None:
    with pytest.raises(RejectedMessage) as info:
        parse_v1(message, receive_ns=1)
    assert info.value.reason == reason
    # the type-dispatch shortcut gives the verdict and reason the whole root schema gives
    if reason not in ("quaternion norm",):
        with pytest.raises(RejectedMessage) as full:
            CompiledSchema(V1_SCHEMA_FILE).check_without_shortcut(message)
        assert full.value.reason == reason


# ---------------------------------------------------------------- strict JSON


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        ('{"x": NaN}', "non-finite number"),
        ('{"x": Infinity}', "non-finite number"),
        ('{"x": -Infinity}', "non-finite number"),
        ('{"x": 1e999}', "non-finite number"),
        ('{"x": 1, "x": 2}', "duplicate key"),
        ('{"x": ', "malformed json"),
        ("hello", "malformed json"),
        ("[" * 100_000 + "]" * 100_000, "malformed json"),
        ('{"x": ' + "9" * 5000 + "}", "malformed json"),
        (b"\xff\xfe{", "malformed json"),
    ],
)
def test_decode_json_refuses_what_json_does_not_allow(text: str | bytes, reason: str) -> None:
    with pytest.raises(RejectedMessage) as info:
        decode_json(text)
    assert info.value.reason == reason


def test_decode_json_accepts_plain_json() -> None:
    assert decode_json('{"a": [1, 2.5, -3e-3, true, null, "s"]}') == {"a": [1, 2.5, -3e-3, True, None, "s"]}


# ---------------------------------------------------------------- legacy parser


def test_legacy_control_texts() -> None:
    for text, kind in (("Hello from Unity!", "hello"), ("start_transmit", "start_transmit"), ("stop_transmit\n", "stop_transmit")):
        parsed = parse_legacy(text, receive_ns=5, seq=0)
        assert parsed == LegacyControl(kind, 5)  # type: ignore[arg-type]


def test_legacy_frame_converts_unity_to_robot_axes() -> None:
    yaw = math.radians(30)
    # Unity: +y is up and left-handed, so a positive rotation about y turns the head to the right.
    head_q = {"x": 0.0, "y": math.sin(yaw / 2), "z": 0.0, "w": math.cos(yaw / 2)}
    frame = legacy_frame(
        Head={"position": {"x": 0.0, "y": 1.6, "z": 0.0}, "rotation": head_q},
        LeftHand={"position": {"x": 0.0, "y": 0.0, "z": 1.0}, "rotation": dict(Q_ID)},
        RightHand={"position": {"x": 1.0, "y": 0.5, "z": 0.0}, "rotation": dict(Q_ID)},
        ActionName="Curious",
    )
    sample = parse_legacy(json.dumps(frame), receive_ns=7, seq=3)
    assert isinstance(sample, OperatorSample)
    assert (sample.protocol, sample.seq, sample.sent_ns, sample.receive_ns) == ("legacy", 3, None, 7)
    # head turned right: the robot's forward axis goes to -y, i.e. a negative yaw about z
    forward = quaternion_to_matrix(sample.head.orientation) @ [1.0, 0.0, 0.0]
    assert np.allclose(forward, [math.cos(yaw), -math.sin(yaw), 0.0])
    assert quaternion_angle(sample.head.orientation, axis_angle_to_quaternion([0, 0, 1], -yaw)) < 1e-9
    assert np.allclose(sample.head.position, [0.0, 0.0, 1.6])
    assert sample.left is not None and sample.right is not None
    assert np.allclose(sample.left.pose.position, [1.0, 0.0, 0.0])  # Unity forward z=1 -> robot x=1
    assert np.allclose(sample.right.pose.position, [0.0, -1.0, 0.5])  # Unity right x=1 -> robot y=-1
    assert (sample.left.trigger, sample.left.grip, sample.left.pose.tracked) == (0.0, 0.0, True)
    assert sample.target_object is not None and np.allclose(sample.target_object.position, [0.5, 0.0, 0.8])
    assert sample.face == FACE and list(sample.face) == list(BLEND_SHAPES)
    assert sample.mood == "curious"
    assert sample.gaze is not None and np.allclose(sample.gaze, [0, 0, 0, 1])
    assert not sample.head.position.flags.writeable


def test_legacy_frame_minimal_and_tolerant() -> None:
    frame = {"Head": {"rotation": dict(Q_ID)}, "SomethingNew": [1, 2, 3], "ActionName": ""}
    sample = parse_legacy(json.dumps(frame), receive_ns=1, seq=0)
    assert isinstance(sample, OperatorSample)
    assert sample.left is None and sample.right is None and sample.target_object is None
    assert sample.face == {} and sample.mood is None and sample.gaze is None
    assert np.allclose(sample.head.position, 0.0)


@pytest.mark.parametrize(
    ("frame", "reason"),
    [
        (legacy_frame(ActionName="joyful"), "unknown mood"),
        (legacy_frame(Head={"rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 0.0}}), "quaternion norm"),
        (legacy_frame(LeftHand={"position": {"x": 1e9, "y": 0.0, "z": 0.0}, "rotation": dict(Q_ID)}), "out of range"),
        (legacy_frame(LeftHand={"position": {"x": "1", "y": 0.0, "z": 0.0}, "rotation": dict(Q_ID)}), "wrong type"),
        (legacy_frame(RightHand={"rotation": dict(Q_ID)}), "missing field"),
        ({k: v for k, v in legacy_frame().items() if k != "Head"}, "missing field"),
        (legacy_frame(FacialExpression={**FACE, "ChinRaiserB": -5}), "out of range"),
        ([1, 2], "wrong type"),
    ],
)
def test_legacy_rejections(frame: Any, reason: str) -> None:
    with pytest.raises(RejectedMessage) as info:
        parse_legacy(json.dumps(frame), receive_ns=1, seq=0)
    assert info.value.reason == reason


def test_legacy_unknown_text_is_malformed() -> None:
    with pytest.raises(RejectedMessage) as info:
        parse_legacy("start transmitting please", receive_ns=1, seq=0)
    assert info.value.reason == "malformed json"


# ---------------------------------------------------------------- v1 parser


def test_v1_sample_fields() -> None:
    msg = v1_sample(
        seq=42,
        right={"position": {"x": 0.2, "y": 1.0, "z": 0.3}, "orientation": dict(Q_ID), "tracked": False, "trigger": 0.25, "grip": 0.0},
        gaze={"orientation": dict(Q_ID)},
        target_object={"position": {"x": 0.0, "y": 0.0, "z": 2.0}, "orientation": dict(Q_ID), "tracked": False},
        buttons={"recentre": True},
        face={**FACE, "EyesClosedL": 1.4},
    )
    sample = parse_v1(msg, receive_ns=99)
    assert isinstance(sample, OperatorSample)
    assert (sample.protocol, sample.seq, sample.sent_ns, sample.receive_ns) == ("v1", 42, 1_718_000_000_000_000_000, 99)
    assert sample.left is not None and sample.right is not None
    assert (sample.left.trigger, sample.left.grip, sample.left.pose.tracked) == (0.5, 1.0, True)
    assert (sample.right.trigger, sample.right.pose.tracked) == (0.25, False)
    assert np.allclose(sample.head.position, [0.0, 0.0, 1.6])
    assert sample.target_object is not None and not sample.target_object.tracked
    assert np.allclose(sample.target_object.position, [2.0, 0.0, 0.0])
    assert sample.recentre is True and sample.mood == "calm"
    assert sample.face["EyesClosedL"] == 1.4  # passed on raw; retargeting clamps and counts


def test_v1_control_messages() -> None:
    hello = parse_v1({"type": "hello", "version": 1, "token": "s3cret", "client": "x"}, receive_ns=1)
    assert isinstance(hello, Hello) and hello.token == "s3cret" and "s3cret" not in repr(hello)
    assert parse_v1({"type": "episode", "action": "stop"}, receive_ns=2) == Episode("stop", None, 2)
    assert parse_v1({"type": "episode", "action": "start", "mood": "sad"}, receive_ns=3) == Episode("start", "sad", 3)
    assert parse_v1({"type": "ping", "t": 12.5}, receive_ns=4) == Ping(12.5, 4)


# ---------------------------------------------------------------- robot -> Unity (autonomous mode)


def random_quaternion() -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def test_legacy_robot_frame_round_trips_through_the_parser() -> None:
    head = random_quaternion()
    left = Pose.make([0.4, 0.3, 0.9], random_quaternion())
    right_q = random_quaternion()
    face = {"DimplerL": 0.7, "DimplerR": 0.6}
    frame = legacy_robot_frame(head_orientation=head, left_hand=left, right_hand=([0.4, -0.3, 0.9], right_q), face=face, mood="happy")
    CompiledSchema(LEGACY_SCHEMA_FILE, "robot_frame").check(frame)
    text = json.dumps(frame, allow_nan=False)
    sample = parse_legacy(text, receive_ns=1, seq=0)  # the same shape, read back as if the app had sent it
    assert isinstance(sample, OperatorSample) and sample.left is not None and sample.right is not None
    assert quaternion_angle(sample.head.orientation, head) < 1e-9
    assert sample.gaze is not None and quaternion_angle(sample.gaze, head) < 1e-9
    assert np.allclose(sample.left.pose.position, left.position)
    assert quaternion_angle(sample.left.pose.orientation, left.orientation) < 1e-9
    assert quaternion_angle(sample.right.pose.orientation, right_q) < 1e-9
    assert sample.face == {name: face.get(name, 0.0) for name in BLEND_SHAPES}
    assert sample.mood == "happy"


def test_legacy_robot_frame_refuses_bad_input() -> None:
    with pytest.raises(ValueError):
        legacy_robot_frame(
            head_orientation=[0, 0, 0, 1], left_hand=([0, 0, 0], [0, 0, 0, 1]), right_hand=([0, 0, 0], [0, 0, 0, 1]), face={"Smile": 1.0}
        )
    with pytest.raises(ValueError):
        legacy_robot_frame(head_orientation=[0, 0, 0, 2], left_hand=([0, 0, 0], [0, 0, 0, 1]), right_hand=([0, 0, 0], [0, 0, 0, 1]))
    with pytest.raises(ValueError):
        legacy_robot_frame(head_orientation=[0, 0, 0, 1], left_hand=([math.nan, 0, 0], [0, 0, 0, 1]), right_hand=([0, 0, 0], [0, 0, 0, 1]))


def test_schema_objects_are_not_mutated_by_parsing() -> None:
    schema_before = copy.deepcopy(load_schema(V1_SCHEMA_FILE))
    parse_v1(v1_sample(), receive_ns=1)
    assert load_schema(V1_SCHEMA_FILE) == schema_before


def test_compiled_fast_validator_agrees_with_jsonschema() -> None:
    """The compiled accept/reject check and jsonschema give the same verdict on every case we know."""
    schema = CompiledSchema(V1_SCHEMA_FILE)
    cases = [m for m, _ in bad_v1_messages()] + doc_examples("v1-client") + [v1_sample(), {"type": "sample", "seq": True}]
    for message in cases:
        kind = schema._kind(message)  # noqa: SLF001 - the two validators of the same branch
        fast = schema._fast if kind is None else schema._fast_by_type[kind]  # noqa: SLF001
        try:
            fast(message)
            fast_ok = True
        except Exception:
            fast_ok = False
        assert fast_ok == schema._validator_for(message).is_valid(message), message  # noqa: SLF001
