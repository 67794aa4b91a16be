"""The stand-in's camera: frames handed on the moment they are rendered (no polling), and the hops it reports.

Real things only: the real-time SimBackend rendering with llvmpipe/EGL in its threads, and
``python -m drivers sim`` publishing over Zenoh to a session of the test's own.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from typing import Any

import pytest
import zenoh

from drivers.backend import ZenohBackend, ZenohBackendConfig
from drivers.protocol import Keys, decode_compressed_image, sample_attachment
from drivers.session import session_config
from drivers.testing import DriverProcess, free_port, wait_for
from kinematics.description import RobotDescription
from kinematics.robot_interface import CameraFrame
from sim_backend import SimBackend, SimConfig

HANG_S = 120.0


@pytest.fixture()
def realtime_sim(description: RobotDescription) -> Iterator[SimBackend]:
    sim = SimBackend(description, SimConfig(realtime=True, stream_cameras=("head",), camera_fps=30.0, width=160, height=120))
    try:
        yield sim
    finally:
        sim.disconnect()


def test_every_rendered_frame_reaches_a_listener_once_in_order_after_its_exposure(realtime_sim: SimBackend) -> None:
    lock = threading.Lock()
    got: list[tuple[CameraFrame, int]] = []

    def listener(frame: CameraFrame, rendered_ns: int) -> None:
        with lock:
            got.append((frame, rendered_ns))

    realtime_sim.add_frame_listener(listener)
    realtime_sim.connect()
    wait_for(lambda: len(got) >= 8, HANG_S, "frames at the listener")
    realtime_sim.remove_frame_listener(listener)
    with lock:
        frames = list(got)
    ids = [f.frame_id for f, _ in frames]
    assert ids == list(range(ids[0], ids[0] + len(ids))), "every frame, once, in order"
    assert all(b.stamp_ns > a.stamp_ns for (a, _), (b, _) in zip(frames, frames[1:]))
    # the stamp stays the exposure (the sim time of the state shown); rendered_ns is after it
    assert all(rendered >= f.stamp_ns for f, rendered in frames)
    assert all(f.image.shape == (120, 160, 3) and not f.image.flags.writeable for f, _ in frames)
    assert realtime_sim.dropped_frames("head") == 0, "a frame a listener took is read, not dropped"
    # removed: no calls for frames rendered after (a call in progress for the newest frame may still finish)
    cut = realtime_sim.latest_frame("head")
    assert cut is not None
    wait_for(lambda: (f := realtime_sim.latest_frame("head")) is not None and f.frame_id > cut.frame_id + 2, HANG_S, "more frames")
    with lock:
        assert max(f.frame_id for f, _ in got) <= cut.frame_id


def test_a_failing_listener_is_counted_and_the_camera_goes_on(realtime_sim: SimBackend) -> None:
    seen: list[int] = []

    def broken(frame: CameraFrame, rendered_ns: int) -> None:
        raise RuntimeError("a consumer's bug")

    realtime_sim.add_frame_listener(broken)
    realtime_sim.add_frame_listener(lambda frame, _ns: seen.append(frame.frame_id))
    realtime_sim.connect()
    wait_for(lambda: len(seen) >= 5 and realtime_sim.listener_errors() >= 5, HANG_S, "frames past a failing listener")
    assert all(h.alive for h in realtime_sim.health())
    with pytest.raises(TypeError):
        realtime_sim.add_frame_listener("not callable")  # type: ignore[arg-type]  # the check under test


class ImageRecorder:
    """The head camera's CompressedImage samples, as a session of the test's own hears them."""

    def __init__(self, endpoint: str) -> None:
        self.lock = threading.Lock()
        self.images: list[tuple[int, int | None]] = []  # (header stamp, attachment seq)
        self.session = zenoh.open(session_config(connect=[endpoint]))
        self.sub = self.session.declare_subscriber(Keys("robot").image("head"), self._on_image)

    def _on_image(self, sample: zenoh.Sample) -> None:
        msg = decode_compressed_image(sample.payload.to_bytes())
        att = sample_attachment(sample)
        with self.lock:
            self.images.append((msg.stamp_ns, None if att is None else att.seq))

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def test_the_sim_driver_publishes_each_frame_once_and_reports_where_its_time_went(description: RobotDescription) -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    proc = DriverProcess(["sim", "--listen", endpoint, "--cameras", "head", "--camera-fps", "30"])
    backend = ZenohBackend(description, ZenohBackendConfig(connect=(endpoint,)))
    recorder: ImageRecorder | None = None
    try:
        proc.start()
        recorder = ImageRecorder(endpoint)
        backend.connect()
        wait_for(lambda: len(recorder.images) >= 10, HANG_S, "head frames on the wire")

        def head_status() -> dict[str, Any]:
            status = backend.driver_status("sim", timeout_s=5.0) or {}
            return dict((status.get("cameras") or {}).get("head") or {})

        timings = wait_for(lambda: (h := head_status()).get("rendered_to_put_ms") and h, HANG_S, "the camera's timings in the status")
        for name in ("capture_to_rendered_ms", "rendered_to_put_ms"):
            fig = timings[name]
            assert fig["n"] >= 1 and 0 <= fig["median_ms"] <= fig["p99_ms"], (name, fig)
        with recorder.lock:
            images = list(recorder.images)
        seqs = [s for _, s in images]
        assert all(s is not None for s in seqs)
        assert len(set(seqs)) == len(seqs), "no frame published twice"
        assert all(b[0] > a[0] for a, b in zip(images, images[1:])), "capture stamps strictly increase"
    finally:
        if recorder is not None:
            recorder.close()
        backend.disconnect()
        proc.terminate()
