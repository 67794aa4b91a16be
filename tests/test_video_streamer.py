"""The streamer: newest frame wins, drops counted, bad input recovered, bounded memory, flags; the service and head stream."""

from __future__ import annotations

import threading
import time
import tracemalloc

import numpy as np
import pytest

from drivers.testing import wait_for
from kinematics.fk import ForwardKinematics
from kinematics.robot_interface import CameraFrame, JointState
from kinematics.rotations import axis_angle_to_quaternion, matrix_to_quaternion, quaternion_angle
from kinematics.support.clock import WireClock
from video.encoder import EncoderConfig, decode_jpeg
from video.head import RobotHeadPublisher
from video.history import JointStateHistory
from video.packet import Flags, parse_frame
from video.service import VideoConfig, VideoService
from video.sources import BackendFrameSource, PushFrameSource, guess_intrinsics
from video.streamer import OperatorHead, VideoStreamConfig, VideoStreamer, robot_flags_from_mode

K = guess_intrinsics(32, 24, 60.0)


def frame(stamp_ns: int, fid: int, image: np.ndarray | None = None) -> CameraFrame:
    img = np.full((24, 32, 3), fid % 256, np.uint8) if image is None else image
    return CameraFrame(stamp_ns=stamp_ns, image=img, camera="head", intrinsics=K, frame_id=fid)


@pytest.fixture
def history(description) -> JointStateHistory:
    h = JointStateHistory(description, capacity=4096)
    for k in range(2000):
        h.append(k * 1_000_000, description.rest)  # 0 .. 2 s
    return h


def lockstep(history, sent, **kw) -> tuple[VideoStreamer, PushFrameSource, list[int]]:
    now = [0]
    src = PushFrameSource()
    streamer = VideoStreamer(src, history, lambda b: sent.append(b) or True, clock=lambda: now[0], wire_clock=WireClock(0), **kw)
    return streamer, src, now


def test_zero_size_and_malformed_frames_are_counted_and_the_stream_recovers(history) -> None:
    sent: list[bytes] = []
    s, _, now = lockstep(history, sent, config=VideoStreamConfig(rate_hz=None))
    now[0] = 10_000_000
    assert s.offer(frame(10_000_000, 1)).outcome == "sent"
    bad = CameraFrame(stamp_ns=20_000_000, image=np.zeros((0, 0, 3), np.uint8), camera="head", intrinsics=K, frame_id=2)
    r = s.offer(bad)
    assert r.outcome == "error" and "zero-size" in (r.error or "")
    wrong = CameraFrame(stamp_ns=30_000_000, image=np.zeros((24, 32), np.uint8), camera="head", intrinsics=K, frame_id=3)
    assert s.offer(wrong).outcome == "error"
    assert s.offer(frame(40_000_000, 4)).outcome == "sent"
    st = s.stats()
    assert st.errors["InvalidFrameError"] == 2 and st.sent == 2
    assert "zero-size" in (st.last_error or "") or "(h, w, 3)" in (st.last_error or "")
    assert [parse_frame(b).header.frame_id for b in sent] == [1, 4]


def test_never_an_older_frame_after_a_newer_one(history) -> None:
    sent: list[bytes] = []
    s, _, now = lockstep(history, sent, config=VideoStreamConfig(rate_hz=None))
    for stamp, fid in ((100, 1), (300, 3), (200, 2), (300, 3), (400, 4)):
        now[0] = stamp * 1_000_000
        s.offer(frame(stamp * 1_000_000, fid))
    assert [parse_frame(b).header.frame_id for b in sent] == [1, 3, 4]
    assert s.stats().stale_rejected == 1
    assert s.stats().dropped == 1  # frame 2 never went out (it came too late)


def test_rate_limit_gives_the_configured_rate_and_counts_the_drops(history) -> None:
    sent: list[bytes] = []
    s, _, now = lockstep(history, sent, config=VideoStreamConfig(rate_hz=30.0))
    n = 120  # 2 s of a 60 fps camera
    for i in range(n):
        t = int(i * 1e9 / 60) + 1
        now[0] = t
        s.offer(frame(t, i + 1))
    st = s.stats()
    assert 58 <= st.sent <= 62
    assert st.dropped == st.rate_skipped == n - st.sent
    ids = [parse_frame(b).header.frame_id for b in sent]
    assert ids == sorted(ids)


def test_no_consumer_means_no_encoding(history) -> None:
    sent: list[bytes] = []
    s, _, now = lockstep(history, sent, consumer_ready=lambda: False, config=VideoStreamConfig(rate_hz=None))
    now[0] = 5_000_000
    r = s.offer(frame(5_000_000, 1))
    assert r.outcome == "no_consumer" and r.correction is not None and not sent
    assert s.stats().no_consumer == 1 and not s.stage_ns("encode").size


def test_failing_callables_are_counted_and_flagged(history) -> None:
    sent: list[bytes] = []

    def boom():
        raise RuntimeError("boom")

    s, _, now = lockstep(history, sent, operator_head=boom, robot_flags=boom, config=VideoStreamConfig(rate_hz=None))
    now[0] = 5_000_000
    assert s.offer(frame(5_000_000, 1)).outcome == "sent"
    h = parse_frame(sent[0]).header
    assert h.flags & Flags.NO_OPERATOR and h.flags & Flags.FAULTED and h.flags & Flags.BRAKED
    assert s.stats().errors["operator_head"] == 1 and s.stats().errors["robot_flags"] == 1

    calls = []

    def flaky_send(data: bytes) -> bool:
        calls.append(data)
        if len(calls) == 1:
            raise ConnectionError("socket gone")
        return True

    s2 = VideoStreamer(PushFrameSource(), history, flaky_send, config=VideoStreamConfig(rate_hz=None), clock=lambda: now[0])
    assert s2.offer(frame(6_000_000, 1)).outcome == "error"
    assert s2.offer(frame(7_000_000, 2)).outcome == "sent"
    assert s2.stats().errors["internal"] == 1


def test_history_gap_holds_the_screen_and_says_so(history, description) -> None:
    sent: list[bytes] = []
    s, _, now = lockstep(
        history,
        sent,
        operator_head=lambda: OperatorHead(axis_angle_to_quaternion([0, 0, 1], 0.2), seq=7, sent_ns=99),
        config=VideoStreamConfig(rate_hz=None),
    )
    now[0] = 1_000_000_000
    s.offer(frame(1_000_000_000, 1))
    now[0] = 5_000_000_000
    s.offer(frame(5_000_000_000, 2))  # 3 s after the newest joint state
    h1, h2 = (parse_frame(b).header for b in sent)
    assert not h1.flags & Flags.ORIENTATION_HELD and h2.flags & Flags.ORIENTATION_HELD
    assert (h1.operator_seq, h1.operator_sent_ns) == (7, 99)
    assert quaternion_angle(h1.q_diff, h2.q_diff) < 1e-6
    assert s.stats().errors["HistoryError"] == 1


def test_header_carries_the_orientation_at_capture_and_the_robot_flags(description) -> None:
    d = description
    neck = d.group_indices("neck")
    h = JointStateHistory(d)
    for k in range(11):
        q = np.array(d.rest)
        q[neck[0]] = 0.015 * k  # 1.5 rad/s in 10 ms steps
        h.append(k * 10_000_000, q)
    sent: list[bytes] = []
    now = [0]
    s = VideoStreamer(
        PushFrameSource(),
        h,
        lambda b: sent.append(b) or True,
        robot_flags=lambda: robot_flags_from_mode("hold"),
        config=VideoStreamConfig(rate_hz=None),
        clock=lambda: now[0],
        wire_clock=WireClock(1000),
    )
    now[0] = 100_000_000
    s.offer(frame(35_000_000, 1))
    hdr = parse_frame(sent[0]).header
    q = np.array(d.rest)
    q[neck[0]] = 0.0525
    fk = ForwardKinematics(d)
    truth = matrix_to_quaternion(fk.frame_transform(q, d.frames.head_camera)[:3, :3])
    assert quaternion_angle(hdr.q_robot, truth) < 1e-6
    assert hdr.capture_ns == 35_000_000 + 1000 and hdr.send_ns == 100_000_000 + 1000
    assert hdr.flags & Flags.BRAKED and not hdr.flags & Flags.FAULTED
    assert robot_flags_from_mode("active") == Flags.NONE and robot_flags_from_mode("fault") & Flags.FAULTED


def test_resolution_and_quality_are_configurable(history) -> None:
    sent: list[bytes] = []
    s, _, now = lockstep(history, sent, config=VideoStreamConfig(rate_hz=None, encoder=EncoderConfig(quality=50, width=16, height=12)))
    now[0] = 5_000_000
    s.offer(frame(5_000_000, 1))
    p = parse_frame(sent[0])
    assert (p.header.intrinsics.width, p.header.intrinsics.height) == (16, 12)
    assert p.header.intrinsics.fx == pytest.approx(K.fx / 2)
    assert decode_jpeg(p.payload).shape == (12, 16, 3)


class SlowLink:
    """The operator link's newest-wins binary slot with a consumer slower than the camera."""

    def __init__(self, delay_s: float) -> None:
        self.delay_s = delay_s
        self._slot: bytes | None = None
        self._cond = threading.Condition()
        self.delivered: list[bytes] = []
        self.superseded = 0
        self._stop = False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def send_binary(self, data: bytes) -> bool:
        with self._cond:
            if self._slot is not None:
                self.superseded += 1
            self._slot = data
            self._cond.notify()
        return True

    def _run(self) -> None:
        while True:
            with self._cond:
                while self._slot is None and not self._stop:
                    self._cond.wait()
                if self._stop:
                    return
                data, self._slot = self._slot, None
            self.delivered.append(data[:200])  # keep the header only
            time.sleep(self.delay_s)

    def close(self) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify()
        self._thread.join(2.0)


def test_slow_consumer_gets_fewer_frames_never_older_ones_and_memory_stays_bounded(description) -> None:
    h = JointStateHistory(description, capacity=256)
    link = SlowLink(delay_s=0.02)
    src = PushFrameSource("fast-camera")
    streamer = VideoStreamer(src, h, link.send_binary, config=VideoStreamConfig(rate_hz=None, wait_timeout_s=0.02))
    k = guess_intrinsics(320, 240, 60.0)
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 255, (240, 320, 3), dtype=np.uint8) for _ in range(4)]
    n_frames = 400
    tracemalloc.start()
    try:
        streamer.start()
        base = None
        for i in range(n_frames):
            t = time.monotonic_ns()
            h.append(t, description.rest)
            src.publish(CameraFrame(stamp_ns=t, image=images[i % 4], camera="head", intrinsics=k, frame_id=i + 1))
            time.sleep(0.001)
            if i == 50:
                base = tracemalloc.get_traced_memory()[0]
        assert wait_for(lambda: streamer.stats().sent > 0)
        time.sleep(0.05)
        grown = tracemalloc.get_traced_memory()[0] - (base or 0)
    finally:
        assert streamer.stop()
        tracemalloc.stop()
        link.close()
    stamps = [int.from_bytes(d[24:32], "little", signed=True) for d in link.delivered]  # capture_ns
    assert len(stamps) >= 2
    assert all(b > a for a, b in zip(stamps, stamps[1:]))  # strictly newer, always
    st = streamer.stats()
    assert len(link.delivered) < n_frames  # the slow consumer got fewer frames
    assert link.superseded > 0 and link.superseded + len(link.delivered) == st.sent  # the link dropped and counted the rest
    assert grown < 8 * 2**20  # 400 frames of 230 kB went through; nothing piles up


def test_a_streamer_slower_than_the_camera_skips_to_the_newest_and_counts(description) -> None:
    h = JointStateHistory(description, capacity=256)
    delivered: list[int] = []

    def blocking_send(data: bytes) -> bool:  # worse than the real link (which never blocks)
        delivered.append(int.from_bytes(data[16:24], "little"))  # frame_id
        time.sleep(0.01)
        return True

    src = PushFrameSource("fast-camera")
    streamer = VideoStreamer(src, h, blocking_send, config=VideoStreamConfig(rate_hz=None, wait_timeout_s=0.02))
    with streamer:
        for i in range(200):
            t = time.monotonic_ns()
            h.append(t, description.rest)
            src.publish(frame(t, i + 1))
            time.sleep(0.001)
        assert wait_for(lambda: bool(delivered) and delivered[-1] == 200)  # the newest frame goes out in the end
    st = streamer.stats()
    assert all(b > a for a, b in zip(delivered, delivered[1:]))
    assert st.sent < 200 and st.dropped > 0
    assert st.sent + st.dropped == 200  # every frame is either sent or counted as dropped


class FakeBackend:
    """Joint states at 1 kHz of a turning neck and 30 fps frames stamped like the stand-in's (the stamp of the state shown)."""

    def __init__(self, description) -> None:
        self.d = description
        self.t0 = time.monotonic_ns()
        self.k = guess_intrinsics(32, 24, 60.0)
        self.neck = description.group_indices("neck")[0]

    def _q(self, t_ns: int) -> np.ndarray:
        q = np.array(self.d.rest)
        q[self.neck] = 0.5 * np.sin((t_ns - self.t0) * 1e-9)
        return q

    def read_state(self) -> JointState:
        t = self.t0 + (time.monotonic_ns() - self.t0) // 1_000_000 * 1_000_000
        return JointState(stamp_ns=t, position=self._q(t), velocity=np.zeros(self.d.n_joints))

    def latest_frame(self, camera: str = "head") -> CameraFrame:
        n = (time.monotonic_ns() - self.t0) // 33_333_333
        t = self.t0 + n * 33_333_333 - 10_000_000  # captured 10 ms before it is available
        return CameraFrame(stamp_ns=int(t), image=np.zeros((24, 32, 3), np.uint8), camera=camera, intrinsics=self.k, frame_id=int(n) + 1)


def test_service_streams_frames_and_robot_head_messages(description) -> None:
    backend = FakeBackend(description)
    packets: list[bytes] = []
    heads: list[dict] = []
    service = VideoService(
        description,
        BackendFrameSource(backend, "head"),  # type: ignore[arg-type]
        send_binary=lambda b: packets.append(b) or True,
        read_state=backend.read_state,
        send_head=lambda m: heads.append(dict(m)) or True,
        operator_head=lambda: axis_angle_to_quaternion([0, 0, 1], 0.1),
        robot_flags=lambda: robot_flags_from_mode("active"),
        config=VideoConfig(head_rate_hz=50.0),
    )
    with service:
        assert wait_for(lambda: len(packets) >= 5 and len(heads) >= 5)
    assert not service.streamer.running
    fk = ForwardKinematics(description)
    for data in packets[1:]:
        h = parse_frame(data).header
        capture = service.wire_clock.from_wire(h.capture_ns)
        truth = matrix_to_quaternion(fk.frame_transform(backend._q(capture), description.frames.head_camera)[:3, :3])
        assert quaternion_angle(h.q_robot, truth) < 1e-5  # the orientation at capture, not at send
    assert heads[-1]["type"] == "robot_head" and not heads[-1]["braked"]
    fields = service.status_fields()
    assert set(fields) >= {"robot_head", "robot_head_stamp_ns", "video_flags", "video"}
    assert fields["video"]["sent"] == service.stats().sent


def test_head_publisher_decimates_and_rate_limits(history) -> None:
    out: list[dict] = []
    now = [0]
    pub = RobotHeadPublisher(
        history, lambda m: out.append(m) or True, rate_hz=50.0, decimation=3, clock=lambda: now[0], wire_clock=WireClock(0)
    )
    for _ in range(9):
        pub.tick()
    assert len(out) == 3
    out.clear()
    for i in range(100):  # 1 s at 100 Hz of calls -> 50 messages
        now[0] = i * 10_000_000
        pub.maybe_publish()
    assert len(out) == 50
    assert out[-1]["stamp_ns"] == 1_999_000_000 and pub.status_fields()["robot_head_stamp_ns"] == 1_999_000_000
    broken = RobotHeadPublisher(history, lambda m: 1 / 0)
    assert broken.publish() is False and broken.errors == 1
