"""The video pipeline in its own process (issue #13): real stand-in process, real video process, real WebSocket operator."""

from __future__ import annotations

import math
import secrets
import threading
from typing import Any

import numpy as np
import pytest
import zenoh

from drivers.protocol import Keys, decode_compressed_image, decode_joint_state
from drivers.session import session_config
from drivers.testing import wait_for
from kinematics.description import load_description
from kinematics.robot_interface import JointState
from teleop_rt.demo.operator_client import OperatorClient, OperatorClientConfig
from teleop_rt.loop import LoopConfig
from teleop_rt.measure.standin import wait_alive
from teleop_rt.operator.server import OperatorLinkConfig
from teleop_rt.runtime import Runtime, RuntimeConfig
from teleop_rt.supervisor import Mode
from teleop_rt.video_link import FrameHopLog
from teleop_rt.video_wire import MAX_CONTROL_BYTES, FrameHops, VideoControl, VideoControlError, VideoKeys
from video.compensation import angle_deg
from video.errors import PacketError
from video.history import JointStateHistory
from video.packet import Flags, FrameHeader, pack_frame, parse_frame, parse_header, restamp_send
from video.sources import guess_intrinsics

HANG_S = 300.0  # hang guards only: nothing here is a timing assertion


# --- the pieces, without processes -----------------------------------------------------------


def engaged_frames(client: OperatorClient) -> list[FrameHeader]:
    """The headers of the frames the client got while the robot was engaged (an operator sample behind, not braked)."""
    headers = [parse_header(f.header) for f in list(client.frames)]
    return [h for h in headers if h.operator_seq >= 0 and not h.flags & Flags.BRAKED]


def wait_for_engaged_frames(client: OperatorClient, n: int) -> list[FrameHeader]:
    """At least ``n`` engaged frames at the client (a hang guard only), then all of them; the client had no error."""
    wait_for(lambda: len(engaged_frames(client)) >= n or client.error is not None, HANG_S, "frames of the engaged robot at the headset")
    assert client.error is None
    return engaged_frames(client)


def _packet(frame_id: int = 7, capture_ns: int = 1_000, send_ns: int = 2_000) -> bytes:
    q = np.array([0.0, 0.0, 0.0, 1.0])
    header = FrameHeader(frame_id, capture_ns, send_ns, guess_intrinsics(64, 48, 70.0), q, q, q, Flags.BRAKED)
    return pack_frame(header, b"\xff\xd8jpeg\xff\xd9")


def test_restamp_send_changes_send_ns_only() -> None:
    data = _packet()
    header, out = restamp_send(data, 123_456_789)
    assert header.send_ns == 123_456_789 and parse_frame(out).header.send_ns == 123_456_789
    assert out[:32] == data[:32] and out[40:] == data[40:] and len(out) == len(data)


@pytest.mark.parametrize(
    "bad",
    [b"", b"TRVF", _packet()[:-1], _packet() + b"x", b"XXXX" + _packet()[4:], _packet()[:4] + b"\x02\x00" + _packet()[6:]],
    ids=["empty", "short", "truncated", "trailing", "magic", "version"],
)
def test_restamp_send_refuses_what_a_client_would(bad: bytes) -> None:
    with pytest.raises(PacketError):
        restamp_send(bad, 1)


def test_control_round_trip() -> None:
    c = VideoControl.of([0.0, 0.0, math.sin(0.2), math.cos(0.2)], 42, -5, 3, True)
    assert VideoControl.decode(c.encode()) == c
    none = VideoControl.of(None, None, None, 1, False)
    assert VideoControl.decode(none.encode()) == none


@pytest.mark.parametrize(
    "raw",
    [
        b"not json",
        b"[]",
        b'{"operator": null, "flags": 0}',
        b'{"operator": null, "flags": 0, "ready": true, "extra": 1}',
        b'{"operator": null, "flags": 4, "ready": true}',
        b'{"operator": null, "flags": true, "ready": true}',
        b'{"operator": null, "flags": 0, "ready": 1}',
        b'{"operator": {"q": [0, 0, 0, 2]}, "flags": 0, "ready": true}',
        b'{"operator": {"q": [0, 0, 0, NaN]}, "flags": 0, "ready": true}',
        b'{"operator": {"q": [0, 0, 1]}, "flags": 0, "ready": true}',
        b'{"operator": {"q": [0, 0, 0, 1], "seq": -1}, "flags": 0, "ready": true}',
        b'{"operator": {"q": [0, 0, 0, 1], "seq": 1e3}, "flags": 0, "ready": true}',
        b'{"operator": {"q": [0, 0, 0, 1], "sent_ns": 99999999999999999999}, "flags": 0, "ready": true}',
        b'{"operator": {"q": [0, 0, 0, 1], "who": 1}, "flags": 0, "ready": true}',
        b" " * (MAX_CONTROL_BYTES + 1),
        b"\xff\xfe",
    ],
)
def test_control_refuses_bad_messages(raw: bytes) -> None:
    with pytest.raises(VideoControlError):
        VideoControl.decode(raw)


def test_frame_hops_round_trip_and_the_log_keeps_the_newest() -> None:
    hops = FrameHops(9, 1, 2, 3, 4)
    assert FrameHops.decode(hops.encode()) == hops and hops.stamps() == (1, 2, 3, 4)
    for raw in (None, b"", hops.encode()[:-1], hops.encode() + b"x"):
        assert FrameHops.decode(raw) is None  # another shape: no stamps, the frame still goes
    log = FrameHopLog(capacity=3)
    for k in range(5):
        log.add((k, *(10 * k + j for j in range(7))))
    cols = log.columns()
    assert list(cols["frame_id"]) == [2, 3, 4] and list(cols["handover_ns"]) == [26, 36, 46]


def test_video_keys_refuse_wildcards() -> None:
    assert VideoKeys().frame == "teleop/video/head/frame"
    for prefix, camera in (("teleop/*", "head"), ("teleop/video", "he/ad"), ("", "head"), ("teleop/video/", "head")):
        with pytest.raises(ValueError):
            VideoKeys(prefix, camera)


# --- the processes -----------------------------------------------------------------------------


class WireRecorder:
    """What the stand-in publishes, heard by a session of the test's own: joint states and image stamps (wire clock)."""

    def __init__(self, endpoint: str) -> None:
        self.keys = Keys("robot")
        self.lock = threading.Lock()
        self.states: list[tuple[int, tuple[str, ...], np.ndarray]] = []
        self.image_stamps: set[int] = set()
        self.session = zenoh.open(session_config(connect=[endpoint]))
        self.subs = [
            self.session.declare_subscriber(self.keys.joint_states, self._on_state),
            self.session.declare_subscriber(self.keys.image("head"), self._on_image),
        ]

    def _on_state(self, sample: zenoh.Sample) -> None:
        msg = decode_joint_state(sample.payload.to_bytes())
        with self.lock:
            self.states.append((msg.stamp_ns, msg.names, np.array(msg.position)))

    def _on_image(self, sample: zenoh.Sample) -> None:
        msg = decode_compressed_image(sample.payload.to_bytes())
        with self.lock:
            self.image_stamps.add(msg.stamp_ns)

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.session.close()


def test_frames_from_the_video_process_carry_their_capture_and_its_death_is_a_fault() -> None:
    description = load_description()
    token = secrets.token_urlsafe(12)
    config = RuntimeConfig(backend="standin", link=OperatorLinkConfig(port=0, token=token), loop=LoopConfig(realtime=False))
    runtime = Runtime(config)
    assert runtime.video is None and runtime.video_process is not None  # the stand-in's layout: video leaves the loop's process
    recorder: WireRecorder | None = None
    client: OperatorClient | None = None
    try:
        runtime.start()
        assert runtime.standin is not None
        recorder = rec = WireRecorder(runtime.standin.endpoint)
        wait_alive(runtime.backend, HANG_S)  # the operator's first sample engages: the robot (and its video) must be there
        # the stand-in encodes its JPEG only while someone subscribes: the recorder's stamps begin when it is heard
        wait_for(lambda: len(rec.image_stamps) >= 2, HANG_S, "the stand-in's JPEG at the recorder")
        client = OperatorClient(
            OperatorClientConfig(url=f"ws://127.0.0.1:{runtime.link.port}", token=token, rate_hz=30.0, log_limit=100_000)
        )
        client.start()

        frames = wait_for_engaged_frames(client, 10)

        # the video process's status reaches the loop's status (and so the headset's)
        def status() -> dict[str, Any]:
            return dict(runtime.last_status or {})

        wait_for(lambda: status().get("video", {}).get("sent", 0) > 0, HANG_S, "the video process's status")
        assert status()["video"]["process"]["alive"] and status()["video"]["source_alive"]
        assert status()["video"]["process"]["realtime"]["requested"] == "off"  # LoopConfig(realtime=False): every child "off"

        # each frame: a capture the stand-in published, the robot camera at that instant, the operator sample it used
        with recorder.lock:
            states, stamps = list(recorder.states), set(recorder.image_stamps)
        history = JointStateHistory(description, capacity=len(states) + 8)
        index = {n: i for i, n in enumerate(description.joint_names)}
        pos = np.array(description.rest, dtype=np.float64)
        for stamp, names, position in sorted(states, key=lambda s: s[0]):
            pos = pos.copy()
            pos[[index[n] for n in names]] = position
            history.append_state(JointState(stamp_ns=stamp, position=pos, velocity=np.zeros_like(pos)))
        sends = dict(client.sends)
        checked = 0
        heard_from = min(stamps)
        frames = [h for h in frames if h.capture_ns >= heard_from]  # captured before the recorder was heard: no stamp to check
        assert len(frames) >= 5
        for h in frames:
            assert h.capture_ns in stamps, "the header's capture time is the camera's own stamp"
            assert h.send_ns >= h.capture_ns
            assert sends.get(h.operator_seq) == h.operator_sent_ns, "the operator sample is one the headset sent"
            if h.flags & Flags.ORIENTATION_HELD or h.capture_ns < states[0][0]:
                continue
            expected = history.orientation_at(h.capture_ns).quaternion
            assert angle_deg(expected, h.q_robot) < 1.0, (h.frame_id, h.flags)
            checked += 1
        assert checked >= 5
        assert all(b.frame_id > a.frame_id for a, b in zip(frames, frames[1:]))
        # each forwarded frame's hops (FrameHops on the frame key), in order on each process's own clock
        log = runtime.video_process.hops.columns()
        rows = {int(f): i for i, f in enumerate(log["frame_id"])}
        for h in frames:
            i = rows[h.frame_id]
            assert log["handover_ns"][i] == h.send_ns and log["capture_ns"][i] == h.capture_ns
            assert h.capture_ns <= log["rendered_ns"][i] <= log["camera_sent_ns"][i], "the stand-in: capture, render, put"
            assert 0 < log["arrival_ns"][i] <= log["encoded_ns"][i] <= log["put_ns"][i], "the video process: arrival, JPEG, put"

        # hostile messages on every video key: refused and counted, the stream goes on
        vp = runtime.video_process
        session = runtime.backend.session  # type: ignore[attr-defined]  # the stand-in's ZenohBackend: it reaches the video process
        keys = vp.keys
        for key, payload in (
            (keys.frame, b"garbage"),
            (keys.frame, _packet()[:-3]),
            (keys.frame, _packet(frame_id=1)),  # valid, but older than what was forwarded
            (keys.robot_head, b"{not json"),
            (keys.robot_head, b'{"type": "status", "stamp_ns": 1}'),
            (keys.status, b"[]"),
            (keys.control, b'{"operator": null, "flags": 9, "ready": true}'),
            (keys.control, b'{"operator": {"q": [0, 0, 0, NaN]}, "flags": 0, "ready": true}'),
        ):
            session.put(key, payload)

        def refused() -> bool:
            st = vp.stats()
            control = vp.status_fields()["video"]["process"].get("control", {})
            return st.refused >= 2 and st.stale >= 1 and st.bad_heads >= 2 and control.get("rejected", 0) >= 2

        wait_for(refused, HANG_S, "the hostile messages refused")
        forwarded = vp.stats().forwarded
        wait_for(lambda: vp.stats().forwarded > forwarded + 5, HANG_S, "frames after the hostile messages")
        for f in list(client.frames):
            parse_header(f.header)  # the headset got frames only (garbage would raise PacketError)

        # the video process dies: the loop holds and says why (the headset's statuses keep it: the restart may be quick)
        runtime.video_process.process.sigkill()
        wait_for(lambda: any("driver.video" in list(m.get("faults") or []) for m in client.statuses()), HANG_S, "the fault at the headset")  # type: ignore[call-overload]  # faults is a JSON list
        assert runtime.loop_error is None and runtime.standin.process.alive

        # ... and is started again on its endpoint: the fault clears, frames flow, the robot waits for a re-engage
        def recovered() -> bool:
            s = status()
            process = s["video"]["process"]
            return process.get("restarts") == 1 and process["alive"] is True and "driver.video" not in s.get("faults", [])

        wait_for(recovered, HANG_S, "the video process restarted")
        process = status()["video"]["process"]
        assert process["last_restart"]["cause"] == "killed by SIGKILL" and process["gave_up"] is False, process
        forwarded = vp.stats().forwarded
        wait_for(lambda: vp.stats().forwarded > forwarded + 5, HANG_S, "frames from the restarted video process")
        assert status()["mode"] == "hold" and runtime.loop.last_decision is not None
        assert runtime.loop.last_decision.mode is Mode.HOLD  # the operator kept sending but did not re-engage
    finally:
        if client is not None:
            client.stop()
        if recorder is not None:
            recorder.close()
        runtime.stop()
    assert not runtime.video_process.alive and runtime.standin is not None and not runtime.standin.process.alive  # no orphans
