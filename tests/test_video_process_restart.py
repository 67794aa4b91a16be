"""The video process's restarts (teleop_rt/video_link.py with teleop_rt/child_restart.py), without a robot behind it.

The whole path (the fault, the token back, frames again, the robot waiting for a re-engage) is in
tests/test_video_process.py; here: a killed child comes back, and stop during a restart leaves no child.
"""

from __future__ import annotations

import os
import signal
import time

import pytest

from drivers.testing import wait_for
from teleop_rt.child_restart import RestartPolicy
from teleop_rt.video_link import VideoProcess
from tests.test_link_process_restart import children_running

MODULE = "teleop_rt.video_process"


def _video(policy: RestartPolicy) -> VideoProcess:
    return VideoProcess(
        [],
        send_binary=lambda data: False,
        send_head=lambda message: False,
        operator_head=lambda: None,
        robot_flags=lambda: 0,
        consumer_ready=lambda: False,
        restart=policy,
    )


def test_a_killed_video_process_comes_back_and_the_status_counts_it() -> None:
    vp = _video(RestartPolicy(backoff_s=0.05, backoff_max_s=0.1)).start()
    try:
        first = vp.process.proc
        assert first is not None
        os.kill(first.pid, signal.SIGKILL)
        assert wait_for(lambda: vp.watcher.restarts == 1 and vp.alive)
        assert vp.process.proc is not None and vp.process.proc.pid != first.pid
        process = vp.status_fields()["video"]["process"]
        assert process["alive"] is True and process["restarts"] == 1 and process["gave_up"] is False
        assert process["last_restart"]["cause"] == "killed by SIGKILL" and process["last_restart"]["exit_code"] == -signal.SIGKILL
    finally:
        vp.stop()
    assert not vp.alive and not children_running(MODULE)


@pytest.mark.parametrize("backoff", [0.05, 0.5], ids=["child-starting", "in-backoff"])
def test_stop_during_a_video_restart_leaves_no_child(backoff: float) -> None:
    vp = _video(RestartPolicy(backoff_s=backoff, backoff_max_s=1.0)).start()
    try:
        assert vp.process.proc is not None
        os.kill(vp.process.proc.pid, signal.SIGKILL)
        assert wait_for(lambda: vp.watcher.restarting)
        if backoff < 0.1:
            assert wait_for(lambda: vp.starting)
    finally:
        vp.stop()
    assert not vp.alive and not children_running(MODULE)
    time.sleep(backoff + 0.5)  # past when a forgotten watcher would have restarted it
    assert not children_running(MODULE) and vp.watcher.restarts == 0
