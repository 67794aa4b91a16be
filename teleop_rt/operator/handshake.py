"""The first message of a connection: which protocol it speaks, whether it may (the token), or why not.

A v1 ``hello`` with the configured token, or (only with ``allow_legacy``) the legacy app's greeting or one
of its frames; anything else is refused with a reason of :mod:`teleop_rt.operator.errors`. The decision
(:func:`identify`) is pure; :func:`refuse` says it to the peer and closes with 1008 (policy violation).
"""

from __future__ import annotations

import hmac
import json
from dataclasses import dataclass
from typing import Any

from websockets.asyncio.server import ServerConnection
from websockets.exceptions import ConnectionClosed
from websockets.frames import CloseCode

import teleop_rt
from teleop_rt.operator import errors as R
from teleop_rt.operator.errors import RejectedMessage
from teleop_rt.operator.events import LinkProtocol
from teleop_rt.operator.legacy import is_legacy_control_text
from teleop_rt.operator.v1 import PROTOCOL_VERSION, Hello, parse_v1
from teleop_rt.operator.wire import decode_json


@dataclass(frozen=True)
class Identified:
    """The connection may start a session: its protocol and the name the client gave."""

    protocol: LinkProtocol
    name: str


@dataclass(frozen=True)
class Refusal:
    """The connection is refused: answered in ``protocol``'s form (None: JSON, the peer said nothing usable)."""

    protocol: LinkProtocol | None
    reason: str
    detail: str


def token_matches(given: str, expected: str) -> bool:
    """Constant-time comparison (the time taken does not tell how much of a guess was right)."""
    return hmac.compare_digest(given.encode("utf-8"), expected.encode("utf-8"))


def identify(first: str | bytes, receive_ns: int, token: str | None, allow_legacy: bool) -> Identified | Refusal:
    """Decide the protocol from the first message of a connection."""
    legacy_first = is_legacy_control_text(first)
    obj: Any = None
    if not legacy_first:
        try:
            obj = decode_json(first)
        except RejectedMessage as exc:
            return Refusal(None, R.NO_HELLO, f"first message is not a hello ({exc})")
    if legacy_first or (isinstance(obj, dict) and "type" not in obj):
        if not allow_legacy:
            return Refusal("legacy", R.LEGACY_DISABLED, "the token-less app protocol is disabled on this server; use protocol v1")
        return Identified("legacy", "legacy app")
    if not (isinstance(obj, dict) and obj.get("type") == "hello"):
        return Refusal("v1", R.NO_HELLO, 'the first message must be {"type": "hello", "version": 1, "token": ...}')
    if isinstance(first, bytes):
        return Refusal("v1", R.BINARY_MESSAGE, "v1 messages are text")
    try:
        hello = parse_v1(obj, receive_ns)
    except RejectedMessage as exc:
        return Refusal("v1", exc.reason, exc.detail)
    if not isinstance(hello, Hello):  # the schema admits only a hello for type "hello"; refuse rather than trust it
        return Refusal("v1", R.NO_HELLO, 'the first message must be {"type": "hello", "version": 1, "token": ...}')
    if token is None:
        return Refusal("v1", R.NO_TOKEN_CONFIGURED, "this server has no token configured")
    if not token_matches(hello.token, token):
        return Refusal("v1", R.BAD_TOKEN, "token does not match")
    return Identified("v1", hello.client)


def to_json(obj: Any) -> str:
    """Compact, strict JSON (NaN and inf refused with ValueError): every text the link sends."""
    return json.dumps(obj, allow_nan=False, separators=(",", ":"))


def welcome(connection: int, max_message_bytes: int) -> str:
    """The v1 ``welcome``: the first thing an identified v1 client receives."""
    return to_json(
        {
            "type": "welcome",
            "version": PROTOCOL_VERSION,
            "server": f"teleop-rt {teleop_rt.__version__}",
            "connection": connection,
            "max_message_bytes": max_message_bytes,
        }
    )


def error_message(reason: str, detail: str) -> str:
    """The v1 ``error`` message."""
    return to_json({"type": "error", "reason": reason, "detail": detail})


async def refuse(ws: ServerConnection, refusal: Refusal) -> None:
    """Tell the peer why (a text for the legacy app, a v1 error otherwise) and close with 1008."""
    try:
        if refusal.protocol == "legacy":
            await ws.send(f"error: {refusal.reason}: {refusal.detail}")
        else:
            await ws.send(error_message(refusal.reason, refusal.detail))
        await ws.close(CloseCode.POLICY_VIOLATION, refusal.reason)
    except ConnectionClosed:
        pass
