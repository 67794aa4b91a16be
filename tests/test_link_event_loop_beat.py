"""A link child whose WebSocket event loop stops turning ages like a silent one (its heartbeat is the older side)."""

from __future__ import annotations

import threading
import time

from drivers.testing import wait_for
from teleop_rt.link_process import EVENT_LOOP_BEAT_SLACK_NS, heartbeat_ns
from teleop_rt.operator.server import OperatorLinkConfig, OperatorLinkServer


def test_a_blocked_event_loop_stops_the_heartbeat_and_it_beats_again_once_the_loop_turns() -> None:
    server = OperatorLinkServer(OperatorLinkConfig(port=0, token="t" * 16))
    assert server.event_loop_beat_ns is None  # before it ran
    with server:
        wait_for(lambda: server.event_loop_beat_ns is not None, what="the event loop's first beat")
        loop = server._runner.loop  # the real loop of the real server: a handler that blocks it stands in for a hang
        assert loop is not None
        started, release = threading.Event(), threading.Event()

        def block() -> None:
            started.set()
            release.wait(60)  # a hang guard only

        loop.call_soon_threadsafe(block)
        try:
            assert started.wait(60)
            blocked_at = server.event_loop_beat_ns
            assert blocked_at is not None
            time.sleep(3 * EVENT_LOOP_BEAT_SLACK_NS / 1e9)  # sleep never returns early: now > the beat + the slack
            assert server.event_loop_beat_ns == blocked_at  # the loop does not turn, so it does not beat
            assert heartbeat_ns(server) == blocked_at + EVENT_LOOP_BEAT_SLACK_NS  # the child's heartbeat stays behind
            assert server.running  # though its thread is alive: this is what the main loop's own beat could not see
        finally:
            release.set()
        wait_for(lambda: (server.event_loop_beat_ns or 0) > blocked_at, what="the event loop beating again")
        assert heartbeat_ns(server) > blocked_at + EVENT_LOOP_BEAT_SLACK_NS
