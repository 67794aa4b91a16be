"""The video process's restarts (teleop_rt/video_link.py with teleop_rt/child_restart.py), without a robot behind it.

The whole path (the fault, the token back, frames again, the robot waiting for a re-engage) is in
tests/test_video_process.py; here: a killed child comes back, and stop during a restart leaves no child.
"""

from __future__ import annotations

import os
import signal
import threading
import time

import numpy as np
import pytest
import zenoh

from drivers.session import session_config
from drivers.testing import wait_for
from kinematics.description import RobotDescription
from kinematics.robot_interface import CameraFrame
from teleop_rt.child_restart import RestartPolicy
from teleop_rt.video_link import VideoProcess
from teleop_rt.video_process import heartbeat_age_ns
from tests.test_link_process_restart import children_running
from video.history import JointStateHistory
from video.sources import PushFrameSource, guess_intrinsics
from video.streamer import VideoStreamConfig, VideoStreamer

MODULE = "teleop_rt.video_process"
HANG_S = 300.0  # hang guards only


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


def test_a_stopped_video_process_is_killed_as_hung_and_restarted() -> None:
    # attached to a session that reaches it, as the runtime's backend is: its status (5 a second) is its sign of life
    vp = _video(RestartPolicy(backoff_s=0.05, backoff_max_s=0.1, hang_s=3.0)).start()
    session = zenoh.open(session_config(connect=[vp.endpoint]))
    try:
        vp.attach(session)
        wait_for(lambda: "inputs" in vp.status_fields()["video"]["process"], HANG_S, "the child's status")
        assert vp.status_fields()["video"]["process"]["alive"] is True
        first = vp.process.proc
        assert first is not None
        os.kill(first.pid, signal.SIGSTOP)  # running, but silent: no death for the watcher's waitpid to see
        # a heartbeat over 1 s old, before hang_s: the status says it is not alive and its stream is stale
        wait_for(lambda: vp.status_fields()["video"]["process"]["alive"] is False or vp.watcher.hangs > 0, HANG_S, "the stale status")
        if vp.watcher.hangs == 0:  # (a machine too busy to look within the 2 s window would see the kill first)
            fields = vp.status_fields()["video"]
            assert fields["source_alive"] is False and fields["process"]["heartbeat_age_ms"] > 1000
        assert wait_for(lambda: vp.watcher.restarts == 1 and vp.alive, HANG_S, "the hung child killed and restarted")
        assert first.returncode == -signal.SIGKILL and vp.process.proc is not None and vp.process.proc.pid != first.pid
        wait_for(lambda: vp.status_fields()["video"]["process"]["alive"] is True, HANG_S, "the new child heard")
        process = vp.status_fields()["video"]["process"]
        assert process["hangs"] == 1 and process["restarts"] == 1 and process["gave_up"] is False
        assert process["last_restart"]["cause"].startswith("hung: no sign of life for "), process["last_restart"]
        assert process["last_restart"]["cause"].endswith("killed by SIGKILL")
    finally:
        vp.stop()
        session.close()
    assert not vp.alive and not children_running(MODULE)


def test_a_detached_video_process_is_never_judged_hung() -> None:
    # nothing of it can be heard without a session: silence then is not a hang (no kill, no restart)
    vp = _video(RestartPolicy(backoff_s=0.05, backoff_max_s=0.1, hang_s=1.0)).start()
    try:
        assert vp._silent_s() is None
        time.sleep(2.0)  # past hang_s: a watcher judging silence would have killed it by now
        assert vp.watcher.hangs == 0 and vp.watcher.restarts == 0 and vp.alive
    finally:
        vp.stop()


def test_the_heartbeat_ages_while_the_stream_thread_is_wedged(description: RobotDescription) -> None:
    # A real stream thread whose hand-over blocks (a wedged link): the status loop still runs, the heartbeat ages.
    history = JointStateHistory(description, capacity=4096)
    now = time.monotonic_ns()
    for k in range(-1000, 1000):
        history.append(now + k * 2_000_000, description.rest)
    release = threading.Event()
    entered = threading.Event()

    def send_binary(data: bytes) -> bool:
        entered.set()
        release.wait(HANG_S)
        return True

    source = PushFrameSource()
    streamer = VideoStreamer(source, history, send_binary, config=VideoStreamConfig(rate_hz=None))
    assert heartbeat_age_ns(streamer, time.monotonic_ns()) == 0  # not started: nothing to judge
    streamer.start()
    try:
        wait_for(lambda: streamer.beat_ns is not None, HANG_S, "the stream thread turning")
        assert heartbeat_age_ns(streamer, time.monotonic_ns()) == 0  # waiting for frames is turning
        k = guess_intrinsics(32, 24, 60.0)
        source.publish(
            CameraFrame(stamp_ns=time.monotonic_ns(), image=np.zeros((24, 32, 3), np.uint8), camera="head", intrinsics=k, frame_id=1)
        )
        wait_for(entered.is_set, HANG_S, "the frame at the blocked hand-over")
        wait_for(lambda: heartbeat_age_ns(streamer, time.monotonic_ns()) > 0, HANG_S, "the heartbeat ageing")
        release.set()
        wait_for(lambda: heartbeat_age_ns(streamer, time.monotonic_ns()) == 0, HANG_S, "the heartbeat fresh again")
    finally:
        release.set()
        streamer.stop()
