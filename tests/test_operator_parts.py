"""The operator link's parts on their own: the handshake decision, the event queue, the mood feed over a real server."""

from __future__ import annotations

import json
from collections.abc import Callable

from drivers.testing import wait_for
from teleop_rt.operator import OperatorLinkServer
from teleop_rt.operator import errors as R
from teleop_rt.operator.events import EventQueue, OperatorEvent
from teleop_rt.operator.handshake import Identified, Refusal, identify
from teleop_rt.operator.moods import LinkMoods
from tests.helpers import DEADLINE_S, client, legacy_frame, v1_sample

TOKEN = "parts-test-token-0123"


def hello(token: str = TOKEN, **extra: object) -> str:
    return json.dumps({"type": "hello", "version": 1, "token": token, "client": "parts", **extra})


def test_the_first_message_decides_the_protocol() -> None:
    assert identify(hello(), 1, TOKEN, allow_legacy=False) == Identified("v1", "parts")
    assert identify("Hello from Unity!", 1, TOKEN, allow_legacy=True) == Identified("legacy", "legacy app")
    assert identify(json.dumps(legacy_frame()), 1, None, allow_legacy=True) == Identified("legacy", "legacy app")  # a frame first


def test_what_is_refused_and_why() -> None:
    cases = [
        (hello("wrong-token"), TOKEN, False, Refusal("v1", R.BAD_TOKEN, "token does not match")),
        (hello(), None, False, Refusal("v1", R.NO_TOKEN_CONFIGURED, "this server has no token configured")),
        ("Hello from Unity!", TOKEN, False, None),  # legacy disabled
        (json.dumps(v1_sample(1)), TOKEN, True, None),  # a sample before the hello
        ("not json", TOKEN, True, None),
        (hello().encode(), TOKEN, False, Refusal("v1", R.BINARY_MESSAGE, "v1 messages are text")),
        (hello(version=2), TOKEN, False, None),
    ]
    reasons = []
    for first, token, allow_legacy, expected in cases:
        decision = identify(first, 1, token, allow_legacy)
        assert isinstance(decision, Refusal), (first, decision)
        if expected is not None:
            assert decision == expected
        reasons.append(decision.reason)
    assert reasons[2] == R.LEGACY_DISABLED and reasons[3] == R.NO_HELLO and reasons[4] == R.NO_HELLO
    assert reasons[6] == R.UNSUPPORTED_VERSION  # the hello's own fault, said as such


def test_a_full_event_queue_drops_the_oldest_and_counts_it() -> None:
    queue = EventQueue(2)
    for n in range(3):
        queue.push(OperatorEvent("connected", n, "v1", n))
    assert [e.receive_ns for e in queue.drain()] == [1, 2]
    assert queue.dropped == 1 and queue.drain() == []


def test_link_moods_are_episode_moods_and_changes_of_the_samples_mood(make_server: Callable[..., OperatorLinkServer]) -> None:
    server = make_server(allow_legacy=True)
    moods = LinkMoods(server)
    seen = [server.latest()]

    def frame(n: int, what: str) -> None:
        # a sample is counted just before latest() has it: wait for both
        wait_for(lambda: server.stats().accepted == n and server.latest() is not seen[-1], DEADLINE_S, what)
        seen.append(server.latest())

    with client(server) as ws:
        ws.send("Hello from Unity!")
        ws.send(json.dumps(legacy_frame(mood="curious")))
        frame(1, "the first frame")
        assert moods() == ["curious"]
        ws.send(json.dumps(legacy_frame(mood="curious")))  # the app repeats its ActionName in every frame
        frame(2, "the second frame")
        assert moods() == []
        ws.send("start_transmit")  # an episode event carries the app's last ActionName
        ws.send(json.dumps(legacy_frame(mood="sad")))
        frame(3, "the third frame")
        assert moods() == ["curious", "sad"]
