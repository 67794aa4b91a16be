"""The Zenoh keys and messages between the runtime and its recording writer process (docs/dataset.md,
"The recorder's writer process").

Both ends (:mod:`teleop_rt.recording.writer_link`, the runtime's side, and
:mod:`teleop_rt.recording.writer_process`, the child) use these definitions:

- ``<prefix>/input``: runtime -> writer, every message of every take, in order
  (one publisher, reliable): ``begin``, ``row``, ``end``, ``discard``;
- ``<prefix>/status``: writer -> runtime, JSON, a few per second and after
  each begin / end / discard: the writer's counters and disk error;
- ``<prefix>/alive``: the writer's liveliness token (gone: the process died).

Messages are JSON objects (UTF-8, at most :data:`MAX_MESSAGE_BYTES`) with
``"v": 1``; numbers must be finite (``NaN`` / ``Infinity`` are refused), every
array has its exact length, every integer its range. No pickle: a peer on the
key may be hostile, and a bad message is refused (:class:`WireError`) without
changing anything. A row carries a :class:`~teleop_rt.recording.recorder.TickSnapshot`
(``snap``): the few arrays the loop had at that tick, rebuilt on the writer
side through the same validating constructors (``Pose.make``, ``BodyTargets``,
``EyeParams``), so the writer's :class:`RowBuilder` makes the row the
in-process writer would.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.protocol import check_plain_key
from kinematics.robot_interface import Expression, JointState
from kinematics.targets import BodyTargets, EyeParams, Pose
from policy.dataset.features import MOODS
from teleop_rt.operator.sample import ControllerInput, OperatorSample, TrackedPose
from teleop_rt.recording.recorder import TickSnapshot
from teleop_rt.telemetry import LatestHops

VERSION = 1
DEFAULT_PREFIX = "teleop/recording"
MAX_MESSAGE_BYTES = 32768  # a row is about 4 kB for the bundled robot
MAX_FACE = 16  # blend-shape names in a sample's face
MAX_TEXT = 64  # recording id, source, a face name
_I64 = 2**63
_RID = re.compile(r"^[A-Za-z0-9_.:-]{1,64}$")
_EYE = tuple(EyeParams.RANGES)


class WireError(ValueError):
    """A message on a recording key that is not one (counted and logged by the receiver; nothing changes)."""


@dataclass(frozen=True)
class RecordingKeys:
    """The keys of one recording writer process."""

    prefix: str = DEFAULT_PREFIX

    def __post_init__(self) -> None:
        check_plain_key("prefix", self.prefix, "'teleop/recording'")

    @property
    def input(self) -> str:
        return f"{self.prefix}/input"

    @property
    def status(self) -> str:
        return f"{self.prefix}/status"

    @property
    def alive(self) -> str:
        return f"{self.prefix}/alive"


# --- encoding (the loop's side: a few list conversions and one json.dumps per 10 Hz slot) -----------------------


def _arr(a: Any) -> list[float]:
    out: list[float] = np.asarray(a, dtype=np.float64).tolist()
    return out


def _pose7(p: Pose | None) -> list[float] | None:
    return None if p is None else _arr(p.position) + _arr(p.orientation)


def _tracked(p: TrackedPose | None) -> dict[str, Any] | None:
    return None if p is None else {"p": _arr(p.position), "q": _arr(p.orientation), "tracked": bool(p.tracked)}


def _controller(c: ControllerInput | None) -> dict[str, Any] | None:
    if c is None:
        return None
    return {
        "p": _arr(c.pose.position),
        "q": _arr(c.pose.orientation),
        "tracked": bool(c.pose.tracked),
        "trigger": float(c.trigger),
        "grip": float(c.grip),
    }


def _eye(e: EyeParams) -> list[float]:
    return [float(getattr(e, name)) for name in _EYE]


def snapshot_object(snap: TickSnapshot) -> dict[str, Any]:
    """The ``snap`` object of a row message."""
    st, t, s, ex, lat = snap.state, snap.targets, snap.sample, snap.expression, snap.latency
    return {
        "now_ns": int(snap.now_ns),
        "state": None if st is None else {"stamp_ns": int(st.stamp_ns), "position": _arr(st.position), "velocity": _arr(st.velocity)},
        "targets": None
        if t is None
        else {
            "head": _arr(t.head_orientation),
            "left_hand": _pose7(t.left_hand),
            "right_hand": _pose7(t.right_hand),
            "ears": [float(t.ears[0]), float(t.ears[1])],
            "left_eye": _eye(t.left_eye),
            "right_eye": _eye(t.right_eye),
            "stamp_ns": int(t.stamp_ns),
        },
        "sample": None
        if s is None
        else {
            "receive_ns": int(s.receive_ns),
            "protocol": s.protocol,
            "seq": int(s.seq),
            "sent_ns": None if s.sent_ns is None else int(s.sent_ns),
            "head": _tracked(s.head),
            "left": _controller(s.left),
            "right": _controller(s.right),
            "face": {str(k): float(v) for k, v in s.face.items()},
            "gaze": None if s.gaze is None else _arr(s.gaze),
            "mood": s.mood,
            "target_object": _tracked(s.target_object),
            "recentre": bool(s.recentre),
        },
        "target_pose": _pose7(snap.target_pose),
        "expression": None if ex is None else {"left_eye": _eye(ex.left_eye), "right_eye": _eye(ex.right_eye)},
        "latency": None
        if lat is None
        else {"arrival_to_command_ns": lat.arrival_to_command_ns, "command_to_state_ns": lat.command_to_state_ns},
    }


def _dumps(obj: dict[str, Any]) -> bytes:
    """JSON without NaN / Infinity (ValueError if there is one)."""
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


def encode_snapshot(snap: TickSnapshot) -> bytes:
    """The ``snap`` object as JSON bytes, spliced into each row message of its slot(s) by :func:`encode_row`.

    Raises:
        ValueError: a value is not finite (the loop's side counts the row as refused, as the in-process writer would).
    """
    return _dumps(snapshot_object(snap))


def encode_row(n: int, rid: str, k: int, repeated: bool, snap_json: bytes) -> bytes:
    """A ``row`` message (``snap_json`` from :func:`encode_snapshot`)."""
    head = _dumps({"v": VERSION, "type": "row", "n": n, "rid": rid, "k": k, "repeated": repeated})
    return head[:-1] + b',"snap":' + snap_json + b"}"


def encode_begin(n: int, rid: str, mood: str, source: str, start_unix_ns: int) -> bytes:
    return _dumps({"v": VERSION, "type": "begin", "n": n, "rid": rid, "mood": mood, "source": source, "start_unix_ns": start_unix_ns})


def encode_end(n: int, rid: str, rows: int, dropped: int) -> bytes:
    """``rows``: row messages sent for the take; ``dropped``: rows the runtime's side never sent (its queue was full,
    or a value was not finite)."""
    return _dumps({"v": VERSION, "type": "end", "n": n, "rid": rid, "rows": rows, "dropped": dropped})


def encode_discard(n: int, rid: str) -> bytes:
    return _dumps({"v": VERSION, "type": "discard", "n": n, "rid": rid})


# --- decoding (the writer's side: everything checked, nothing trusted) ------------------------------------------


def _refuse_constant(name: str) -> float:
    raise WireError(f"{name} is not a finite number")


def parse_json(raw: bytes, limit: int = MAX_MESSAGE_BYTES) -> dict[str, Any]:
    """One JSON object of at most ``limit`` bytes, without NaN / Infinity.

    Raises:
        WireError: oversized, not UTF-8 JSON, not an object, a non-finite constant.
    """
    if len(raw) > limit:
        raise WireError(f"{len(raw)} bytes is over the {limit}-byte limit")
    try:
        obj = json.loads(raw, parse_constant=_refuse_constant)
    except WireError:
        raise
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise WireError(f"not JSON: {exc}") from None
    if not isinstance(obj, dict):
        raise WireError("expected a JSON object")
    return obj


def _int(obj: dict[str, Any], name: str, lo: int = -_I64, hi: int = _I64, where: str = "") -> int:
    v = obj.get(name)
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v < hi:
        raise WireError(f"{where}{name} must be an integer in [{lo}, {hi}), got {v!r}")
    return v


def _opt_int(obj: dict[str, Any], name: str, where: str) -> int | None:
    return None if obj.get(name) is None else _int(obj, name, where=where)


def _text(obj: dict[str, Any], name: str, where: str = "") -> str:
    v = obj.get(name)
    if not isinstance(v, str) or not 0 < len(v) <= MAX_TEXT:
        raise WireError(f"{where}{name} must be a string of 1 to {MAX_TEXT} characters, got {v!r:.80}")
    return v


def _bool(obj: dict[str, Any], name: str, where: str) -> bool:
    v = obj.get(name)
    if not isinstance(v, bool):
        raise WireError(f"{where}{name} must be true or false, got {v!r:.40}")
    return v


def _num(v: Any, what: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise WireError(f"{what} must be a finite number, got {v!r:.40}")
    return float(v)


def _vec(v: Any, n: int, what: str) -> np.ndarray:
    if not isinstance(v, list) or len(v) != n:
        raise WireError(f"{what} must be a list of {n} numbers")
    return np.array([_num(x, what) for x in v], dtype=np.float64)


def _keys(obj: Any, allowed: set[str], what: str) -> dict[str, Any]:
    if not isinstance(obj, dict) or set(obj) != allowed:
        raise WireError(f"{what} must be an object with exactly {', '.join(sorted(allowed))}")
    return obj


def _pose(v: Any, what: str) -> Pose | None:
    if v is None:
        return None
    a = _vec(v, 7, what)
    return Pose.make(a[:3], a[3:], what)  # InvalidTargetError (a ValueError) for a far or non-unit pose


def _tracked_pose(v: Any, what: str, extra: frozenset[str] = frozenset()) -> TrackedPose:
    o = _keys(v, {"p", "q", "tracked"} | extra, what)
    return TrackedPose(_vec(o["p"], 3, f"{what}.p"), _vec(o["q"], 4, f"{what}.q"), _bool(o, "tracked", f"{what}."))


def _controller_of(v: Any, what: str) -> ControllerInput | None:
    if v is None:
        return None
    pose = _tracked_pose(v, what, frozenset({"trigger", "grip"}))
    return ControllerInput(pose, trigger=_num(v["trigger"], f"{what}.trigger"), grip=_num(v["grip"], f"{what}.grip"))


def _eye_of(v: Any, what: str) -> EyeParams:
    a = _vec(v, len(_EYE), what)
    return EyeParams(**{name: float(a[i]) for i, name in enumerate(_EYE)})  # checks each range


def _sample_of(v: Any) -> OperatorSample | None:
    if v is None:
        return None
    w = "snap.sample."
    fields = {"receive_ns", "protocol", "seq", "sent_ns", "head", "left", "right", "face", "gaze", "mood", "target_object", "recentre"}
    o = _keys(v, fields, "snap.sample")
    protocol = o["protocol"]
    if protocol not in ("v1", "legacy"):
        raise WireError(f"{w}protocol must be 'v1' or 'legacy', got {protocol!r:.40}")
    face = o["face"]
    if not isinstance(face, dict) or len(face) > MAX_FACE:
        raise WireError(f"{w}face must be an object of at most {MAX_FACE} blend-shapes")
    for name in face:
        if not 0 < len(name) <= MAX_TEXT:
            raise WireError(f"{w}face names must be 1 to {MAX_TEXT} characters")
    mood = o["mood"]
    if mood is not None and mood not in MOODS:
        raise WireError(f"{w}mood must be one of {', '.join(MOODS)} or null, got {mood!r:.40}")
    return OperatorSample(
        receive_ns=_int(o, "receive_ns", where=w),
        protocol=protocol,
        seq=_int(o, "seq", where=w),
        sent_ns=_opt_int(o, "sent_ns", w),
        head=_tracked_pose(o["head"], f"{w}head"),
        left=_controller_of(o["left"], f"{w}left"),
        right=_controller_of(o["right"], f"{w}right"),
        face={str(k): _num(x, f"{w}face.{k}") for k, x in face.items()},
        gaze=None if o["gaze"] is None else _vec(o["gaze"], 4, f"{w}gaze"),
        mood=mood,
        target_object=None if o["target_object"] is None else _tracked_pose(o["target_object"], f"{w}target_object"),
        recentre=_bool(o, "recentre", w),
    )


def decode_snapshot(v: Any, n_joints: int) -> TickSnapshot:
    """A row message's ``snap`` back into a :class:`TickSnapshot` (``n_joints``: the robot's joint count).

    Raises:
        WireError: a missing or unknown field, a wrong length, a non-finite number, a pose or eye parameter out of range.
    """
    o = _keys(v, {"now_ns", "state", "targets", "sample", "target_pose", "expression", "latency"}, "snap")
    try:
        state = None
        if o["state"] is not None:
            s = _keys(o["state"], {"stamp_ns", "position", "velocity"}, "snap.state")
            state = JointState(
                _int(s, "stamp_ns", where="snap.state."),
                _vec(s["position"], n_joints, "snap.state.position"),
                _vec(s["velocity"], n_joints, "snap.state.velocity"),
            )
        targets = None
        if o["targets"] is not None:
            t = _keys(o["targets"], {"head", "left_hand", "right_hand", "ears", "left_eye", "right_eye", "stamp_ns"}, "snap.targets")
            ears = _vec(t["ears"], 2, "snap.targets.ears")
            targets = BodyTargets(
                head_orientation=_vec(t["head"], 4, "snap.targets.head"),
                left_hand=_pose(t["left_hand"], "snap.targets.left_hand"),
                right_hand=_pose(t["right_hand"], "snap.targets.right_hand"),
                ears=(float(ears[0]), float(ears[1])),
                left_eye=_eye_of(t["left_eye"], "snap.targets.left_eye"),
                right_eye=_eye_of(t["right_eye"], "snap.targets.right_eye"),
                stamp_ns=_int(t, "stamp_ns", where="snap.targets."),
            )
        expression = None
        if o["expression"] is not None:
            e = _keys(o["expression"], {"left_eye", "right_eye"}, "snap.expression")
            expression = Expression(
                _eye_of(e["left_eye"], "snap.expression.left_eye"), _eye_of(e["right_eye"], "snap.expression.right_eye")
            )
        latency = None
        if o["latency"] is not None:
            h = _keys(o["latency"], {"arrival_to_command_ns", "command_to_state_ns"}, "snap.latency")
            latency = LatestHops(_opt_int(h, "arrival_to_command_ns", "snap.latency."), _opt_int(h, "command_to_state_ns", "snap.latency."))
        return TickSnapshot(
            now_ns=_int(o, "now_ns", where="snap."),
            state=state,
            targets=targets,
            sample=_sample_of(o["sample"]),
            target_pose=_pose(o["target_pose"], "snap.target_pose"),
            expression=expression,
            latency=latency,
        )
    except WireError:
        raise
    except (ValueError, TypeError) as exc:  # the constructors' own checks (InvalidTargetError is a ValueError)
        raise WireError(f"snap: {exc}") from None


@dataclass(frozen=True)
class Message:
    """One decoded message on ``<prefix>/input``.

    ``kind``: begin | row | end | discard; ``n``: the sender's message counter; ``rid``: the take.
    begin: ``mood``, ``source``, ``start_unix_ns``; row: ``k``, ``repeated``, ``snap``; end: ``rows``, ``dropped``.
    """

    kind: str
    n: int
    rid: str
    mood: str = ""
    source: str = ""
    start_unix_ns: int = 0
    k: int = 0
    repeated: bool = False
    snap: TickSnapshot | None = None
    rows: int = 0
    dropped: int = 0


_FIELDS = {
    "begin": {"mood", "source", "start_unix_ns"},
    "row": {"k", "repeated", "snap"},
    "end": {"rows", "dropped"},
    "discard": set(),
}


def decode_message(raw: bytes, n_joints: int) -> Message:
    """Parse and check one message of ``<prefix>/input``.

    Raises:
        WireError: oversized, not JSON, another version, an unknown type, missing or unknown fields, bad values.
    """
    o = parse_json(raw)
    if o.get("v") != VERSION:
        raise WireError(f"version must be {VERSION}, got {o.get('v')!r:.40}")
    kind = o.get("type")
    if kind not in _FIELDS:
        raise WireError(f"type must be one of {', '.join(_FIELDS)}, got {kind!r:.40}")
    _keys(o, {"v", "type", "n", "rid"} | _FIELDS[kind], f"a {kind} message")
    n = _int(o, "n", 0, _I64)
    rid = _text(o, "rid")
    if not _RID.match(rid):
        raise WireError(f"rid must be letters, digits and _.:- only, got {rid!r:.80}")
    if kind == "begin":
        mood = _text(o, "mood")
        if mood not in MOODS:
            raise WireError(f"mood must be one of {', '.join(MOODS)}, got {mood!r:.40}")
        return Message(kind, n, rid, mood=mood, source=_text(o, "source"), start_unix_ns=_int(o, "start_unix_ns", 0, _I64))
    if kind == "row":
        return Message(kind, n, rid, k=_int(o, "k", 0, _I64), repeated=_bool(o, "repeated", ""), snap=decode_snapshot(o["snap"], n_joints))
    if kind == "end":
        return Message(kind, n, rid, rows=_int(o, "rows", 0, _I64), dropped=_int(o, "dropped", 0, _I64))
    return Message(kind, n, rid)
