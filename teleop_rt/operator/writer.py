"""A client's writer: its pending messages, newest wins per kind, status throttled to ``status_hz``.

Each identified connection has one slot per outbound kind (:data:`KINDS`) and
one writer task that drains them in kind order. A client that reads slowly, or not at all, gets only the
newest message of each kind, never a growing queue; a send that waits longer than ``write_timeout_s``
(the peer's TCP window is full) drops the connection: a close handshake would wait behind the same buffer.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable

from websockets.exceptions import ConnectionClosed

from teleop_rt.operator.connection import Client, Payload

#: Outbound kinds, in the order a writer sends what is pending.
KINDS = ("reply", "robot", "robot_head", "status", "binary")


def put(client: Client, kind: str, payload: Payload) -> bool:
    """Put ``payload`` in the client's slot for ``kind`` and wake its writer; True when it replaced a pending one."""
    superseded = kind in client.slots
    client.slots[kind] = payload
    client.wake.set()
    return superseded


def take(client: Client, now_ns: int, status_hz: float) -> tuple[str | None, Payload | None, float | None]:
    """The next (kind, payload) to send, or (None, None, seconds until a throttled status is due or None)."""
    due_s: float | None = None
    for kind in KINDS:
        if kind not in client.slots:
            continue
        if kind == "status" and status_hz > 0 and client.last_status_ns is not None:
            wait_ns = client.last_status_ns + int(1e9 / status_hz) - now_ns
            if wait_ns > 0:
                due_s = wait_ns / 1e9
                continue
        payload = client.slots.pop(kind)
        if kind == "status":
            client.last_status_ns = now_ns
        return kind, payload, None
    return None, None, due_s


async def write_loop(client: Client, status_hz: float, write_timeout_s: float, on_sent: Callable[[str], None]) -> None:
    """Send what is pending until the connection closes or stalls (then ``client.stalled`` is set and the socket aborted).

    ``on_sent(kind)`` after each message written to the socket.
    """
    try:
        while True:
            client.wake.clear()
            while True:
                kind, payload, due_s = take(client, time.monotonic_ns(), status_hz)
                if kind is None or payload is None:
                    break
                message = payload() if callable(payload) else payload
                try:
                    await asyncio.wait_for(client.ws.send(message), timeout=write_timeout_s)
                except TimeoutError:  # the peer stopped reading: drop it
                    client.stalled = True
                    if client.ws.transport is not None:
                        client.ws.transport.abort()
                    return
                on_sent(kind)
            if due_s is None:
                await client.wake.wait()
            else:
                try:
                    await asyncio.wait_for(client.wake.wait(), timeout=due_s)
                except TimeoutError:
                    pass
    except ConnectionClosed:
        return
