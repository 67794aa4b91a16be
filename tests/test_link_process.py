"""The operator link in its own process (``teleop_rt.link_process``): the link's own tests, run again through it.

The tests imported below are the in-process server's (tests/test_operator_server.py, tests/test_operator_link_hostile.py),
unchanged: this module's ``make_server`` hands them a :class:`~teleop_rt.link_proxy.LinkProcess` instead, so the
same real WebSocket sessions, hostile peers and rejections go through the child and the shared area.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from teleop_rt.link_proxy import LinkProcess
from teleop_rt.operator import OperatorLinkConfig
from tests.test_operator_link_hostile import (  # noqa: F401 - collected here again, against the link process
    test_a_lone_surrogate_is_rejected_with_a_reason_and_counted,
    test_a_peer_that_stops_reading_is_dropped,
    test_a_token_less_peer_never_replaces_the_authenticated_operator,
    test_the_status_message_carries_the_rejection_counts,
)
from tests.test_operator_server import (  # noqa: F401 - collected here again, against the link process
    TOKEN,
    test_legacy_app_session,
    test_legacy_autonomous_frames_reach_the_app,
    test_legacy_bad_input_is_rejected_and_the_connection_keeps_working,
    test_legacy_refused_unless_enabled,
    test_oversized_message_closes_that_connection_only,
    test_status_and_binary_reach_the_v1_client,
    test_the_newest_operator_wins,
    test_v1_bad_input_is_rejected_and_the_connection_keeps_working,
    test_v1_session,
    test_v1_without_a_valid_hello_is_refused,
)


@pytest.fixture
def make_server(request: pytest.FixtureRequest) -> Iterator[Callable[..., Any]]:
    """Link processes on free ports instead of in-process servers; stopped (and checked gone) after the test."""
    links: list[LinkProcess] = []

    def make(**kwargs: Any) -> LinkProcess:
        kwargs.setdefault("port", 0)
        kwargs.setdefault("token", getattr(sys.modules[request.function.__module__], "TOKEN", None))  # the test's own module
        link = LinkProcess(OperatorLinkConfig(**kwargs)).start()
        links.append(link)
        return link

    yield make
    for link in links:
        assert link.stop()
        assert not link.alive
