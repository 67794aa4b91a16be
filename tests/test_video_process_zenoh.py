"""The video process with real hardware's backend (issue #13): ``backend="zenoh"`` starts it on the drivers' network.

A sim driver process stands in for the robot computer (its camera publishes ``robot/head/image_raw/compressed`` as a
camera driver does); the runtime reads a deployment file naming the driver's endpoint and a Zenoh JSON5 session file;
a v1 WebSocket operator receives the video process's frames through the runtime.
"""

from __future__ import annotations

import secrets
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from drivers.backend import BackendError
from drivers.deployment import load_deployment
from drivers.session import DEFAULT_CONFIG
from drivers.testing import REPO_ROOT, DriverProcess, free_port, wait_for
from teleop_rt.demo.operator_client import OperatorClient, OperatorClientConfig
from teleop_rt.loop import LoopConfig
from teleop_rt.measure.standin import wait_alive
from teleop_rt.operator.server import OperatorLinkConfig
from teleop_rt.runtime import Runtime, RuntimeConfig
from teleop_rt.video_wire import LIVELINESS_NAME
from tests.test_video_process import wait_for_engaged_frames

HANG_S = 300.0  # hang guards only: nothing here is a timing assertion


def _deployment(tmp_path: Path, port: int) -> Path:
    session = tmp_path / "session.json5"  # the runtime's Zenoh session file: the video process must get it too
    shutil.copy(DEFAULT_CONFIG, session)
    p = tmp_path / "deploy.toml"
    p.write_text(
        f"""
backend = "zenoh"
[zenoh]
config = "session.json5"
mode = "peer"
connect = ["tcp/127.0.0.1:{port}"]
[drivers.sim]
groups = ["torso", "left_arm", "right_arm", "neck", "ears"]
cameras = ["head"]
"""
    )
    return p


def test_the_zenoh_backend_streams_video_from_its_own_process(tmp_path: Path) -> None:
    port = free_port()
    deployment = load_deployment(_deployment(tmp_path, port))
    token = secrets.token_urlsafe(12)
    config = RuntimeConfig(
        backend="zenoh", deployment=deployment, link=OperatorLinkConfig(port=0, token=token), loop=LoopConfig(realtime=False)
    )
    with DriverProcess(["--realtime", "off", "sim", "--listen", f"tcp/127.0.0.1:{port}", "--cameras", "head"], ready_timeout_s=180.0):
        runtime = Runtime(config)
        vp = runtime.video_process
        assert runtime.video is None and vp is not None  # no VideoService in the loop's process
        cfg = runtime.backend.config  # type: ignore[attr-defined]  # the zenoh backend's
        assert cfg.images is False and LIVELINESS_NAME in cfg.drivers and "sim" in cfg.drivers
        assert cfg.connect == (f"tcp/127.0.0.1:{port}", vp.endpoint)  # the drivers and the video process
        assert runtime._in_process_work()["video"] is False
        args = vp._args
        assert args[args.index("--zenoh-config") + 1] == str(tmp_path / "session.json5")
        assert args[args.index("--mode") + 1] == "peer" and args[args.index("--image") + 1] == "compressed"
        _frames_reach_the_headset(runtime, token, kill=True)
        assert not vp.alive  # no orphan


def _frames_reach_the_headset(runtime: Runtime, token: str, kill: bool = False) -> None:
    """Start ``runtime``; a v1 operator engages and gets the video process's frames; ``kill``: its death is a fault, and it comes back."""
    vp = runtime.video_process
    assert vp is not None
    client: OperatorClient | None = None
    try:
        runtime.start()
        wait_alive(runtime.backend, HANG_S)  # the driver and the video process's token
        client = OperatorClient(
            OperatorClientConfig(url=f"ws://127.0.0.1:{runtime.link.port}", token=token, rate_hz=30.0, log_limit=100_000)
        )
        client.start()

        frames = wait_for_engaged_frames(client, 5)
        assert all(b.frame_id > a.frame_id for a, b in zip(frames, frames[1:]))
        sends = dict(client.sends)
        assert all(sends.get(h.operator_seq) == h.operator_sent_ns for h in frames)  # the headset's own samples, via control
        assert all(h.send_ns >= h.capture_ns for h in frames)
        assert runtime.backend.latest_frame("head") is None  # this process heard no image
        video = lambda: dict(runtime.last_status or {}).get("video", {})  # noqa: E731
        wait_for(lambda: video().get("process", {}).get("inputs", {}).get("frames", 0) > 0, HANG_S, "the video process's status")
        assert video()["process"]["alive"] and video()["source_alive"]
        assert runtime.loop_error is None
        if kill:  # the backend requires its token: a dead video process is a fault, and the restart clears it
            vp.process.sigkill()
            wait_for(
                lambda: any("driver.video" in list(m.get("faults") or []) for m in client.statuses()), HANG_S, "the fault at the headset"
            )  # type: ignore[call-overload]  # faults is a JSON list
            forwarded = vp.stats().forwarded
            wait_for(lambda: vp.stats().forwarded > forwarded + 5, HANG_S, "frames from the restarted video process")
            assert vp.status_fields()["video"]["process"]["restarts"] == 1 and runtime.loop_error is None
    finally:
        if client is not None:
            client.stop()
        runtime.stop()
    assert not vp.alive  # no orphan


def test_video_process_false_keeps_the_pipeline_in_process(tmp_path: Path) -> None:
    deployment = load_deployment(_deployment(tmp_path, free_port()))
    config = RuntimeConfig(backend="zenoh", deployment=deployment, link=OperatorLinkConfig(port=0), video_process=False)
    runtime = Runtime(config)  # nothing started: no I/O in the constructor
    assert runtime.video_process is None and runtime.video is not None
    assert runtime.backend.config.images is True  # type: ignore[attr-defined]  # the in-process pipeline reads them


def test_a_session_with_credentials_keeps_video_in_process_unless_asked(tmp_path: Path) -> None:
    p = _deployment(tmp_path, free_port())
    session = tmp_path / "session.json5"  # as config/zenoh/secure-client.json5: a user the router's access control knows
    session.write_text("{ mode: 'client', transport: { auth: { usrpwd: { user: 'runtime', password: 'x' } } } }")
    p.write_text(p.read_text().replace('mode = "peer"', 'mode = "client"'))
    base = RuntimeConfig(backend="zenoh", deployment=load_deployment(p), link=OperatorLinkConfig(port=0))
    kept = Runtime(base)  # the router's access control must allow the video keys: the shipped secure router's does not
    assert kept.video_process is None and kept.video is not None
    forced = Runtime(replace(base, video_process=True))
    assert forced.video_process is not None and forced.video is None
    cfg = forced.backend.config  # type: ignore[attr-defined]
    assert cfg.images is False and forced.video_process.endpoint not in cfg.connect  # a client reaches it through the router


def test_a_client_session_streams_through_its_router(tmp_path: Path) -> None:
    """A client session (config/deploy/robot.toml's): the runtime, the driver and the video process all clients of one router."""
    router = f"tcp/127.0.0.1:{free_port()}"
    p = _deployment(tmp_path, 1)
    p.write_text(p.read_text().replace('mode = "peer"', 'mode = "client"').replace("tcp/127.0.0.1:1", router))
    token = secrets.token_urlsafe(12)
    config = RuntimeConfig(
        backend="zenoh",
        deployment=load_deployment(p),
        link=OperatorLinkConfig(port=0, token=token),
        loop=LoopConfig(realtime=False),
    )
    with (
        DriverProcess(["router", "--listen", router]),
        DriverProcess(["--realtime", "off", "sim", "--mode", "client", "--connect", router, "--cameras", "head"], ready_timeout_s=180.0),
    ):
        runtime = Runtime(config)
        assert runtime.backend.config.connect == (router,)  # type: ignore[attr-defined]  # no direct link: the router carries it
        _frames_reach_the_headset(runtime, token)


def _video_process(*flags: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "teleop_rt.video_process", *flags], cwd=REPO_ROOT, capture_output=True, text=True, timeout=HANG_S
    )


@pytest.mark.parametrize(
    "flags, why",
    [
        (["--mode", "server"], "--mode"),
        (["--mode", ""], "--mode"),
        (["--zenoh-config", "/no/such/session.json5"], "zenoh config not found"),
        (["--zenoh-config", "BAD"], "session.json5"),
    ],
    ids=["unknown-mode", "empty-mode", "missing-file", "not-json5"],
)
def test_bad_session_flags_exit_2_with_a_clear_error(tmp_path: Path, flags: list[str], why: str) -> None:
    if flags[-1] == "BAD":
        bad = tmp_path / "session.json5"
        bad.write_text("{ mode: 'peer', connect: { endpoints: [ }")
        flags = [flags[0], str(bad)]
    out = _video_process(*flags)
    assert out.returncode == 2, out.stderr[-2000:]
    assert "error" in out.stderr and why in out.stderr, out.stderr[-2000:]
    assert "video: ready" not in out.stdout


def test_a_start_that_fails_leaves_no_video_process(tmp_path: Path) -> None:
    """No router where the client session says: the start raises, and nothing it started lives on."""
    p = _deployment(tmp_path, free_port())  # nobody listens there
    p.write_text(p.read_text().replace('mode = "peer"', 'mode = "client"'))
    runtime = Runtime(RuntimeConfig(backend="zenoh", deployment=load_deployment(p), link=OperatorLinkConfig(port=0)))
    vp = runtime.video_process
    assert vp is not None
    with pytest.raises((RuntimeError, BackendError)) as exc:
        runtime.start()
    assert not vp.alive and vp.process.proc is not None  # it was started, and it is gone
    assert vp.process.proc.returncode == 1 and "video process: zenoh session" in str(exc.value)  # said, no traceback
    assert "Traceback" not in str(exc.value)
