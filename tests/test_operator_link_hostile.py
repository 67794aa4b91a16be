"""The operator link against hostile peers, over real WebSocket connections (and a raw socket that never reads).

Each test fails on the link before issue 15: a lone surrogate crashed the
handler (1011, uncounted); a token-less peer kicked the authenticated
operator; a peer that stopped reading was never dropped; rejection counts
never reached the operator. Deadlines only guard against hanging.
"""

from __future__ import annotations

import base64
import json
import os
import socket
import struct
from collections.abc import Callable
from typing import Any

import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from teleop_rt.operator import OperatorLinkServer
from tests.helpers import DEADLINE_S, Q_ID, client, expect_closed, recv_json, send_and_wait_v1, v1_hello, v1_sample, wait_for

TOKEN = "hostile-test-token-0123"


def sample(seq: int, **overrides: Any) -> str:
    return json.dumps(v1_sample(seq, **overrides))


def test_a_lone_surrogate_is_rejected_with_a_reason_and_counted(make_server: Callable[..., OperatorLinkServer]) -> None:
    server = make_server()
    with client(server) as ws:  # in the token of a hello: refused (1008), not a crash of the handler (1011)
        ws.send(json.dumps({"type": "hello", "version": 1, "token": "\ud800", "client": "x"}))  # json.dumps escapes it: "\ud800"
        error = recv_json(ws)
        assert error["type"] == "error" and "lone surrogate" in error["detail"], error
        closed = expect_closed(ws)
    assert closed.rcvd is not None and closed.rcvd.code == 1008
    assert server.stats().rejected[error["reason"]] == 1
    with client(server) as ws:  # in a sample of an authenticated operator: rejected, the connection stays
        v1_hello(ws, TOKEN)
        ws.send(sample(1, mood="\udfff"))
        error = recv_json(ws)
        assert (error["type"], error["reason"]) == ("error", "malformed json") and "lone surrogate" in error["detail"]
        ws.send(json.dumps({"type": "episode", "action": "start", "mood": "happy", "\ud800": 1}))  # in a key
        assert recv_json(ws)["reason"] == "malformed json"
        send_and_wait_v1(server, ws, 2)
        ws.send(sample(3, client="\ud83d\ude00"))
        assert recv_json(ws)["reason"] == "unknown field"  # a surrogate *pair* is Unicode: it parses, the schema judges
    assert server.stats().rejected["malformed json"] == 2


def test_a_token_less_peer_never_replaces_the_authenticated_operator(make_server: Callable[..., OperatorLinkServer]) -> None:
    server = make_server(allow_legacy=True)
    with client(server) as operator:
        number = v1_hello(operator, TOKEN)["connection"]
        send_and_wait_v1(server, operator, 1)
        for first in ("{}", json.dumps({"Head": {"rotation": dict(Q_ID)}, "ActionName": "angry"}), "Hello from Unity!"):
            with client(server) as intruder:
                intruder.send(first)
                text = intruder.recv(timeout=DEADLINE_S)
                assert isinstance(text, str) and text.startswith("error: authenticated operator active"), text
                closed = expect_closed(intruder)
                assert closed.rcvd is not None and closed.rcvd.code == 1008
            assert server.latest().protocol == "v1" and server.latest().seq == 1  # the intruder's frame never reached the loop
        send_and_wait_v1(server, operator, 2)  # the operator was never kicked
        assert server.active_protocol == "v1"
        events = server.poll_events()
        assert [(e.kind, e.connection) for e in events] == [("connected", number)]
    assert server.stats().rejected["authenticated operator active"] == 3
    # Once the operator has gone, the authors' app may connect.
    wait_for(lambda: server.active_protocol is None, DEADLINE_S, "the operator's disconnect")
    with client(server) as app:
        app.send(json.dumps({"Head": {"rotation": dict(Q_ID)}, "ActionName": "calm"}))
        wait_for(lambda: server.latest().protocol == "legacy", DEADLINE_S, "the legacy frame")


def _raw_ws_that_never_reads(port: int) -> socket.socket:
    """A real WebSocket client on a raw socket: handshake, hello, then it never reads again."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # a small window: the server's buffer fills soon
    sock.connect(("127.0.0.1", port))
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall(
        f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n".encode()
    )
    response = b""
    while b"\r\n\r\n" not in response:
        chunk = sock.recv(1)
        assert chunk, "handshake refused"
        response += chunk
    assert response.startswith(b"HTTP/1.1 101"), response
    payload = json.dumps({"type": "hello", "version": 1, "token": TOKEN, "client": "never-reads"}).encode()
    mask = os.urandom(4)
    header = bytes([0x81, 0x80 | 126]) + struct.pack("!H", len(payload)) if len(payload) >= 126 else bytes([0x81, 0x80 | len(payload)])
    sock.sendall(header + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload)))
    return sock


def test_a_peer_that_stops_reading_is_dropped(make_server: Callable[..., OperatorLinkServer]) -> None:
    server = make_server(write_timeout_s=1.0, ping_interval_s=0.5, ping_timeout_s=0.5)
    sock = _raw_ws_that_never_reads(server.port)
    try:
        wait_for(lambda: server.active_protocol == "v1", DEADLINE_S, "the stalled peer's session")
        events: list[Any] = []

        def flood_until_dropped() -> bool:
            server.send_binary(b"\x00" * 60_000)  # video frames it never reads
            events.extend(server.poll_events())
            return any(e.kind == "disconnected" for e in events)

        wait_for(flood_until_dropped, DEADLINE_S, "the stalled peer to be dropped")
    finally:
        sock.close()
    assert [e.detail for e in events if e.kind == "disconnected"] == ["stalled peer"]
    assert server.stats().rejected["stalled peer"] == 1 and server.active_protocol is None
    with client(server) as ws:  # the link serves the next operator
        v1_hello(ws, TOKEN)
        send_and_wait_v1(server, ws, 1)


def test_the_status_message_carries_the_rejection_counts(make_server: Callable[..., OperatorLinkServer]) -> None:
    server = make_server()
    with client(server) as bad:
        bad.send(json.dumps({"type": "hello", "version": 1, "token": "wrong"}))
        expect_closed(bad)
    with client(server) as ws:
        v1_hello(ws, TOKEN)
        ws.send("{")
        assert recv_json(ws)["reason"] == "malformed json"
        wait_for(lambda: server.publish_status({"mode": "test"}), DEADLINE_S, "a v1 operator to publish to")
        status = recv_json(ws)
    assert status["type"] == "status" and status["mode"] == "test"
    assert status["link_rejections"] == {"total": 2, "by_reason": {"bad token": 1, "malformed json": 1}}


@pytest.mark.parametrize("link", ["in-process", "process"])
def test_serve_prints_rejection_summaries_and_stops_on_sigint_under_load(tmp_path: Any, link: str) -> None:
    """``serve``: a summary line when rejections change; SIGINT with a flooding operator and a peer that never reads.

    Also with the link in its own process (``--link-process``): one SIGINT stops both, and no child outlives serve."""
    import re
    import signal
    import subprocess
    import sys
    import threading
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=str(repo), LP_NUM_THREADS="1", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "teleop_rt",
            "serve",
            "--port",
            "0",
            "--token",
            TOKEN,
            "--allow-legacy",
            "--no-realtime",
            "--record",
            str(tmp_path / "ds"),
            "--mood",
            "calm",
            "--link-process" if link == "process" else "--no-link-process",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
        cwd=repo,
    )
    lines: list[str] = []
    reader = threading.Thread(target=lambda: [lines.append(line.rstrip()) for line in proc.stdout], daemon=True)  # type: ignore[union-attr]
    reader.start()
    stalled = None
    try:
        serving = wait_for(lambda: next((ln for ln in lines if "serving on ws://" in ln), None), 300, "serve to listen")
        port = int(re.search(r":(\d+) with the", serving).group(1))  # type: ignore[union-attr]
        for _ in range(2):
            with connect(f"ws://127.0.0.1:{port}", open_timeout=DEADLINE_S) as bad:
                bad.send(json.dumps({"type": "hello", "version": 1, "token": "wrong"}))
                expect_closed(bad)
        wait_for(
            lambda: any(ln.startswith("teleop-rt: link:") and "rejected 2 (bad token 2)" in ln for ln in lines), 120, "the summary line"
        )
        stalled = _raw_ws_that_never_reads(port)  # the active operator now: status and video pile up towards it
        with connect(f"ws://127.0.0.1:{port}", open_timeout=DEADLINE_S) as flood:  # a legacy flood, refused while v1 is active
            for k in range(200):
                try:
                    flood.send(json.dumps({"Head": {"rotation": dict(Q_ID)}, "ActionName": "calm", "k": k}))
                except ConnectionClosed:
                    break
        out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(proc.pid)], capture_output=True, text=True).stdout
        children = [int(x) for x in out.split()]
        commands = [Path(f"/proc/{c}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace") for c in children]
        assert any("teleop_rt.link_process" in c for c in commands) == (link == "process"), commands
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=300)  # hang guard only; the stop itself is bounded by teleop_rt.shutdown
        assert wait_for(lambda: not [c for c in children if Path(f"/proc/{c}").exists()], 60, "serve's children to be gone")
    finally:
        if stalled is not None:
            stalled.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    reader.join(10)
    text = "\n".join(lines)
    assert rc == 0, text[-3000:]
    assert "teleop-rt: stopped;" in text and "Traceback" not in text, text[-3000:]
    final = [ln for ln in lines if ln.startswith("teleop-rt: link:")][-1]
    assert "bad token 2" in final and "authenticated operator active 1" in final, final
