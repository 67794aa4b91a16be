"""The stand-in's camera: frames handed on the moment they are rendered (no polling), and the hops it reports.

Real things only: the real-time SimBackend rendering with llvmpipe/EGL in its threads, and
``python -m drivers sim`` publishing over Zenoh to a session of the test's own.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
import zenoh

from drivers.backend import ZenohBackend, ZenohBackendConfig
from drivers.imaging import RawImageTemplate
from drivers.protocol import (
    Attachment,
    Keys,
    ProtocolError,
    decode_compressed_image,
    decode_image,
    encode_camera_info,
    encode_image,
    sample_attachment,
)
from drivers.session import session_config
from drivers.testing import DriverProcess, free_port, wait_for
from kinematics.description import RobotDescription
from kinematics.robot_interface import CameraFrame
from kinematics.support.clock import WireClock
from sim_backend import SimBackend, SimConfig
from teleop_rt.video_process import WireInputs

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


def test_each_frame_shows_the_physics_brought_to_its_exposure_not_the_last_chunk(description: RobotDescription) -> None:
    # Physics chunks of 0.2 s: six frames at 30 Hz fall within one. Rendering the last chunk's state would give them
    # one stamp; the render steps the physics to the present first (readings on demand), so each frame is a new state.
    sim = SimBackend(description, SimConfig(realtime=True, chunk_steps=100, stream_cameras=("head",), width=160, height=120))
    lock = threading.Lock()
    stamps: list[tuple[int, int]] = []

    def listener(frame: CameraFrame, rendered_ns: int) -> None:
        with lock:
            stamps.append((frame.stamp_ns, rendered_ns))

    sim.add_frame_listener(listener)
    try:
        sim.connect()
        wait_for(lambda: len(stamps) >= 8, HANG_S, "frames at the listener")
    finally:
        sim.disconnect()
    with lock:
        got = list(stamps)
    assert all(b[0] > a[0] for a, b in zip(got, got[1:])), "every frame a newer state than the one before"
    assert all(stamp <= rendered for stamp, rendered in got), "never a state ahead of the render"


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


def test_the_sim_driver_publishes_each_representation_only_to_its_subscribers(description: RobotDescription) -> None:
    """JPEG for whoever hears the camera driver's key, raw image_raw for a video process; nobody: neither is made."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    proc = DriverProcess(["sim", "--listen", endpoint, "--cameras", "head", "--camera-fps", "30"])
    backend = ZenohBackend(description, ZenohBackendConfig(connect=(endpoint,), images=False))
    session: zenoh.Session | None = None
    try:
        proc.start()
        backend.connect()

        def counts() -> tuple[int, int, int]:
            status = backend.driver_status("sim", timeout_s=5.0) or {}
            return status.get("head_frames", 0), status.get("head_raw_frames", 0), status.get("head_compressed_frames", 0)

        wait_for(lambda: counts()[0] >= 5, HANG_S, "rendered frames")
        assert counts()[1:] == (0, 0), "no subscriber: no image encoded"
        session = zenoh.open(session_config(connect=[endpoint]))
        raw: list[Any] = []
        heard: list[tuple[bool, Attachment | None]] = []

        def on_raw(s: zenoh.Sample) -> None:
            raw.append(decode_image(s.payload.to_bytes()))
            heard.append((s.payload.as_shm() is not None, sample_attachment(s, image=True)))

        sub = session.declare_subscriber(Keys("robot").raw_image("head"), on_raw)
        wait_for(lambda: len(raw) >= 3, HANG_S, "raw frames")
        assert raw[-1].image.shape == (480, 640, 3) and raw[-1].image.std() > 1.0  # a real picture, full size
        assert counts()[2] == 0, "raw only: no JPEG"
        # written into Zenoh's shared memory and mapped here; the attachment says when the render returned
        shm, att = heard[-1]
        assert shm, "the raw frame came through shared memory"
        assert att is not None and att.ready_time_ns is not None and raw[-1].stamp_ns <= att.ready_time_ns <= att.send_time_ns
        status = backend.driver_status("sim", timeout_s=5.0) or {}
        assert status.get("head_shm_frames", 0) >= 1 and status.get("head_shm_full", 0) == 0
        sub.undeclare()
    finally:
        if session is not None:
            session.close()
        backend.disconnect()
        proc.terminate()


def test_raw_images_round_trip_and_bad_ones_are_refused() -> None:
    image = np.arange(4 * 5 * 3, dtype=np.uint8).reshape(4, 5, 3)
    msg = decode_image(encode_image(123_456_789_012, "cam", image))
    assert msg.stamp_ns == 123_456_789_012 and msg.frame_id == "cam"
    np.testing.assert_array_equal(msg.image, image)
    assert not msg.image.flags.writeable
    for bad in (np.zeros((4, 5), np.uint8), np.zeros((4, 5, 4), np.uint8), np.zeros((4, 5, 3), np.float32), np.zeros((0, 5, 3), np.uint8)):
        with pytest.raises(ProtocolError):
            encode_image(1, "cam", bad)
    for raw in (
        b"",
        b"garbage",
        encode_image(1, "cam", image)[:-7],
        _image_msg(encoding="mono8"),
        _image_msg(step=10),
        _image_msg(height=5),
    ):
        with pytest.raises(ProtocolError):
            decode_image(raw)
    padded = decode_image(_image_msg(step=16, data=np.arange(4 * 16, dtype=np.uint8)))  # rows padded to 16 bytes
    np.testing.assert_array_equal(padded.image, np.arange(4 * 16, dtype=np.uint8).reshape(4, 16)[:, :15].reshape(4, 5, 3))


def test_the_raw_image_template_writes_what_the_serialiser_writes() -> None:
    image = np.random.default_rng(1).integers(0, 255, (6, 10, 3), dtype=np.uint8)
    template = RawImageTemplate("head_camera_optical", 10, 6)
    for stamp in (0, 999_999_999, 1_718_031_234_567_890_123):
        expected = encode_image(stamp, "head_camera_optical", image)
        assert bytes(template.encode(stamp, image)) == expected
        out = bytearray(template.size)
        template.write_into(out, stamp, image)
        assert bytes(out) == expected and template.size == len(expected)
    assert decode_image(bytes(template.encode(5, image))).stamp_ns == 5
    for bad in (np.zeros((6, 10), np.uint8), np.zeros((6, 11, 3), np.uint8), np.zeros((6, 10, 3), np.float32)):
        with pytest.raises(ValueError):
            template.encode(1, bad)
    # an image's attachment carries its ready time; the other keys' readings of 24 bytes are unchanged
    raw = Attachment(3, 20, ready_time_ns=10).encode()
    assert Attachment.decode(raw, image=True) == Attachment(3, 20, ready_time_ns=10)
    assert Attachment.decode(raw) == Attachment(3, 20, ack=10)
    assert Attachment.decode(Attachment(3, 20).encode(), image=True) == Attachment(3, 20)


def _image_msg(encoding: str = "rgb8", height: int = 4, width: int = 5, step: int = 15, data: Any = None) -> bytes:
    from drivers.protocol import IMAGE, _header, typestore

    T = typestore().types
    data = np.zeros(4 * 15, dtype=np.uint8) if data is None else data
    msg = T[IMAGE](header=_header(1), height=height, width=width, encoding=encoding, is_bigendian=0, step=step, data=data)
    return bytes(typestore().serialize_cdr(msg, IMAGE))


def test_the_video_process_inputs_take_raw_frames_and_refuse_bad_ones(description: RobotDescription, pair: tuple[Any, Any]) -> None:
    publisher, consumer = pair
    keys = Keys("robot")
    clock = WireClock()
    inputs = WireInputs(description, "head", clock, keys, image="raw")
    subs = inputs.declare(consumer)
    try:
        image_pub = publisher.declare_publisher(keys.raw_image("head"))
        info_pub = publisher.declare_publisher(keys.camera_info("head"))
        image = np.random.default_rng(0).integers(0, 255, (60, 80, 3), dtype=np.uint8)
        stamp = [clock.to_wire(10**12)]

        def put_frame() -> None:
            stamp[0] += 1000
            image_pub.put(encode_image(stamp[0], "cam", image), attachment=Attachment(7, time.time_ns()).encode())

        wait_for(lambda: put_frame() or inputs.counters["frames_without_camera_info"] > 0, HANG_S, "a frame before any camera_info")
        # camera_info at twice the size: the intrinsics are scaled to the image's
        wait_for(
            lambda: (
                info_pub.put(encode_camera_info(1, "cam", 160, 120, 100.0, 100.0, 79.5, 59.5)) or put_frame() or inputs.counters["frames"]
            ),
            HANG_S,
            "a frame after its camera_info",
        )
        last = clock.from_wire(stamp[0])
        frame = wait_for(lambda: (f := inputs.source.read_latest()) is not None and f.stamp_ns == last and f, HANG_S, "the last frame put")
        assert frame.frame_id == 7  # the attachment's seq
        np.testing.assert_array_equal(frame.image, image)
        assert (frame.intrinsics.width, frame.intrinsics.height, frame.intrinsics.fx) == (80, 60, 50.0)
        for raw in (b"garbage", _image_msg(encoding="bgr8"), _image_msg(height=9)):
            image_pub.put(raw)
        wait_for(lambda: inputs.counters["bad_frames"] >= 3, HANG_S, "the bad images refused")
        assert inputs.source.read_latest() is frame
    finally:
        for sub in subs:
            sub.undeclare()
