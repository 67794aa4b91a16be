"""The runtime with its operator link in a child process (``RuntimeConfig(link_process=True)``).

The end-to-end teleoperation tests (tests/test_e2e_teleop.py) run again with the link in its own process (this
module's ``runtime_and_token``), and a dead link process is a stale source: the robot holds and brakes, and the
status says why. Everything is real: the child, its WebSocket, the in-process MuJoCo stand-in.
"""

from __future__ import annotations

import os
import secrets
import signal
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from drivers.testing import wait_for
from kinematics.rotations import axis_angle_to_quaternion
from teleop_rt.child_restart import RestartPolicy
from teleop_rt.link_proxy import LinkProcess
from teleop_rt.loop import LoopConfig
from teleop_rt.operator.server import OperatorLinkConfig
from teleop_rt.runtime import Runtime, RuntimeConfig
from teleop_rt.supervisor import Mode
from tests.test_e2e_teleop import (  # noqa: F401 - collected here again, with the link in its own process
    Operator,
    measured,
    still,
    test_bad_messages_are_rejected_counted_and_change_nothing,
    test_stale_input_brakes_and_resumes_only_after_re_engagement,
    test_status_carries_the_latency_of_the_link_and_the_sample_stamps,
    test_status_messages_reach_the_headset,
    test_v1_head_arms_and_face_drive_the_robot,
)


@pytest.fixture()
def runtime_and_token() -> Iterator[tuple[Runtime, str]]:
    token = secrets.token_urlsafe(12)
    config = RuntimeConfig(
        link=OperatorLinkConfig(port=0, token=token, allow_legacy=True), loop=LoopConfig(realtime=False), link_process=True
    )
    with Runtime(config) as runtime:
        assert isinstance(runtime.link, LinkProcess)
        yield runtime, token
    assert not runtime.link.alive


def test_a_dead_link_process_is_a_stale_source_the_robot_holds_and_the_status_says_why() -> None:
    """With restarts off (``max_restarts=0``) its death is final; tests/test_link_process_restart.py has the restarts."""
    token = secrets.token_urlsafe(12)
    config = RuntimeConfig(
        link=OperatorLinkConfig(port=0, token=token),
        loop=LoopConfig(realtime=False),
        link_process=True,
        link_restart=RestartPolicy(max_restarts=0),
    )
    with Runtime(config) as runtime:
        link = runtime.link
        assert isinstance(link, LinkProcess) and link.pid is not None
        operator = Operator(runtime, token)
        with operator.client:
            assert wait_for(lambda: runtime.loop.last_decision is not None and runtime.loop.last_decision.mode is Mode.ACTIVE)
            operator.state = still(head_q=axis_angle_to_quaternion([0, 0, 1], 1.2))
            assert wait_for(lambda: measured(runtime, "neck_yaw") > 0.3)  # moving when the link dies
            os.kill(link.pid, signal.SIGKILL)
            assert wait_for(lambda: runtime.loop.last_decision is not None and runtime.loop.last_decision.mode is Mode.HOLD)
            assert wait_for(
                lambda: runtime.loop.last_command is not None and float(np.max(np.abs(runtime.loop.last_command.velocity))) < 1e-6
            )
            assert measured(runtime, "neck_yaw") < 1.1  # braked where it was, not carried on to the target
            status = wait_for(lambda: (s := runtime.last_status) is not None and s["mode"] == "hold" and s["link_process"]["gave_up"] and s)
            why = status["link_process"]
            assert why["alive"] is False and why["exit_code"] == -signal.SIGKILL, why
            assert "link process is gone" in why["detail"] and why["restarts"] == 0
            assert runtime.link.active_protocol is None  # nobody to send video or status to
        assert runtime.loop.last_decision.mode is Mode.HOLD


def test_the_link_process_leaves_nothing_behind(tmp_path: Path) -> None:
    """Stopped with the runtime: the child has exited and its shared area is not in /dev/shm."""
    token = secrets.token_urlsafe(12)
    before = {p.name for p in Path("/dev/shm").glob("teleop-rt-link-*")}
    runtime = Runtime(RuntimeConfig(link=OperatorLinkConfig(port=0, token=token), loop=LoopConfig(realtime=False), link_process=True))
    with runtime:
        link = runtime.link
        assert isinstance(link, LinkProcess) and link.alive
        assert {p.name for p in Path("/dev/shm").glob("teleop-rt-link-*")} == before  # unlinked once the child had it
    assert not link.alive and link.process is None


def test_the_webxr_page_keeps_the_link_in_process_and_an_explicit_request_is_refused() -> None:
    import ssl

    link = OperatorLinkConfig(port=0, token="t" * 16, ssl_context=ssl.create_default_context(ssl.Purpose.CLIENT_AUTH))
    assert not isinstance(Runtime(RuntimeConfig(link=link, loop=LoopConfig(realtime=False))).link, LinkProcess)
    with pytest.raises(ValueError, match="plain ws://"):
        Runtime(RuntimeConfig(link=link, loop=LoopConfig(realtime=False), link_process=True))
