"""The project's own operator protocol, v1: parser of decoded JSON messages.

The contract is ``schema/operator_v1.schema.json`` (JSON Schema draft
2020-12), documented with examples in ``docs/operator_link.md``. Every
message is checked against it by one compiled validator, then converted:
positions and quaternions arrive in the Unity world frame (the same headset
as the legacy app: left-handed, x right, y up, z forward) and leave in robot
axes, through :mod:`kinematics.rotations`; quaternion norms are checked
after parsing.

Client -> server messages: ``hello`` (must come first), ``sample``,
``episode``, ``ping``. What the server answers is under
``$defs/server_message`` of the same schema. Checks that need the
connection's history (the token, ``seq`` strictly increasing) are the
server's.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

from teleop_rt.operator import errors as R
from teleop_rt.operator.errors import RejectedMessage
from teleop_rt.operator.sample import ControllerInput, OperatorSample, TrackedPose
from teleop_rt.operator.wire import (
    V1_SCHEMA_FILE,
    CompiledSchema,
    face_values,
    mood_label,
    tracked_pose_from_unity,
    unity_orientation_to_robot,
)

PROTOCOL_VERSION = 1

_MESSAGE_SCHEMA = CompiledSchema(V1_SCHEMA_FILE)


@dataclass(frozen=True)
class Hello:
    """``{"type": "hello", "version": 1, "token": ..., "client": ...}``."""

    version: int
    token: str
    client: str
    receive_ns: int

    def __repr__(self) -> str:  # never log the token
        return f"Hello(version={self.version}, client={self.client!r}, receive_ns={self.receive_ns})"


@dataclass(frozen=True)
class Episode:
    """``{"type": "episode", "action": "start" | "stop", "mood": ...}``: recording brackets."""

    action: Literal["start", "stop"]
    mood: str | None
    receive_ns: int


@dataclass(frozen=True)
class Ping:
    """``{"type": "ping", "t": ...}``: answered with a pong carrying the server's realtime clock."""

    t: int | float
    receive_ns: int


V1Message = OperatorSample | Hello | Episode | Ping


def parse_v1(obj: Any, receive_ns: int) -> V1Message:
    """Validate and convert one decoded v1 message (see :func:`teleop_rt.operator.wire.decode_json`).

    Args:
        obj: the decoded JSON value.
        receive_ns: ``time.monotonic_ns()`` at receipt.

    Raises:
        RejectedMessage: with one of the reasons of :mod:`teleop_rt.operator.errors`.
    """
    _MESSAGE_SCHEMA.check(obj)
    kind = obj["type"]
    if kind == "sample":
        return _sample(obj, receive_ns)
    if kind == "hello":
        return Hello(version=int(obj["version"]), token=obj["token"], client=obj.get("client", ""), receive_ns=receive_ns)
    if kind == "episode":
        return Episode(action=obj["action"], mood=mood_label(obj.get("mood"), case_insensitive=False), receive_ns=receive_ns)
    if kind == "ping":
        return Ping(t=obj["t"], receive_ns=receive_ns)
    raise RejectedMessage(R.UNKNOWN_TYPE, f"no parser for type {kind!r}")  # the schema and this function disagree: refuse, never crash


def _pose(obj: dict[str, Any], field: str) -> TrackedPose:
    return tracked_pose_from_unity(obj["position"], obj["orientation"], obj["tracked"], field)


def _controller(obj: dict[str, Any] | None, field: str) -> ControllerInput | None:
    if obj is None:
        return None
    return ControllerInput(pose=_pose(obj, field), trigger=float(obj["trigger"]), grip=float(obj["grip"]))


def _sample(obj: dict[str, Any], receive_ns: int) -> OperatorSample:
    gaze = obj.get("gaze")
    target = obj.get("target_object")
    return OperatorSample(
        receive_ns=receive_ns,
        protocol="v1",
        seq=int(obj["seq"]),
        sent_ns=int(obj["sent_ns"]),
        head=_pose(obj["head"], "head"),
        left=_controller(obj.get("left"), "left"),
        right=_controller(obj.get("right"), "right"),
        face=face_values(obj.get("face")),
        gaze=None if gaze is None else unity_orientation_to_robot(gaze["orientation"], "gaze.orientation"),
        mood=mood_label(obj.get("mood"), case_insensitive=False),
        target_object=None if target is None else _pose(target, "target_object"),
        recentre=bool(obj.get("buttons", {}).get("recentre", False)),
    )
