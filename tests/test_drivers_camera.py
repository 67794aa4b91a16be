"""The OpenCV camera driver: a video file written here is the source; a plain zenoh subscriber checks what arrives."""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import zenoh

from drivers.camera_driver import CameraConfig, Intrinsics, build_camera_driver
from drivers.imaging import decode_jpeg
from drivers.node import NodeConfig
from drivers.protocol import decode_camera_info, decode_compressed_image
from drivers.session import session_config
from drivers.testing import DriverProcess, free_port, wait_for


def write_video(path: Path, frames: int = 8, size: tuple[int, int] = (160, 120)) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, size)
    assert writer.isOpened()
    try:
        for i in range(frames):
            img = np.zeros((size[1], size[0], 3), np.uint8)
            cv2.rectangle(img, (10 + 10 * i, 20), (40 + 10 * i, 60), (0, 200, 255), -1)
            writer.write(img)
    finally:
        writer.release()


def status(session: zenoh.Session, name: str) -> dict:
    oks = [r.ok for r in session.get(f"t/drivers/{name}/status", timeout=5.0) if r.ok is not None]
    assert oks, "no status reply"
    return json.loads(oks[0].payload.to_bytes())


def test_video_file_streams_decodable_jpegs_with_increasing_stamps_and_loops(
    tmp_path: Path, pair: tuple[zenoh.Session, zenoh.Session]
) -> None:
    drv, client = pair
    video = tmp_path / "clip.avi"
    write_video(video, frames=8)
    images: list[tuple[int, np.ndarray, str]] = []
    infos: list[tuple[int, ...]] = []

    def on_image(s: zenoh.Sample) -> None:
        msg = decode_compressed_image(s.payload.to_bytes())
        images.append((msg.stamp_ns, decode_jpeg(msg.data), msg.format))

    client.declare_subscriber("t/head/image_raw/compressed", on_image)
    client.declare_subscriber("t/head/camera_info", lambda s: infos.append(decode_camera_info(s.payload.to_bytes())))
    cfg = CameraConfig(
        node=NodeConfig(name="cam", namespace="t"),
        source=str(video),
        width=96,
        height=64,
        fps=100.0,
        intrinsics=Intrinsics(80.0, 80.0, 48.0, 32.0),
    )
    t0 = time.time_ns()
    node = build_camera_driver(drv, cfg).start()
    try:
        wait_for(lambda: len(images) >= 20, what="20 frames (more than the file holds: it loops)")
        st = status(client, "cam")
        assert st["device_ok"] is True and st["rewinds"] >= 1 and st["frames_published"] >= 20
    finally:
        node.stop()
    stamps = [s for s, _, _ in images]
    assert all(b > a for a, b in zip(stamps, stamps[1:]))  # capture times increase
    assert stamps[0] >= t0 - 10**9 and stamps[-1] <= time.time_ns()  # realtime clock
    assert all(img.shape == (64, 96, 3) and fmt == "jpeg" for _, img, fmt in images)
    assert infos and infos[0] == (96, 64, 80.0, 80.0, 48.0, 32.0)
    # The content moves: the orange box of frame i sits further right than that of frame 0.
    cols = [int(np.argmax((img[:, :, 0] > 128).any(axis=0))) for _, img, _ in images[:4]]
    assert len(set(cols)) > 1


def test_missing_file_is_an_error_retried_until_it_appears(
    tmp_path: Path, pair: tuple[zenoh.Session, zenoh.Session], caplog: pytest.LogCaptureFixture
) -> None:
    drv, client = pair
    video = tmp_path / "late.avi"
    images: list[bytes] = []
    client.declare_subscriber("t/head/image_raw/compressed", lambda s: images.append(s.payload.to_bytes()))
    cfg = CameraConfig(node=NodeConfig(name="cam", namespace="t"), source=str(video), fps=50.0, reconnect_min_s=0.02, reconnect_max_s=0.05)
    node = build_camera_driver(drv, cfg).start()
    try:
        wait_for(lambda: node.counters.extra.get("open_failures", 0) >= 3, what="retries")
        st = status(client, "cam")
        assert st["device_ok"] is False and "no such file" in st["device"] and not images
        assert any("no such file" in r.getMessage() for r in caplog.records if r.levelname == "ERROR")
        write_video(tmp_path / "tmp.avi")
        (tmp_path / "tmp.avi").rename(video)  # the source appears: the driver picks it up
        wait_for(lambda: len(images) >= 3, what="frames after the file appeared")
        assert status(client, "cam")["reconnects"] >= 1
    finally:
        node.stop()


def test_corrupt_source_is_counted_and_the_driver_keeps_running(tmp_path: Path, pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    drv, client = pair
    junk = tmp_path / "junk.avi"
    junk.write_bytes(b"\x00not a video" * 100)
    cfg = CameraConfig(node=NodeConfig(name="cam", namespace="t"), source=str(junk), reconnect_min_s=0.02, reconnect_max_s=0.05)
    node = build_camera_driver(drv, cfg).start()
    try:
        wait_for(lambda: node.counters.extra.get("open_failures", 0) + node.counters.extra.get("read_failures", 0) >= 3, what="failures")
        assert status(client, "cam")["device_ok"] is False
    finally:
        node.stop()


def test_camera_cli_process(tmp_path: Path) -> None:
    video = tmp_path / "clip.avi"
    write_video(video)
    port = free_port()
    proc = DriverProcess(
        ["camera", "--listen", f"tcp/127.0.0.1:{port}", "--namespace", "t", "--source", str(video), "--size", "64x48", "--fps", "60"]
    )
    client = zenoh.open(session_config(connect=[f"tcp/127.0.0.1:{port}"]))
    try:
        images: list[np.ndarray] = []
        client.declare_subscriber(
            "t/head/image_raw/compressed", lambda s: images.append(decode_jpeg(decode_compressed_image(s.payload.to_bytes()).data))
        )
        proc.start()
        wait_for(lambda: len(images) >= 3, what="frames from the process")
        assert images[0].shape == (48, 64, 3)
        assert proc.terminate() == 0
    finally:
        client.close()
        proc.kill()
