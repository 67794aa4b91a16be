"""The OpenCV eye-display driver: commands in over zenoh, the published drawing checked; bad commands rejected."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest
import zenoh

from drivers.eye_display_driver import EyeDisplayConfig, build_eye_display_driver, lit_fraction, render_eyes
from drivers.imaging import decode_jpeg
from drivers.node import NodeConfig
from drivers.protocol import decode_compressed_image, encode_eye_params, encode_float64_array
from drivers.session import session_config
from drivers.testing import DriverProcess, free_port, wait_for
from kinematics.targets import EyeParams

CLOSED = EyeParams(upper_lid=-1.0, lower_lid=1.0)
OPEN = EyeParams()


def test_render_follows_the_eye_params() -> None:
    neutral = render_eyes(OPEN, OPEN)
    assert lit_fraction(neutral, "left") == pytest.approx(lit_fraction(neutral, "right"), abs=0.01) and lit_fraction(neutral, "left") > 0.2
    closed_left = render_eyes(CLOSED, OPEN)
    assert lit_fraction(closed_left, "left") < 0.01 and lit_fraction(closed_left, "right") == pytest.approx(lit_fraction(neutral, "right"))
    half = render_eyes(EyeParams(upper_lid=-0.5), OPEN)
    assert 0.01 < lit_fraction(half, "left") < lit_fraction(neutral, "left")
    small = render_eyes(EyeParams(scale=0.3), OPEN)
    assert lit_fraction(small, "left") < 0.5 * lit_fraction(neutral, "left")

    def centroid(img: np.ndarray, side: str) -> np.ndarray:
        from drivers.eye_display_driver import eye_region

        rows, cols = eye_region(side, img.shape[1], img.shape[0])
        ys, xs = np.nonzero(img[rows, cols].max(axis=2) > 60)
        return np.array([xs.mean(), ys.mean()])

    moved = render_eyes(EyeParams(gaze_x=1.0, gaze_y=1.0), OPEN)
    d = centroid(moved, "left") - centroid(neutral, "left")
    assert d[0] > 10 and d[1] < -10  # towards the robot's left (viewer's right) and up (image y down)


def test_commands_change_the_published_image_bad_ones_are_rejected(pair: tuple[zenoh.Session, zenoh.Session], tmp_path: Path) -> None:
    drv, client = pair
    images: list[np.ndarray] = []
    client.declare_subscriber(
        "t/eye_display/image_raw/compressed", lambda s: images.append(decode_jpeg(decode_compressed_image(s.payload.to_bytes()).data))
    )
    cfg = EyeDisplayConfig(
        node=NodeConfig(name="eyes", namespace="t", watchdog_s=30.0), fps=100.0, snapshot_dir=tmp_path / "snap", snapshot_every_s=0.01
    )
    node = build_eye_display_driver(drv, cfg).start()
    try:
        pub = client.declare_publisher("t/eye_display/commands")
        wait_for(lambda: bool(images), what="the neutral image")
        assert lit_fraction(images[-1], "left") > 0.2 and lit_fraction(images[-1], "right") > 0.2

        def sent_and_seen(left: EyeParams, right: EyeParams, cond: Callable[[np.ndarray], bool]) -> Callable[[], bool]:
            def check() -> bool:
                pub.put(encode_eye_params(left.as_array(), right.as_array()))
                return bool(images) and cond(images[-1])

            return check

        wait_for(
            sent_and_seen(CLOSED, OPEN, lambda im: lit_fraction(im, "left") < 0.01 < lit_fraction(im, "right")), what="left eye closed"
        )
        renders = node.counters.extra["renders"]
        bad = [
            encode_float64_array(np.zeros(11)),  # wrong size
            encode_float64_array(np.r_[np.full(6, np.nan), np.zeros(6)]),  # non-finite
            encode_eye_params(np.array([0.5, 0, 0, 1, 0, 0]), OPEN.as_array()),  # upper_lid outside [-1, 0]
            encode_eye_params(OPEN.as_array(), np.array([0, 0, 0, 0.0, 0, 0])),  # scale outside [0.1, 1]
            b"garbage",
        ]
        for raw in bad:
            pub.put(raw)
        wait_for(lambda: node.counters.rejected_malformed >= 3 and node.counters.rejected_limits >= 2, what="rejections")
        assert node.counters.extra["renders"] == renders  # never drawn
        st = json.loads(next(iter(client.get("t/drivers/eyes/status"))).ok.payload.to_bytes())
        assert st["rejected_malformed"] == 3 and st["rejected_limits"] == 2 and st["device_ok"] is True
        wait_for(lambda: (tmp_path / "snap" / "eye_display.png").is_file(), what="the snapshot")
        snap = cv2.imread(str(tmp_path / "snap" / "eye_display.png"))
        assert snap.shape == (cfg.height, cfg.width, 3)
    finally:
        node.stop()


def test_watchdog_returns_to_neutral_eyes(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    drv, client = pair
    images: list[np.ndarray] = []
    client.declare_subscriber(
        "t/eye_display/image_raw/compressed", lambda s: images.append(decode_jpeg(decode_compressed_image(s.payload.to_bytes()).data))
    )
    node = build_eye_display_driver(
        drv, EyeDisplayConfig(node=NodeConfig(name="eyes", namespace="t", watchdog_s=0.1), fps=100.0, on_timeout="neutral")
    ).start()
    try:
        pub = client.declare_publisher("t/eye_display/commands")
        wait_for(
            lambda: (pub.put(encode_eye_params(OPEN.as_array(), CLOSED.as_array())), node.counters.applied > 0)[1], what="a command applied"
        )
        # No more commands: the watchdog trips and the eyes return to neutral (both open).
        wait_for(lambda: node.counters.watchdog_trips >= 1, what="the watchdog")
        wait_for(lambda: bool(images) and lit_fraction(images[-1], "right") > 0.2, what="neutral eyes")
        assert node.counters.extra["expressions"] >= 1
    finally:
        node.stop()


def test_eyes_cli_process(tmp_path: Path) -> None:
    port = free_port()
    proc = DriverProcess(
        ["eyes", "--listen", f"tcp/127.0.0.1:{port}", "--namespace", "t", "--size", "128x64", "--snapshot-dir", str(tmp_path)]
    )
    client = zenoh.open(session_config(connect=[f"tcp/127.0.0.1:{port}"]))
    try:
        images: list[np.ndarray] = []
        client.declare_subscriber(
            "t/eye_display/image_raw/compressed", lambda s: images.append(decode_jpeg(decode_compressed_image(s.payload.to_bytes()).data))
        )
        proc.start()
        wait_for(lambda: bool(images) and (tmp_path / "eye_display.png").is_file(), what="image and snapshot from the process")
        assert images[0].shape == (64, 128, 3)
        assert proc.terminate() == 0
    finally:
        client.close()
        proc.kill()


def test_watchdog_hold_keeps_the_last_expression(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    drv, client = pair
    node = build_eye_display_driver(
        drv, EyeDisplayConfig(node=NodeConfig(name="eyes", namespace="t", watchdog_s=0.1), fps=100.0, on_timeout="hold")
    ).start()
    try:
        wait_for(lambda: node.counters.extra["renders"] >= 1, what="the neutral drawing")
        pub = client.declare_publisher("t/eye_display/commands")
        wait_for(
            lambda: (pub.put(encode_eye_params(OPEN.as_array(), CLOSED.as_array())), node.counters.applied > 0)[1], what="a command applied"
        )
        wait_for(lambda: node.counters.watchdog_trips >= 1, what="the watchdog")
        wait_for(lambda: node.counters.extra["renders"] >= 2, what="the commanded drawing")
        renders = node.counters.extra["renders"]
        time.sleep(0.05)  # a few render ticks after the trip (not a timing assertion: nothing must change at all)
        assert node.counters.extra["renders"] == renders
    finally:
        node.stop()
