"""What the runtime and its link process exchange through their shared area: the layout and the encodings.

Both ends (:mod:`teleop_rt.link_process`, the child; :mod:`teleop_rt.link_proxy`, the runtime's side) use
these definitions; docs/operator_link.md ("The link process") is the contract.

Child -> runtime: ``sample`` (the newest :class:`OperatorSample`, fixed binary layout :data:`SAMPLE`),
``presence`` (who is connected, JSON), ``stats`` (the link's counters, JSON), ``events`` (a ring of JSON
events), ``heartbeat`` (the child's ``time.monotonic_ns()``, 10 Hz). Runtime -> child: one slot per
outbound kind (``status``, ``robot_head``, ``robot``: JSON text; ``binary``: a video packet), each woken by
a byte on the child's stdin, and ``gap_ack`` (which sample's send gap the loop has taken).
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np

from teleop_rt.link_shm import Region, Ring, Slot, Word
from teleop_rt.operator.config import OperatorLinkConfig
from teleop_rt.operator.events import OperatorEvent
from teleop_rt.operator.sample import BLEND_SHAPES, MOODS, ControllerInput, OperatorSample, TrackedPose

MAGIC = 0x4B4E494C5452  # "RTLINK"
VERSION = 1
LINK_MODULE = "teleop_rt.link_process"  # what LinkProcess starts (``python -m``)
CONFIG_ENV = "TELEOP_RT_LINK_CONFIG"  # the link's configuration (JSON, the token included: not on the command line)
READY_LINE = "link: ready"
PORT_PREFIX = "link: port "
ERROR_PREFIX = "link: error: "

#: Outbound kinds and their slot sizes [bytes]: the server's own kinds (teleop_rt.operator.outbox).
OUTBOUND = {"status": 64 * 1024, "robot_head": 4 * 1024, "robot": 16 * 1024, "binary": 4 * 1024 * 1024}
EVENT_RECORD = 512
EVENT_RECORDS = 256


@dataclass(frozen=True)
class Layout:
    """Byte regions of the area (built once, identically, by both ends)."""

    regions: dict[str, Region]
    size: int

    @classmethod
    def build(cls) -> Layout:
        sizes = {
            "magic": 8,
            "heartbeat": 8,
            "gap_ack": 8,
            "sample": 1024,
            "presence": 1024,
            "stats": 32 * 1024,
            "events": 8 + EVENT_RECORD * EVENT_RECORDS,
            **{f"out.{kind}": size for kind, size in OUTBOUND.items()},
        }
        regions: dict[str, Region] = {}
        at = 0
        for name, size in sizes.items():
            size = (size + 63) // 64 * 64  # each region on its own cache lines: one writer per line
            regions[name] = Region(at, size)
            at += size
        return cls(regions, at)


class AreaView:
    """The slots, ring and words of a mapped area, by name."""

    def __init__(self, buf: Any, layout: Layout | None = None) -> None:
        self.layout = layout or Layout.build()
        r = self.layout.regions
        self.magic = Word(buf, r["magic"])
        self.heartbeat = Word(buf, r["heartbeat"])
        self.gap_ack = Word(buf, r["gap_ack"])
        self.sample = Slot(buf, r["sample"])
        self.presence = Slot(buf, r["presence"])
        self.stats = Slot(buf, r["stats"])
        self.events = Ring(buf, r["events"], EVENT_RECORD)
        self.outbound = {kind: Slot(buf, r[f"out.{kind}"]) for kind in OUTBOUND}


# --- the sample ---------------------------------------------------------------------------------

#: receive_ns, seq, sent_ns, index (samples written so far), gap_ns, flags, protocol, mood, tracked bits; 43 doubles
SAMPLE = struct.Struct("<qqqQqHBBB43d")
_F_SENT, _F_RECENTRE, _F_LEFT, _F_RIGHT, _F_GAZE, _F_TARGET, _F_FACE, _F_GAP = (1 << i for i in range(8))
_NO_MOOD = 255
_PROTOCOLS = ("legacy", "v1")


def _pose(values: list[float], pose: TrackedPose) -> None:
    values.extend(float(x) for x in pose.position)
    values.extend(float(x) for x in pose.orientation)


def encode_sample(sample: OperatorSample, index: int, gap_ns: int | None) -> bytes:
    """The fixed binary form of ``sample`` (index: how many samples were written before; gap: see ``take_max_send_gap_ns``)."""
    flags = 0
    tracked = int(sample.head.tracked)
    values: list[float] = []
    _pose(values, sample.head)
    for bit, tbit, hand in ((_F_LEFT, 1, sample.left), (_F_RIGHT, 2, sample.right)):
        if hand is not None:
            flags |= bit
            tracked |= int(hand.pose.tracked) << tbit
            _pose(values, hand.pose)
            values += [float(hand.trigger), float(hand.grip)]
        else:
            values += [0.0] * 9
    if sample.face:
        flags |= _F_FACE
        values += [float(sample.face[name]) for name in BLEND_SHAPES]
    else:
        values += [0.0] * 7
    if sample.gaze is not None:
        flags |= _F_GAZE
        values += [float(x) for x in sample.gaze]
    else:
        values += [0.0] * 4
    if sample.target_object is not None:
        flags |= _F_TARGET
        tracked |= int(sample.target_object.tracked) << 3
        _pose(values, sample.target_object)
    else:
        values += [0.0] * 7
    if sample.sent_ns is not None:
        flags |= _F_SENT
    if sample.recentre:
        flags |= _F_RECENTRE
    if gap_ns is not None:
        flags |= _F_GAP
    mood = _NO_MOOD if sample.mood is None else MOODS.index(sample.mood)
    return SAMPLE.pack(
        sample.receive_ns,
        sample.seq,
        sample.sent_ns or 0,
        index,
        gap_ns or 0,
        flags,
        _PROTOCOLS.index(sample.protocol),
        mood,
        tracked,
        *values,
    )


@dataclass(frozen=True)
class SampleRecord:
    """A decoded sample slot: the sample, its index and the send gap it carries (None: none)."""

    sample: OperatorSample
    index: int
    gap_ns: int | None


_HEADER = struct.Struct("<qqqQqHBBB")  # SAMPLE without its doubles


def _decode_pose(v: np.ndarray, at: int, tracked: bool) -> TrackedPose:
    return TrackedPose(position=v[at : at + 3], orientation=v[at + 3 : at + 7], tracked=tracked)


def decode_sample(raw: bytes) -> SampleRecord:
    """The inverse of :func:`encode_sample`; the arrays are read-only views of one copy of ``raw``'s doubles.

    Raises:
        ValueError: not a sample record (wrong size, unknown protocol or mood).
    """
    if len(raw) != SAMPLE.size:
        raise ValueError(f"a sample record is {SAMPLE.size} bytes, got {len(raw)}")
    receive_ns, seq, sent_ns, index, gap_ns, flags, protocol, mood, tracked = _HEADER.unpack_from(raw)
    if protocol >= len(_PROTOCOLS) or (mood != _NO_MOOD and mood >= len(MOODS)):
        raise ValueError(f"unknown protocol {protocol} or mood {mood}")
    v = np.frombuffer(raw, dtype="<f8", count=43, offset=_HEADER.size)  # read-only: it views bytes
    hands: list[ControllerInput | None] = []
    for bit, tbit, at in ((_F_LEFT, 1, 7), (_F_RIGHT, 2, 16)):
        if flags & bit:
            pose = _decode_pose(v, at, bool(tracked >> tbit & 1))
            hands.append(ControllerInput(pose, trigger=float(v[at + 7]), grip=float(v[at + 8])))
        else:
            hands.append(None)
    sample = OperatorSample(
        receive_ns=receive_ns,
        protocol="v1" if protocol == 1 else "legacy",
        seq=seq,
        sent_ns=sent_ns if flags & _F_SENT else None,
        head=_decode_pose(v, 0, bool(tracked & 1)),
        left=hands[0],
        right=hands[1],
        face=dict(zip(BLEND_SHAPES, v[25:32].tolist(), strict=True)) if flags & _F_FACE else {},
        gaze=v[32:36] if flags & _F_GAZE else None,
        mood=None if mood == _NO_MOOD else MOODS[mood],
        target_object=_decode_pose(v, 36, bool(tracked >> 3 & 1)) if flags & _F_TARGET else None,
        recentre=bool(flags & _F_RECENTRE),
    )
    return SampleRecord(sample, index, gap_ns if flags & _F_GAP else None)


# --- events -------------------------------------------------------------------------------------

_EVENT_KINDS = ("connected", "disconnected", "episode_start", "episode_stop", "recentre")


def encode_event(event: OperatorEvent, max_bytes: int) -> bytes:
    """JSON of ``event``; a detail too long for a ring record is cut (it is a peer's name or a close reason)."""
    fields = {"kind": event.kind, "t": event.receive_ns, "p": event.protocol, "c": event.connection, "m": event.mood, "d": event.detail}
    raw = json.dumps(fields, separators=(",", ":")).encode()
    while len(raw) > max_bytes and fields["d"]:
        fields["d"] = str(fields["d"])[: max(0, len(str(fields["d"])) - (len(raw) - max_bytes) - 4)]
        raw = json.dumps(fields, separators=(",", ":")).encode()
    return raw


def decode_event(raw: bytes) -> OperatorEvent:
    """The inverse of :func:`encode_event`.

    Raises:
        ValueError: not an event.
    """
    obj = json.loads(raw)
    if not isinstance(obj, dict) or obj.get("kind") not in _EVENT_KINDS or obj.get("p") not in _PROTOCOLS:
        raise ValueError("not an operator event")
    t, c, m, d = obj.get("t"), obj.get("c"), obj.get("m"), obj.get("d", "")
    if not isinstance(t, int) or not isinstance(c, int) or not (m is None or m in MOODS) or not isinstance(d, str):
        raise ValueError("not an operator event")
    return OperatorEvent(obj["kind"], t, obj["p"], c, m, d)


# --- the link's configuration (the child's environment) -----------------------------------------

_PLAIN_FIELDS = (
    "host",
    "port",
    "token",
    "allow_legacy",
    "max_message_bytes",
    "status_hz",
    "hello_timeout_s",
    "event_capacity",
    "allowed_origins",
    "ping_interval_s",
    "ping_timeout_s",
    "write_timeout_s",
    "close_timeout_s",
    "stop_timeout_s",
    "log_interval_s",
)


def config_to_json(config: OperatorLinkConfig) -> str:
    """The configuration a link process serves, as JSON.

    Raises:
        ValueError: it has a TLS context or an HTTP hook (the WebXR page): those do not cross a process boundary.
    """
    if config.ssl_context is not None or config.process_request is not None:
        raise ValueError("the link process serves plain ws:// without an HTTP hook (the WebXR page's TLS and files stay in-process)")
    fields = {name: getattr(config, name) for name in _PLAIN_FIELDS}
    if fields["allowed_origins"] is not None:
        fields["allowed_origins"] = list(fields["allowed_origins"])
    return json.dumps(fields)


def config_from_json(text: str) -> OperatorLinkConfig:
    """The inverse of :func:`config_to_json`.

    Raises:
        ValueError: not JSON, unknown fields, or values :class:`OperatorLinkConfig` refuses.
    """
    obj = json.loads(text)
    if not isinstance(obj, dict) or not set(obj) <= set(_PLAIN_FIELDS):
        raise ValueError(f"a link configuration is an object with some of {_PLAIN_FIELDS}")
    if isinstance(obj.get("allowed_origins"), list):
        obj["allowed_origins"] = tuple(obj["allowed_origins"])
    try:
        return OperatorLinkConfig(**obj)
    except TypeError as exc:
        raise ValueError(str(exc)) from exc
