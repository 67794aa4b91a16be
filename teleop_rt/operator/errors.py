"""Why a headset message was rejected: one exception, a fixed vocabulary of reasons.

The reason strings are stable: the server counts rejections under them
(:meth:`~teleop_rt.operator.server.OperatorLinkServer.stats`), sends them to
v1 clients in ``{"type": "error", "reason": ...}`` and documents them in
``docs/operator_link.md``. The free-text ``detail`` is for humans only.
"""

from __future__ import annotations

# Per-message rejections (the connection stays open).
MALFORMED_JSON = "malformed json"  # not JSON, invalid UTF-8, too deeply nested
NON_FINITE = "non-finite number"  # NaN, Infinity, -Infinity, or a float literal that overflows (1e999)
DUPLICATE_KEY = "duplicate key"  # the same key twice in one object
WRONG_TYPE = "wrong type"
MISSING_FIELD = "missing field"
UNKNOWN_FIELD = "unknown field"  # v1 only: the legacy reader ignores unknown keys
OUT_OF_RANGE = "out of range"
INVALID_VALUE = "invalid value"  # enum / length violations other than the ones below
UNKNOWN_MOOD = "unknown mood"
UNKNOWN_TYPE = "unknown message type"
QUATERNION_NORM = "quaternion norm"  # norm not within 0.1 of 1
SEQ_NOT_INCREASING = "seq not increasing"
BINARY_MESSAGE = "binary message"  # v1 clients send text only
UNEXPECTED_HELLO = "unexpected hello"  # a second hello on an identified v1 connection
INACTIVE_CONNECTION = "replaced connection"  # arrived on a connection a newer operator replaced
SCHEMA_VIOLATION = "schema violation"  # any other schema keyword

# Connection-level (websockets closes the connection itself).
OVERSIZED = "oversized"  # > max_message_bytes: websockets closes with 1009
INVALID_UTF8 = "invalid utf-8"  # text frame that is not UTF-8: websockets closes with 1007
PROTOCOL_ERROR = "protocol error"  # any other WebSocket protocol violation
STALLED = "stalled peer"  # a peer that stopped reading: a send waited over write_timeout_s; the connection is dropped

# Refusals at the start of a connection (closed with 1008, policy violation).
NO_HELLO = "no hello"  # first message is neither a v1 hello nor the legacy app's, or none in time
BAD_TOKEN = "bad token"
NO_TOKEN_CONFIGURED = "no token configured"  # v1 hello while the server has no token: v1 is off
UNSUPPORTED_VERSION = "unsupported version"
LEGACY_DISABLED = "legacy protocol disabled"
OPERATOR_ACTIVE = "authenticated operator active"  # a token-less legacy peer while a v1 operator is connected: never replaces it


class RejectedMessage(Exception):
    """A headset message that must not reach the control loop.

    Attributes:
        reason: one of the module's reason strings (stable, counted).
        detail: human-readable specifics (field path, value), at most 200 characters.
    """

    def __init__(self, reason: str, detail: str = "") -> None:
        detail = detail if len(detail) <= 200 else detail[:197] + "..."
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail
