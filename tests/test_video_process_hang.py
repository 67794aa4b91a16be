"""A hung video process in the running runtime (issue #13): a SIGSTOPped child is noticed, killed and started again.

Real stand-in process, real video process, real WebSocket operator; the runtime's restart watcher
(teleop_rt/child_restart.py) reads the heartbeat the video process's status carries (teleop_rt/video_link.py).
"""

from __future__ import annotations

import os
import secrets
import signal
from typing import Any

from drivers.testing import wait_for
from teleop_rt.child_restart import RestartPolicy
from teleop_rt.demo.operator_client import OperatorClient, OperatorClientConfig
from teleop_rt.loop import LoopConfig
from teleop_rt.measure.standin import wait_alive
from teleop_rt.operator.server import OperatorLinkConfig
from teleop_rt.runtime import Runtime, RuntimeConfig
from tests.test_video_process import HANG_S, wait_for_engaged_frames


def test_a_stopped_video_process_in_the_runtime_is_killed_restarted_and_the_stream_flows_again() -> None:
    token = secrets.token_urlsafe(12)
    config = RuntimeConfig(
        backend="standin",
        link=OperatorLinkConfig(port=0, token=token),
        loop=LoopConfig(realtime=False),
        video_restart=RestartPolicy(backoff_s=0.05, backoff_max_s=0.1, hang_s=3.0),
    )
    runtime = Runtime(config)
    client: OperatorClient | None = None
    try:
        runtime.start()
        vp = runtime.video_process
        assert vp is not None
        wait_alive(runtime.backend, HANG_S)
        client = OperatorClient(
            OperatorClientConfig(url=f"ws://127.0.0.1:{runtime.link.port}", token=token, rate_hz=30.0, log_limit=100_000)
        )
        client.start()
        wait_for_engaged_frames(client, 5)

        def process() -> dict[str, Any]:
            return dict(vp.status_fields()["video"]["process"])

        wait_for(lambda: process().get("alive") is True and "inputs" in process(), HANG_S, "the video process's status")
        first = vp.process.proc
        assert first is not None
        os.kill(first.pid, signal.SIGSTOP)  # wedged, not dead: its liveliness token stays until Zenoh's lease runs out

        # while hung: no frames reach the headset and the status says the stream is stale (before hang_s)
        wait_for(lambda: process()["alive"] is False or vp.watcher.hangs > 0, HANG_S, "the hung child in the status")
        if vp.watcher.hangs == 0:
            assert vp.status_fields()["video"]["source_alive"] is False

        # killed as hung, started again on its endpoint: the new child's frames reach the headset
        wait_for(lambda: vp.watcher.restarts == 1 and vp.alive, HANG_S, "the hung video process killed and restarted")
        assert first.returncode == -signal.SIGKILL
        last = process()["last_restart"]
        assert vp.watcher.hangs == 1 and last["cause"].startswith("hung: no sign of life for "), last
        frames = len(client.frames)
        forwarded = vp.stats().forwarded
        wait_for(lambda: vp.stats().forwarded > forwarded + 5 and len(client.frames) > frames + 5, HANG_S, "frames again")
        wait_for(lambda: process()["alive"] is True and vp.status_fields()["video"]["source_alive"] is True, HANG_S, "alive again")
        assert client.error is None and runtime.loop_error is None
    finally:
        if client is not None:
            client.stop()
        runtime.stop()
    assert runtime.video_process is not None and not runtime.video_process.alive
    assert runtime.standin is not None and not runtime.standin.process.alive  # no orphans
