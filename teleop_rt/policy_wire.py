"""The Zenoh keys and messages between the runtime and its inference process (docs/policy.md, "Autonomous mode").

Both ends (:mod:`teleop_rt.policy_process`, the child; :mod:`teleop_rt.policy_link`, the runtime's side) use these
definitions. Keys, under ``prefix`` (default ``teleop/policy``):

- ``<prefix>/request``: runtime -> inference process, a :class:`ChunkRequest` (binary): the observation history
  (the newest ``observation.state`` / ``observation.target_pose`` rows), the mood, the step's stamp and an id;
- ``<prefix>/chunk``: inference process -> runtime, a :class:`ChunkReply` (binary): the ``Tp`` x 38 action chunk
  predicted for a request, echoing its id, mood and stamp;
- ``<prefix>/status``: inference process -> runtime, JSON a few times a second (:func:`decode_status`): the
  checkpoint's chunking (``horizon``, ``n_action_steps``, ``history``), counters and the chunk time; it is also the
  child's heartbeat.

Binary messages are little-endian, start with a 4-byte magic and a version byte, and are checked completely before
anything is used: size, magic, version, mood index, shape (rows and width exactly as the header says and within the
bounds below), every value finite and within :data:`MAX_ABS`. A refused message raises :class:`PolicyWireError`
(a ``ValueError``); the receiver counts it and keeps what it had.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from drivers.protocol import check_plain_key
from policy.dataset.features import MOODS

DEFAULT_PREFIX = "teleop/policy"
VERSION = 1
STATE_WIDTH = 32  # observation.state
TARGET_WIDTH = 7  # observation.target_pose
ACTION_WIDTH = 38  # policy.flow.data.ACTION_DIM
MAX_HISTORY = 64  # rows of a request
MAX_HORIZON = 128  # rows of a chunk
MAX_ABS = 100.0  # no action or observation value is this large (metres, 6D components, radians, eye parameters)
MAX_STATUS_BYTES = 8192

_REQ = struct.Struct("<4sBBHqI")  # magic, version, mood, rows, stamp_ns, request_id
_REP = struct.Struct("<4sBBHHIqf")  # magic, version, mood, rows, width, request_id, stamp_ns, chunk_ms
REQUEST_MAGIC = b"TPRQ"
CHUNK_MAGIC = b"TPCH"
MAX_REQUEST_BYTES = _REQ.size + MAX_HISTORY * (STATE_WIDTH + TARGET_WIDTH) * 8
MAX_CHUNK_BYTES = _REP.size + MAX_HORIZON * ACTION_WIDTH * 8


class PolicyWireError(ValueError):
    """A message that is not a valid one of its key (counted by the receiver, never used)."""


@dataclass(frozen=True)
class PolicyKeys:
    """The keys of one inference process."""

    prefix: str = DEFAULT_PREFIX

    def __post_init__(self) -> None:
        check_plain_key("prefix", self.prefix, "'teleop/policy'")

    @property
    def request(self) -> str:
        return f"{self.prefix}/request"

    @property
    def chunk(self) -> str:
        return f"{self.prefix}/chunk"

    @property
    def status(self) -> str:
        return f"{self.prefix}/status"


def _mood_index(mood: object) -> int:
    if not isinstance(mood, str) or mood not in MOODS:
        raise PolicyWireError(f"mood must be one of {', '.join(MOODS)}, got {mood!r}")
    return MOODS.index(mood)


def _finite_block(name: str, values: NDArray[np.float64]) -> None:
    if not np.all(np.isfinite(values)):
        raise PolicyWireError(f"{name}: NaN or inf")
    if values.size and float(np.max(np.abs(values))) > MAX_ABS:
        raise PolicyWireError(f"{name}: a value beyond +-{MAX_ABS:g}")


def _header(raw: bytes, st: struct.Struct, magic: bytes, limit: int, what: str) -> tuple[Any, ...]:
    if not isinstance(raw, (bytes, bytearray, memoryview)):
        raise PolicyWireError(f"{what}: expected bytes, got {type(raw).__name__}")
    if len(raw) > limit:
        raise PolicyWireError(f"{what}: {len(raw)} bytes is over the {limit}-byte limit")
    if len(raw) < st.size:
        raise PolicyWireError(f"{what}: {len(raw)} bytes is shorter than its {st.size}-byte header")
    fields = st.unpack_from(raw)
    if fields[0] != magic:
        raise PolicyWireError(f"{what}: magic {fields[0]!r}, expected {magic!r}")
    if fields[1] != VERSION:
        raise PolicyWireError(f"{what}: version {fields[1]}, this end speaks {VERSION}")
    if fields[2] >= len(MOODS):
        raise PolicyWireError(f"{what}: mood index {fields[2]} is not one of the {len(MOODS)} moods")
    return fields


@dataclass(frozen=True)
class ChunkRequest:
    """Runtime -> inference process: predict a chunk for this history.

    Attributes:
        mood: one of the seven moods.
        state: (rows, 32) ``observation.state``, oldest first.
        target: (rows, 7) ``observation.target_pose``, oldest first.
        stamp_ns: the step's due time on the runtime's monotonic clock (echoed in the reply).
        request_id: increasing per request (echoed; the runtime uses only the reply to its newest request).
    """

    mood: str
    state: NDArray[np.float64]
    target: NDArray[np.float64]
    stamp_ns: int
    request_id: int

    @classmethod
    def of(cls, mood: str, state: ArrayLike, target: ArrayLike, stamp_ns: int, request_id: int) -> ChunkRequest:
        """From the runtime's values, the newest ``MAX_HISTORY`` rows. Raises PolicyWireError (bad mood, shape, values)."""
        s = np.atleast_2d(np.asarray(state, dtype=np.float64))[-MAX_HISTORY:]
        t = np.atleast_2d(np.asarray(target, dtype=np.float64))[-MAX_HISTORY:]
        if s.ndim != 2 or s.shape[1] != STATE_WIDTH or t.ndim != 2 or t.shape[1] != TARGET_WIDTH or len(s) != len(t) or not len(s):
            raise PolicyWireError(f"history must be (rows, {STATE_WIDTH}) and (rows, {TARGET_WIDTH}), got {s.shape} and {t.shape}")
        _mood_index(mood)
        _finite_block("state", s)
        _finite_block("target", t)
        return cls(mood, s, t, int(stamp_ns), int(request_id) & 0xFFFFFFFF)

    def encode(self) -> bytes:
        head = _REQ.pack(REQUEST_MAGIC, VERSION, _mood_index(self.mood), len(self.state), self.stamp_ns, self.request_id)
        return head + self.state.astype("<f8").tobytes() + self.target.astype("<f8").tobytes()

    @classmethod
    def decode(cls, raw: bytes) -> ChunkRequest:
        """Parse and check one request. Raises PolicyWireError."""
        _, _, mood, rows, stamp_ns, request_id = _header(raw, _REQ, REQUEST_MAGIC, MAX_REQUEST_BYTES, "request")
        if not 1 <= rows <= MAX_HISTORY:
            raise PolicyWireError(f"request: {rows} history rows, expected 1..{MAX_HISTORY}")
        n_state, n_target = rows * STATE_WIDTH, rows * TARGET_WIDTH
        if len(raw) != _REQ.size + 8 * (n_state + n_target):
            raise PolicyWireError(f"request: {len(raw)} bytes does not match {rows} rows of {STATE_WIDTH} + {TARGET_WIDTH} values")
        values = np.frombuffer(raw, dtype="<f8", offset=_REQ.size).astype(np.float64)
        state, target = values[:n_state].reshape(rows, STATE_WIDTH), values[n_state:].reshape(rows, TARGET_WIDTH)
        _finite_block("request state", state)
        _finite_block("request target", target)
        return cls(MOODS[mood], state, target, stamp_ns, request_id)


@dataclass(frozen=True)
class ChunkReply:
    """Inference process -> runtime: the chunk predicted for one request.

    Attributes:
        mood: the mood it was conditioned on (the request's).
        actions: (rows, 38) policy actions, 10 Hz, the first one aligned with the request's step.
        request_id, stamp_ns: the request's.
        chunk_ms: the sampling time in the child (informative).
    """

    mood: str
    actions: NDArray[np.float64]
    request_id: int
    stamp_ns: int
    chunk_ms: float = 0.0

    def encode(self) -> bytes:
        a = np.asarray(self.actions, dtype="<f8")
        head = _REP.pack(
            CHUNK_MAGIC, VERSION, _mood_index(self.mood), a.shape[0], a.shape[1], self.request_id, self.stamp_ns, self.chunk_ms
        )
        return head + a.tobytes()

    @classmethod
    def decode(cls, raw: bytes, rows: int | None = None) -> ChunkReply:
        """Parse and check one chunk; ``rows``: the horizon the runtime expects (None: any within bounds).

        Raises:
            PolicyWireError: oversized, short, wrong magic / version / mood, wrong shape, NaN / inf or huge values.
        """
        _, _, mood, n, width, request_id, stamp_ns, chunk_ms = _header(raw, _REP, CHUNK_MAGIC, MAX_CHUNK_BYTES, "chunk")
        if width != ACTION_WIDTH:
            raise PolicyWireError(f"chunk: {width} values a row, expected {ACTION_WIDTH}")
        if not 1 <= n <= MAX_HORIZON or (rows is not None and n != rows):
            raise PolicyWireError(f"chunk: {n} rows, expected {rows if rows is not None else f'1..{MAX_HORIZON}'}")
        if len(raw) != _REP.size + 8 * n * width:
            raise PolicyWireError(f"chunk: {len(raw)} bytes does not match {n} rows of {width} values")
        actions = np.frombuffer(raw, dtype="<f8", offset=_REP.size).astype(np.float64).reshape(n, width)
        _finite_block("chunk", actions)
        return cls(MOODS[mood], actions, request_id, stamp_ns, float(chunk_ms) if math.isfinite(chunk_ms) else 0.0)


@dataclass(frozen=True)
class PolicyShape:
    """The checkpoint's chunking, as the inference process reports it in its status."""

    horizon: int
    n_action_steps: int
    history: int


def decode_status(raw: bytes) -> tuple[PolicyShape, dict[str, Any]]:
    """One status message: its chunking and the whole object. Raises PolicyWireError."""
    if len(raw) > MAX_STATUS_BYTES:
        raise PolicyWireError(f"status: {len(raw)} bytes is over the {MAX_STATUS_BYTES}-byte limit")
    try:
        obj = json.loads(raw)
    except (UnicodeDecodeError, ValueError) as exc:
        raise PolicyWireError(f"status: not JSON: {exc}") from None
    if not isinstance(obj, dict) or obj.get("version") != VERSION:
        raise PolicyWireError(f"status: expected an object with version {VERSION}")
    vals = []
    for name, hi in (("horizon", MAX_HORIZON), ("n_action_steps", MAX_HORIZON), ("history", MAX_HISTORY)):
        v = obj.get(name)
        if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= hi:
            raise PolicyWireError(f"status: {name} must be an integer in [1, {hi}], got {v!r}")
        vals.append(v)
    shape = PolicyShape(*vals)
    if shape.n_action_steps > shape.horizon:
        raise PolicyWireError("status: n_action_steps exceeds the horizon")
    return shape, obj
