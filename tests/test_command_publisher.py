"""The runtime's command outbox: newest wins, nothing queued, a failed put counted, the brake put at once."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from drivers.command_publisher import CommandPublisher, OutgoingCommand


def command(seq: int) -> OutgoingCommand:
    return OutgoingCommand(seq, np.zeros(2), np.zeros(2), None, time.monotonic_ns())


def test_newest_wins_and_what_it_replaced_is_counted() -> None:
    put: list[int] = []
    busy, release = threading.Event(), threading.Event()

    def held_put(c: OutgoingCommand) -> None:
        busy.set()
        release.wait(10)  # the first put stays on the wire until the test has offered the rest
        put.append(c.seq)

    pub = CommandPublisher(held_put)
    pub.start()
    pub.offer(command(1))
    assert busy.wait(10)  # the thread is inside the first put
    for seq in range(2, 6):
        pub.offer(command(seq))
    release.set()
    pub.stop(timeout_s=10)  # puts what is pending, then stops
    assert put == [1, 5] and pub.superseded == 3
    assert len(pub.handoff_ns) == 2 and min(pub.handoff_ns) > 0


def test_publish_now_puts_in_the_callers_thread_and_drops_what_was_pending() -> None:
    callers: list[tuple[int, str]] = []
    pub = CommandPublisher(lambda c: callers.append((c.seq, threading.current_thread().name)))  # not started: nothing drains
    pub.offer(command(1))
    pub.publish_now(command(2))
    assert callers == [(2, threading.current_thread().name)]
    pub.start()
    pub.stop(timeout_s=10)
    assert callers == [(2, threading.current_thread().name)]  # the superseded seq 1 was never put


def test_a_failing_put_is_counted_and_the_next_goes_on() -> None:
    put: list[int] = []

    def flaky(c: OutgoingCommand) -> None:
        if c.seq == 1:
            raise RuntimeError("session closed")
        put.append(c.seq)

    pub = CommandPublisher(flaky)
    pub.publish_now(command(1))
    pub.publish_now(command(2))
    assert pub.put_errors == 1 and put == [2]


def test_an_older_command_is_never_put_after_a_newer_one() -> None:
    put: list[int] = []
    pub = CommandPublisher(lambda c: put.append(c.seq))
    pub.publish_now(command(5))  # a brake went first
    pub.offer(command(4))  # taken by the thread afterwards: older, superseded
    pub.start()
    pub.stop(timeout_s=10)
    assert put == [5] and pub.superseded == 1


def test_what_waits_for_a_stuck_thread_stays_bounded_and_the_newest_is_kept() -> None:
    from drivers.command_publisher import MAX_WAITING

    put: list[int] = []
    pub = CommandPublisher(lambda c: put.append(c.seq))  # not started: nothing takes them
    for seq in range(1, 3 * MAX_WAITING + 1):
        pub.offer(command(seq))
        assert pub._waiting.qsize() <= MAX_WAITING + 1
    pub.start()
    pub.stop(timeout_s=10)
    assert put == [3 * MAX_WAITING] and pub.superseded == 3 * MAX_WAITING - 1


def test_expressions_go_on_the_same_thread_newest_wins_after_the_command_of_the_same_round() -> None:
    wire: list[object] = []
    busy, release = threading.Event(), threading.Event()

    def held_put(c: OutgoingCommand) -> None:
        busy.set()
        release.wait(10)  # the first put stays on the wire until the test has offered the rest
        wire.append(c.seq)

    pub = CommandPublisher(held_put, put_expression=wire.append)
    pub.start()
    pub.offer(command(1))
    assert busy.wait(10)
    pub.offer_expression(b"eyes-1")
    pub.offer(command(2))
    pub.offer_expression(b"eyes-2")  # replaces eyes-1 before it was put: the newest wins
    release.set()
    pub.stop(timeout_s=10)
    assert wire == [1, 2, b"eyes-2"] and pub.superseded == 0


def test_expressions_need_a_put_and_a_stuck_thread_keeps_only_the_newest_of_each() -> None:
    from drivers.command_publisher import MAX_WAITING

    with pytest.raises(RuntimeError, match="no put_expression"):
        CommandPublisher(lambda c: None).offer_expression(b"eyes")
    wire: list[object] = []
    pub = CommandPublisher(lambda c: wire.append(c.seq), put_expression=wire.append)  # not started: nothing takes them
    for k in range(1, 2 * MAX_WAITING + 1):
        pub.offer(command(k))
        pub.offer_expression(f"eyes-{k}".encode())
        assert pub._waiting.qsize() <= MAX_WAITING + 2
    pub.start()
    pub.stop(timeout_s=10)
    assert wire == [2 * MAX_WAITING, f"eyes-{2 * MAX_WAITING}".encode()]
