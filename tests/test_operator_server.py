"""Operator link server, over real WebSocket connections on 127.0.0.1 (ephemeral ports).

No mocks and no timing thresholds: where the server sends nothing back (the
legacy protocol), the tests wait for the effect (a counter, ``latest()``)
with a generous deadline that only guards against hanging.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from websockets.exceptions import InvalidStatus

from kinematics.rotations import quaternion_to_matrix
from teleop_rt.operator import OperatorLinkConfig, OperatorLinkServer, legacy_robot_frame
from teleop_rt.operator.wire import LEGACY_SCHEMA_FILE, V1_SCHEMA_FILE, CompiledSchema
from tests.helpers import (
    DEADLINE_S,
    Q_ID,
    client,
    expect_closed,
    face,
    legacy_frame,
    recv_json,
    send_and_wait_v1,
    v1_hello,
    v1_sample,
    wait_for,
)

TOKEN = "test-token-0123456789"
FACE = face(0.5)
SERVER_MESSAGE = CompiledSchema(V1_SCHEMA_FILE, "server_message")


# ---------------------------------------------------------------- legacy


def test_legacy_app_session(make_server: Callable[..., OperatorLinkServer]) -> None:
    server = make_server(allow_legacy=True)
    yaw = math.radians(40)
    head = {"x": 0.0, "y": math.sin(yaw / 2), "z": 0.0, "w": math.cos(yaw / 2)}  # Unity: turned to the right
    with client(server) as ws:
        ws.send("Hello from Unity!")
        ws.send("start_transmit")
        ws.send(
            json.dumps(
                legacy_frame(
                    Head={"rotation": head},
                    LeftHand={"position": {"x": 0.0, "y": 0.0, "z": 1.0}, "rotation": dict(Q_ID)},
                    ActionName="Happy",
                    FacialExpression={**FACE, "DimplerL": 0.9},
                )
            )
        )
        sample = wait_for(server.latest, DEADLINE_S, "the first legacy sample")
        ws.send(json.dumps(legacy_frame()))
        wait_for(lambda: server.latest() is not sample, DEADLINE_S, "the second legacy sample")
        ws.send("stop_transmit")
        events: list[Any] = []
        wait_for(lambda: events.extend(server.poll_events()) or any(e.kind == "episode_stop" for e in events), DEADLINE_S, "episode_stop")
    assert [e.kind for e in events] == ["connected", "episode_start", "episode_stop"]
    assert all(e.protocol == "legacy" for e in events)
    assert (events[1].mood, events[2].mood) == (None, "calm")  # the app's last ActionName before each
    assert (sample.protocol, sample.sent_ns) == ("legacy", None)
    assert server.latest() is not None and server.latest().seq == sample.seq + 1  # type: ignore[union-attr]
    forward = quaternion_to_matrix(sample.head.orientation) @ [1.0, 0.0, 0.0]
    assert np.allclose(forward, [math.cos(yaw), -math.sin(yaw), 0.0])  # robot looks toward -y
    assert sample.left is not None and np.allclose(sample.left.pose.position, [1.0, 0.0, 0.0])  # Unity z=1 -> robot x=1
    assert (sample.left.trigger, sample.left.grip, sample.left.pose.tracked, sample.head.tracked) == (0.0, 0.0, True, True)
    assert sample.target_object is not None and np.allclose(sample.target_object.position, [0.5, 0.0, 0.8])
    assert sample.face == {**FACE, "DimplerL": 0.9}
    assert sample.mood == "happy"
    wait_for(lambda: server.stats().accepted == 2, DEADLINE_S, "the accepted count")  # the link process: 0.1 s later


@pytest.mark.parametrize("first", ["Hello from Unity!", json.dumps(legacy_frame())])
def test_legacy_refused_unless_enabled(make_server: Callable[..., OperatorLinkServer], first: str) -> None:
    server = make_server()
    with client(server) as ws:
        ws.send(first)
        text = ws.recv(timeout=DEADLINE_S)
        assert isinstance(text, str) and text.startswith("error: legacy protocol disabled")
        closed = expect_closed(ws)
    assert closed.rcvd is not None and closed.rcvd.code == 1008 and closed.rcvd.reason == "legacy protocol disabled"
    wait_for(lambda: server.stats().rejected["legacy protocol disabled"] == 1, DEADLINE_S, "the rejection count")
    assert server.latest() is None


def test_legacy_autonomous_frames_reach_the_app(make_server: Callable[..., OperatorLinkServer]) -> None:
    server = make_server(allow_legacy=True)
    with client(server) as ws:
        ws.send("Hello from Unity!")
        wait_for(lambda: server.active_protocol == "legacy", DEADLINE_S, "the legacy session")
        frame = legacy_robot_frame(
            head_orientation=[0, 0, math.sin(0.2), math.cos(0.2)],
            left_hand=([0.4, 0.3, 0.9], [0, 0, 0, 1]),
            right_hand=([0.4, -0.3, 0.9], [0, 0, 0, 1]),
            face={"DimplerL": 0.4},
        )
        sent_from = threading.Thread(target=server.send_legacy_robot_frame, args=(frame,))
        sent_from.start()
        sent_from.join()
        received = json.loads(ws.recv(timeout=DEADLINE_S))
        assert server.publish_status({"mode": "auto"}) is False  # status is v1-only
        assert server.send_binary(b"jpeg") is False
    CompiledSchema(LEGACY_SCHEMA_FILE, "robot_frame").check(received)
    assert received == frame
    assert received["LeftHand"]["position"] == pytest.approx({"x": -0.3, "y": 0.9, "z": 0.4})


# ---------------------------------------------------------------- v1 session


@pytest.mark.parametrize(
    ("server_kwargs", "first", "reason"),
    [
        ({}, v1_sample(0), "no hello"),
        ({}, {"type": "hello", "version": 1, "token": "wrong-token"}, "bad token"),
        ({}, {"type": "hello", "version": 2, "token": TOKEN}, "unsupported version"),
        ({}, {"type": "hello", "version": 1}, "missing field"),
        ({"token": None}, {"type": "hello", "version": 1, "token": TOKEN}, "no token configured"),
        ({}, "not json at all", "no hello"),
    ],
)
def test_v1_without_a_valid_hello_is_refused(
    make_server: Callable[..., OperatorLinkServer], server_kwargs: dict[str, Any], first: Any, reason: str
) -> None:
    server = make_server(**server_kwargs)
    with client(server) as ws:
        ws.send(first if isinstance(first, str) else json.dumps(first))
        error = recv_json(ws)
        closed = expect_closed(ws)
    assert error["type"] == "error" and error["reason"] == reason
    assert closed.rcvd is not None and closed.rcvd.code == 1008 and closed.rcvd.reason == reason
    wait_for(lambda: server.stats().rejected[reason] == 1, DEADLINE_S, "the rejection count")
    assert server.latest() is None and server.stats().connections == 0


def test_v1_hello_timeout(make_server: Callable[..., OperatorLinkServer]) -> None:
    server = make_server(hello_timeout_s=0.2)
    with client(server) as ws:
        closed = expect_closed(ws)
    assert closed.rcvd is not None and closed.rcvd.code == 1008 and closed.rcvd.reason == "no hello"


def test_v1_session(make_server: Callable[..., OperatorLinkServer]) -> None:
    server = make_server()
    with client(server) as ws:
        welcome = v1_hello(ws, TOKEN)
        assert welcome["max_message_bytes"] == 65536
        ws.send(json.dumps({"type": "episode", "action": "start", "mood": "fear"}))
        controller = {
            "position": {"x": 0.3, "y": 1.0, "z": 0.4},
            "orientation": dict(Q_ID),
            "tracked": False,
            "trigger": 0.75,
            "grip": 0.25,
        }
        send_and_wait_v1(
            server, ws, 5, right=controller, buttons={"recentre": True}, mood="fear", face=FACE, gaze={"orientation": dict(Q_ID)}
        )
        first = server.latest()
        send_and_wait_v1(server, ws, 6, buttons={"recentre": True})  # still held: no second recentre event
        send_and_wait_v1(
            server,
            ws,
            9,
            buttons={"recentre": False},
            head={"position": {"x": 0.0, "y": 1.6, "z": 0.0}, "orientation": dict(Q_ID), "tracked": False},
        )
        ws.send(json.dumps({"type": "episode", "action": "stop"}))
        ws.send(json.dumps({"type": "ping", "t": 123456789}))
        before_ns = time.time_ns()
        pong = recv_json(ws)
        events = server.poll_events()
    assert first is not None and first.seq == 5 and first.sent_ns == 1_718_000_000_000_000_005 and first.recentre
    assert first.right is not None and (first.right.trigger, first.right.grip, first.right.pose.tracked) == (0.75, 0.25, False)
    assert np.allclose(first.right.pose.position, [0.4, -0.3, 1.0])
    assert first.left is None and first.mood == "fear" and first.face == FACE
    last = server.latest()
    assert last is not None and last.seq == 9 and not last.head.tracked and not last.recentre
    assert pong["type"] == "pong" and pong["t"] == 123456789
    assert pong["server_receive_ns"] <= pong["server_send_ns"] and pong["server_receive_ns"] >= before_ns - 60_000_000_000
    assert [(e.kind, e.mood) for e in events] == [
        ("connected", None),
        ("episode_start", "fear"),
        ("recentre", None),
        ("episode_stop", None),
    ]
    assert all(e.protocol == "v1" and e.connection == welcome["connection"] for e in events)
    wait_for(lambda: server.stats().accepted == 3, DEADLINE_S, "the accepted count")


def test_status_and_binary_reach_the_v1_client(make_server: Callable[..., OperatorLinkServer]) -> None:
    server = make_server()
    with client(server) as ws:
        v1_hello(ws, TOKEN)
        results: list[bool] = []
        publisher = threading.Thread(target=lambda: results.append(server.publish_status({"mode": "teleop", "latency_ms": 11.5})))
        publisher.start()
        publisher.join()
        status = recv_json(ws)
        assert server.send_binary(b"\x89PNG...")
        binary = ws.recv(timeout=DEADLINE_S)
        assert server.publish_status({"bad": float("nan")}) is False
        assert server.send_legacy_robot_frame({"Head": {}}) is False  # legacy-only
    assert results == [True]
    assert status == {"mode": "teleop", "latency_ms": 11.5, "link_rejections": {"total": 0, "by_reason": {}}, "type": "status"}
    assert binary == b"\x89PNG..."
    stats = wait_for(lambda: (st := server.stats()).sent["binary"] == 1 and st, DEADLINE_S, "the send counters")
    assert stats.unserialisable == 1 and stats.sent["status"] == 1


def test_a_client_that_does_not_read_gets_only_the_newest_status(make_server: Callable[..., OperatorLinkServer]) -> None:
    server = make_server(status_hz=0)  # unthrottled: only the socket's back-pressure holds the writer back
    padding = "x" * 16_000
    published = 0
    max_pending = max_buffer = 0
    with client(server, max_queue=2) as ws:  # reads nothing: websockets stops reading the socket too
        v1_hello(ws, TOKEN)

        def publish() -> None:
            nonlocal published, max_pending, max_buffer
            blocked_checks = 0
            while blocked_checks < 10:  # until the kernel buffers are full and the writer waits on the socket
                assert published < 100_000, "the socket never pushed back"
                assert server.publish_status({"i": published, "padding": padding})
                published += 1
                if published % 10 == 0:
                    for row in server.pending_outbound().values():
                        max_pending = max(max_pending, row["status"])
                        max_buffer = max(max_buffer, row["write_buffer_bytes"])
                        blocked_checks += row["write_buffer_bytes"] > 0
            for _ in range(1000):  # while it is stuck, a thousand more only replace each other
                assert server.publish_status({"i": published, "padding": padding})
                published += 1
            for row in server.pending_outbound().values():
                max_pending = max(max_pending, row["status"])

        publisher = threading.Thread(target=publish)
        publisher.start()
        publisher.join()
        received = 0
        while True:  # now read: what arrives ends with the newest status
            status = json.loads(ws.recv(timeout=DEADLINE_S))
            received += 1
            if status["i"] == published - 1:
                break
    stats = wait_for(lambda: (st := server.stats()).sent["status"] == received and st, DEADLINE_S, "the send counter")
    assert max_pending <= 1
    assert 0 < max_buffer <= 2**15 + 2 * (len(padding) + 100)  # websockets' write limit + about one message
    assert stats.superseded["status"] >= 1000 - 1
    assert stats.sent["status"] + stats.superseded["status"] == published
    assert received < published


def test_events_deque_is_bounded(make_server: Callable[..., OperatorLinkServer]) -> None:
    server = make_server(event_capacity=4)
    with client(server) as ws:
        v1_hello(ws, TOKEN)
        for _ in range(5):
            ws.send(json.dumps({"type": "episode", "action": "start"}))
            ws.send(json.dumps({"type": "episode", "action": "stop"}))
        ws.send(json.dumps({"type": "ping", "t": 0}))
        recv_json(ws)  # processed in order: all episodes are in
        events = server.poll_events()
    assert [e.kind for e in events] == ["episode_start", "episode_stop"] * 2
    wait_for(lambda: server.stats().events_dropped == 1 + 10 - 4, DEADLINE_S, "the dropped-events count")
    assert [e.kind for e in wait_for(server.poll_events, DEADLINE_S, "the disconnect")] == ["disconnected"]


def test_the_newest_operator_wins(make_server: Callable[..., OperatorLinkServer]) -> None:
    server = make_server(allow_legacy=True)
    events: list[Any] = []
    with client(server) as first, client(server) as second:
        one = v1_hello(first, TOKEN)["connection"]
        send_and_wait_v1(server, first, 1)
        two = v1_hello(second, TOKEN)["connection"]
        closed = expect_closed(first)
        send_and_wait_v1(server, second, 1)  # seq restarts: it is per connection
        wait_for(
            lambda: events.extend(server.poll_events()) or any(e.kind == "disconnected" for e in events),
            DEADLINE_S,
            "the replaced session's end",
        )
    assert closed.rcvd is not None and closed.rcvd.code == 4001
    assert [(e.kind, e.connection) for e in events] == [("connected", one), ("connected", two), ("disconnected", one)]
    assert events[-1].detail == "replaced"
    wait_for(lambda: (st := server.stats()).connections == 2 and st.accepted == 2, DEADLINE_S, "the counts")


def test_browser_origins_are_refused(make_server: Callable[..., OperatorLinkServer]) -> None:
    server = make_server(allow_legacy=True)
    with pytest.raises(InvalidStatus) as info:
        client(server, origin="http://attacker.example")  # type: ignore[arg-type]
    assert info.value.response.status_code == 403


# ---------------------------------------------------------------- bad input


def _bad_messages() -> list[tuple[str, str | bytes]]:
    def with_head(position: dict[str, Any] | None = None, orientation: dict[str, Any] | None = None) -> str:
        head = {"position": position or {"x": 0.0, "y": 1.6, "z": 0.0}, "orientation": orientation or dict(Q_ID), "tracked": True}
        return json.dumps(v1_sample(100, head=head))

    return [
        ("malformed json", '{"type": "sample", "seq": '),
        ("malformed json", "{" + " " * 60_000),  # within 64 KiB but malformed: the connection stays
        ("non-finite number", with_head().replace('"x": 0.0', '"x": NaN', 1)),
        ("non-finite number", with_head().replace('"x": 0.0', '"x": Infinity', 1)),
        ("non-finite number", with_head().replace('"x": 0.0', '"x": -Infinity', 1)),
        ("wrong type", json.dumps({**v1_sample(100), "seq": "100"})),
        ("missing field", json.dumps({k: v for k, v in v1_sample(100).items() if k != "head"})),
        ("out of range", with_head(position={"x": 1e9, "y": 0.0, "z": 0.0})),
        ("out of range", with_head(orientation={"x": 1.5, "y": 1.5, "z": 1.5, "w": 1.5})),  # norm 3
        ("quaternion norm", with_head(orientation={"x": 1.0, "y": 1.0, "z": 1.0, "w": 0.0})),
        ("unknown mood", json.dumps(v1_sample(100, mood="euphoric"))),
        ("unknown field", json.dumps(v1_sample(100, teleport=True))),
        ("duplicate key", json.dumps(v1_sample(100)).replace('"seq": 100', '"seq": 100, "seq": 101')),
        ("seq not increasing", json.dumps(v1_sample(1))),
        ("binary message", json.dumps(v1_sample(100)).encode()),
        ("unexpected hello", json.dumps({"type": "hello", "version": 1, "token": TOKEN})),
    ]


def test_v1_bad_input_is_rejected_and_the_connection_keeps_working(make_server: Callable[..., OperatorLinkServer]) -> None:
    server = make_server()
    bad = _bad_messages()
    with client(server) as ws:
        v1_hello(ws, TOKEN)
        send_and_wait_v1(server, ws, 1)
        good = server.latest()
        for i, (reason, message) in enumerate(bad):
            ws.send(message)
            error = recv_json(ws)
            assert (error["type"], error["reason"]) == ("error", reason), message[:80]
            assert server.latest() is good
            # through the link process the counters arrive with its next stats slot (at most 0.1 s later)
            count = sum(1 for r, _ in bad[: i + 1] if r == reason)
            wait_for(lambda: server.stats().rejected[reason] == count, DEADLINE_S, reason)  # noqa: B023
        send_and_wait_v1(server, ws, 2)  # the same connection still works
    stats = wait_for(lambda: (st := server.stats()).accepted == 2 and st, DEADLINE_S, "the accepted count")
    assert sum(stats.rejected.values()) == len(bad)


def test_legacy_bad_input_is_rejected_and_the_connection_keeps_working(make_server: Callable[..., OperatorLinkServer]) -> None:
    server = make_server(allow_legacy=True)
    zero_q = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 0.0}
    bad = [
        ("malformed json", "{not json"),
        ("malformed json", "start transmitting"),
        ("non-finite number", json.dumps(legacy_frame()).replace('"x": 0.0', '"x": NaN', 1)),
        ("non-finite number", json.dumps(legacy_frame()).replace('"x": 0.0', '"x": Infinity', 1)),
        ("wrong type", json.dumps(legacy_frame(Head={"rotation": "forward"}))),
        ("missing field", json.dumps(legacy_frame(LeftHand={"rotation": dict(Q_ID)}))),
        ("out of range", json.dumps(legacy_frame(RightHand={"position": {"x": 1e9, "y": 0.0, "z": 0.0}, "rotation": dict(Q_ID)}))),
        ("out of range", json.dumps(legacy_frame(Head={"rotation": {"x": 1.5, "y": 1.5, "z": 1.5, "w": 1.5}}))),
        ("quaternion norm", json.dumps(legacy_frame(Eye={"rotation": zero_q}))),
        ("unknown mood", json.dumps(legacy_frame(ActionName="ecstatic"))),
    ]
    with client(server) as ws:
        ws.send("Hello from Unity!")
        ws.send(json.dumps(legacy_frame()))
        good = wait_for(server.latest, DEADLINE_S, "a good legacy frame")
        for i, (reason, message) in enumerate(bad):
            ws.send(message)
            wait_for(lambda: server.stats().rejected[reason] == sum(1 for r, _ in bad[: i + 1] if r == reason), DEADLINE_S, reason)  # noqa: B023
            assert server.latest() is good
        ws.send(json.dumps(legacy_frame(ActionName="sad")))
        wait_for(lambda: server.latest() is not good, DEADLINE_S, "a good frame after the bad ones")
    sample = server.latest()
    assert sample is not None and sample.mood == "sad" and sample.seq == good.seq + 1
    assert sum(server.stats().rejected.values()) == len(bad)


@pytest.mark.parametrize("protocol", ["v1", "legacy"])
def test_oversized_message_closes_that_connection_only(make_server: Callable[..., OperatorLinkServer], protocol: str) -> None:
    server = make_server(allow_legacy=True)
    with client(server) as ws:
        if protocol == "v1":
            v1_hello(ws, TOKEN)
            send_and_wait_v1(server, ws, 1)
        else:
            ws.send(json.dumps(legacy_frame()))
            wait_for(server.latest, DEADLINE_S, "a legacy sample")
        good = server.latest()
        ws.send(json.dumps({"type": "sample", "padding": "x" * 70_000}))
        closed = expect_closed(ws)
    assert closed.rcvd is not None and closed.rcvd.code == 1009
    wait_for(lambda: server.stats().rejected["oversized"] == 1, DEADLINE_S, "the oversize count")
    assert server.latest() is good
    with client(server) as ws:  # the server keeps working
        v1_hello(ws, TOKEN)
        send_and_wait_v1(server, ws, 7)


# ---------------------------------------------------------------- lifecycle


def test_clean_shutdown_frees_the_port() -> None:
    before = set(threading.enumerate())
    server = OperatorLinkServer(OperatorLinkConfig(port=0, token=TOKEN))
    with server:
        port = server.port
        assert server.running
        (thread,) = [t for t in threading.enumerate() if t.name == "operator-link" and t not in before]
        with client(server) as ws:
            v1_hello(ws, TOKEN)
            assert server.stop() is True  # joined
            closed = expect_closed(ws)
    assert closed.rcvd is not None and closed.rcvd.code == 1001
    assert not thread.is_alive() and not server.running
    assert server.stop() is True  # idempotent
    with pytest.raises(RuntimeError):
        server.start()
    with pytest.raises(RuntimeError):
        _ = server.port
    # the same port binds again at once
    with OperatorLinkServer(OperatorLinkConfig(port=port, token=TOKEN)) as again:
        assert again.port == port
        with client(again) as ws2:
            v1_hello(ws2, TOKEN)


def test_start_reports_a_port_in_use() -> None:
    with OperatorLinkServer(OperatorLinkConfig(port=0, token=TOKEN)) as first:
        second = OperatorLinkServer(OperatorLinkConfig(port=first.port, token=TOKEN))
        with pytest.raises(OSError):
            second.start()
        assert second.stop()


def test_config_validation_and_token_not_in_repr() -> None:
    assert "secret" not in repr(OperatorLinkConfig(token="secret-value"))
    for bad in ({"port": 70000}, {"token": ""}, {"max_message_bytes": 10}, {"event_capacity": 0}, {"status_hz": -1}):
        with pytest.raises(ValueError):
            OperatorLinkConfig(**bad)  # type: ignore[arg-type]
    defaults = OperatorLinkConfig()
    assert (defaults.host, defaults.port, defaults.allow_legacy, defaults.max_message_bytes) == ("127.0.0.1", 20000, False, 65536)
