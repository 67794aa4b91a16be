"""A runtime whose start fails part-way stops what it had started before it raises.

Nothing it started may outlive the failure: not the recording writer's process (it holds the dataset's lock), not
the operator link's port, not the loop thread (a daemon thread with open Zenoh sessions hangs the interpreter's
exit), not the backend's connection.
"""

from __future__ import annotations

import socket
import threading
from pathlib import Path

import pytest
import zenoh

from drivers.session import session_config
from drivers.testing import free_port
from teleop_rt.loop import LoopConfig
from teleop_rt.mood_zenoh import MoodZenohConfig, MoodZenohError
from teleop_rt.operator.server import OperatorLinkConfig
from teleop_rt.recording.writer_link import WriterProcess
from teleop_rt.runtime import Runtime, RuntimeConfig
from video import VideoConfig


def _loop_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name == "control-loop" and t.is_alive()]


def _port_is_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True


def test_a_link_port_in_use_stops_the_writer_process_and_frees_the_dataset(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        config = RuntimeConfig(
            link=OperatorLinkConfig(host="127.0.0.1", port=taken.getsockname()[1], token="t" * 16),
            loop=LoopConfig(realtime=False),
            stream_cameras=(),
            dataset=root,
            recording_process=True,
        )
        runtime = Runtime(config)
        writer = runtime.writer
        assert isinstance(writer, WriterProcess)
        with pytest.raises(OSError):
            runtime.start()
    assert writer.process.proc is not None and writer.process.proc.poll() is not None  # started, and gone
    assert not _loop_threads()
    WriterProcess(root).start().close()  # the dataset's lock was released: another writer takes it


def test_a_failure_after_the_loop_started_stops_the_loop_the_link_and_the_backend() -> None:
    """The mood's Zenoh endpoint is taken: the last step of the start fails, after the loop thread is running."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    other = zenoh.open(session_config(listen=[endpoint]))
    try:
        config = RuntimeConfig(
            autonomous=True,
            mood="calm",
            link=OperatorLinkConfig(host="127.0.0.1", port=free_port()),
            loop=LoopConfig(realtime=False),
            video=VideoConfig(enabled=False),
            stream_cameras=(),
            mood_zenoh=MoodZenohConfig(listen=(endpoint,)),
        )
        runtime = Runtime(config)
        with pytest.raises(MoodZenohError, match="cannot open the Zenoh session"):
            runtime.start()
        assert not _loop_threads() and runtime.loop_error is None  # stopped, not died
        assert _port_is_free(config.link.port)
        assert runtime.policy_process is None or not runtime.policy_process.alive
        assert runtime.mood_zenoh is not None and runtime.mood_zenoh._session is None
    finally:
        other.close()
