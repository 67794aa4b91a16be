"""The video process on the hardware layout: a real camera driver's JPEGs in, compensated frames out.

Processes, all real: ``python -m drivers sim --cameras none`` (the joints), ``python -m drivers camera``
playing a video file (the head camera's CompressedImage + CameraInfo, as hardware sends), and
``python -m teleop_rt.video_process --image compressed`` connected to both; the test's own Zenoh session
plays the runtime's side (the control message in, the frame packets out).
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import zenoh

from drivers.protocol import Keys, decode_compressed_image
from drivers.session import session_config
from drivers.testing import DriverProcess, free_port, wait_for
from teleop_rt.video_wire import VideoControl, VideoKeys
from video.packet import Flags, parse_frame

HANG_S = 120.0


def _write_clip(path: Path, frames: int = 10, size: tuple[int, int] = (160, 120)) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, size)
    for i in range(frames):
        img = np.full((size[1], size[0], 3), 40, dtype=np.uint8)
        cv2.rectangle(img, (10 + 8 * i, 30), (40 + 8 * i, 70), (0, 128, 255), -1)
        writer.write(img)
    writer.release()


def test_the_video_process_streams_a_camera_drivers_frames_with_their_capture_times(tmp_path: Path) -> None:
    clip = tmp_path / "clip.avi"
    _write_clip(clip)
    sim_port, cam_port, video_port = free_port(), free_port(), free_port()
    sim_ep, cam_ep, video_ep = (f"tcp/127.0.0.1:{p}" for p in (sim_port, cam_port, video_port))
    sim = DriverProcess(["sim", "--listen", sim_ep, "--cameras", "none"])
    camera = DriverProcess(
        ["camera", "--listen", cam_ep, "--source", str(clip), "--fps", "30", "--intrinsics", "150,150,79.5,59.5", "--camera", "head"]
    )
    video = DriverProcess(
        ["--listen", video_ep, "--connect", sim_ep, "--connect", cam_ep, "--image", "compressed"], module="teleop_rt.video_process"
    )
    keys, vkeys = Keys("robot"), VideoKeys()
    lock = threading.Lock()
    camera_stamps: set[int] = set()
    packets: list[bytes] = []
    session: zenoh.Session | None = None
    entities: list[Any] = []
    try:
        sim.start()
        camera.start()
        video.start()
        session = zenoh.open(session_config(connect=[video_ep, cam_ep]))

        def on_image(s: zenoh.Sample) -> None:
            with lock:
                camera_stamps.add(decode_compressed_image(s.payload.to_bytes()).stamp_ns)

        def on_frame(s: zenoh.Sample) -> None:
            with lock:
                packets.append(s.payload.to_bytes())

        entities += [session.declare_subscriber(keys.image("head"), on_image), session.declare_subscriber(vkeys.frame, on_frame)]
        control = session.declare_publisher(vkeys.control)
        entities.append(control)
        wait_for(lambda: len(camera_stamps) >= 2, HANG_S, "the camera driver's frames at the test's session")
        head = (0.0, 0.0, 0.0, 1.0)
        message = VideoControl.of(head, seq=5, sent_ns=123, flags=0, ready=True).encode()
        wait_for(lambda: control.put(message) or len(packets) >= 8, HANG_S, "frames from the video process")
        with lock:
            frames = [parse_frame(p) for p in packets]
            stamps = set(camera_stamps)
        ids = [f.header.frame_id for f in frames]
        assert ids == sorted(ids) and len(set(ids)) == len(ids), "newer frames only, each once"
        heard_from = min(stamps)  # frames captured before the test's subscription reached the driver are not in it
        assert sum(f.header.capture_ns >= heard_from for f in frames) >= 5
        for f in frames:
            h = f.header
            assert h.capture_ns >= heard_from - 10**9 and (h.capture_ns in stamps or h.capture_ns < heard_from), (
                "the header's capture time is the camera driver's own stamp"
            )
            assert (h.intrinsics.width, h.intrinsics.height) == (160, 120) and h.intrinsics.fx == 150.0
            assert h.operator_seq == 5 and h.operator_sent_ns == 123
            assert not h.flags & (Flags.NO_OPERATOR | Flags.FAULTED)
        assert any(not f.header.flags & Flags.ORIENTATION_HELD for f in frames), "the robot head at capture from the sim's joint states"
        decoded = cv2.imdecode(np.frombuffer(frames[-1].payload, np.uint8), cv2.IMREAD_COLOR)
        assert decoded is not None and decoded.shape == (120, 160, 3)
    finally:
        for e in reversed(entities):
            e.undeclare()
        if session is not None:
            session.close()
        video.terminate()
        camera.terminate()
        sim.terminate()
    assert not video.alive
