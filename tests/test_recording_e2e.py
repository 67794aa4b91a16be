"""Recording end to end: a WebSocket operator -> operator link -> loop on the stand-in -> 10 Hz episode on disk.

The Runtime is wired the way the lead wires it (the loop's source wrapped in
a RecordingSource, the recorder's block merged into the status), without
touching runtime.py. Waits poll with generous deadlines.
"""

from __future__ import annotations

import json
import secrets
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from websockets.sync.client import connect

from drivers.testing import wait_for
from kinematics.description import RobotDescription
from kinematics.rotations import axis_angle_to_quaternion, quaternion_angle
from kinematics.targets import BodyTargets
from policy.dataset import MOODS, LeRobotReader, build_features, validate
from sim_backend import SimBackend, SimConfig
from teleop_rt.demo.trace import OperatorState, v1_sample
from teleop_rt.loop import LoopConfig
from teleop_rt.loop_factory import build_loop
from teleop_rt.operator.sample import BLEND_SHAPES, ControllerInput, OperatorSample, TrackedPose
from teleop_rt.operator.server import OperatorLinkConfig
from teleop_rt.recording import EpisodeWriter, Recorder, RecorderConfig, RecordingSource
from teleop_rt.runtime import Runtime, RuntimeConfig
from teleop_rt.sources import ReplaySource
from teleop_rt.timing import SyntheticClock

HEAD = np.array([0.0, 0.0, 1.6])
IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])
FACE = {name: 0.0 for name in BLEND_SHAPES} | {"DimplerL": 0.3, "DimplerR": 0.25, "BrowLowererL": 0.1}


def operator_state(t: float) -> OperatorState:
    yaw = 0.3 * np.sin(2 * np.pi * t / 2.0)
    q = axis_angle_to_quaternion([0, 0, 1], yaw)
    return OperatorState(HEAD, q, HEAD + [0.30, 0.22, -0.33], IDENTITY, HEAD + [0.32, -0.22, -0.33], IDENTITY, FACE, q, "calm")


def test_an_episode_recorded_through_the_operator_link(tmp_path: Path) -> None:
    token = secrets.token_urlsafe(12)
    config = RuntimeConfig(link=OperatorLinkConfig(port=0, token=token), loop=LoopConfig(realtime=False), stream_cameras=())
    runtime = Runtime(config)
    features = build_features(runtime.description.joint_names)
    writer = EpisodeWriter(tmp_path / "ds", features).start()
    recorder = Recorder(writer, runtime.description, on_change=runtime.link.publish_status)
    # The lead's wiring (runtime.py): wrap the source, merge the recorder's block into the status.
    runtime.loop.source = RecordingSource(runtime.source, recorder, runtime.backend, expression=lambda: runtime.loop.last_expression)
    runtime.loop.status_sink = lambda s: runtime.link.publish_status({**s, "recording": recorder.status()})
    received: list[dict] = []
    with runtime:
        with connect(f"ws://127.0.0.1:{runtime.link.port}") as ws:
            ws.send(json.dumps({"type": "hello", "version": 1, "token": token}))
            assert json.loads(ws.recv(timeout=5))["type"] == "welcome"

            def read() -> None:
                try:
                    while True:
                        msg = ws.recv(timeout=10)
                        if isinstance(msg, str):
                            received.append(json.loads(msg))
                except Exception:  # noqa: BLE001 - the connection closes at the end
                    return

            reader_thread = threading.Thread(target=read, daemon=True)
            reader_thread.start()
            t0 = time.monotonic()
            seq = 0
            sent_at: dict[str, float] = {}
            while (t := time.monotonic() - t0) < 2.4:
                if t > 0.4 and "start" not in sent_at:
                    ws.send(json.dumps({"type": "episode", "action": "start", "mood": "curious"}))
                    sent_at["start"] = t
                if t > 1.9 and "stop" not in sent_at:
                    ws.send(json.dumps({"type": "episode", "action": "stop"}))
                    sent_at["stop"] = t
                ws.send(json.dumps(v1_sample(operator_state(t), seq, time.time_ns(), recentre=seq == 0)))
                seq += 1
                time.sleep(1 / 60)
            assert wait_for(lambda: len(writer.committed) == 1)
            assert wait_for(lambda: any(not m.get("recording", {}).get("active", True) for m in received[-5:] if m.get("type") == "status"))
    writer.close()

    # The headset was told: a status with recording active, then one with it stopped.
    statuses = [m for m in received if m.get("type") == "status" and "recording" in m]
    active = [m["recording"]["active"] for m in statuses]
    assert True in active and active.index(True) < len(active) - 1 - active[::-1].index(True) + 1
    assert active[-1] is False

    assert validate(tmp_path / "ds") == []
    reader = LeRobotReader(tmp_path / "ds")
    assert len(reader) == 1 and reader.episodes[0]["tasks"] == ["curious"] and reader.episodes[0]["teleop/source"] == "operator"
    arr = reader.episode_arrays(0)
    n = len(arr["index"])
    assert 8 <= n <= 25  # ~1.5 s between the brackets at 10 Hz
    # 10 Hz on the loop clock: row k is taken at the first tick at or after t0 + k * 100 ms.
    loop_ns = arr["time.loop_ns"]
    assert np.all(loop_ns - loop_ns[0] >= np.arange(n) * 100_000_000)
    assert abs(np.median(np.diff(loop_ns)) - 100e6) < 5e6
    assert np.allclose(arr["timestamp"], np.arange(n) / 10)
    assert np.all(arr["task_index"] == MOODS.index("curious"))
    # The raw operator signals, in robot axes.
    assert np.all(arr["operator.mood_index"] == MOODS.index("calm"))
    assert np.allclose(arr["operator.blend_shapes"], [FACE[name] for name in BLEND_SHAPES], atol=1e-6)
    assert np.allclose(arr["operator.head"][:, :3], HEAD, atol=1e-6)
    assert np.allclose(arr["operator.right_controller"][:, :3], HEAD + [0.32, -0.22, -0.33], atol=1e-6)
    assert np.all(arr["operator.present"][:, :3]) and np.all(np.diff(arr["operator.seq"]) > 0)
    assert np.all(arr["time.sample_sent_ns"] > 0)
    # Observation and action are consistent robot-side quantities.
    for key in ("observation.state", "action"):
        assert np.allclose(np.linalg.norm(arr[key][:, :4], axis=1), 1.0, atol=1e-5)
    assert np.all(arr["action.hand_active"])
    assert np.all((arr["latency.sample_age_s"] >= 0) & (arr["latency.sample_age_s"] < 1.0))
    assert np.all(arr["observation.target_valid"])  # the stand-in's mouse
    mismatch = [quaternion_angle(a[:4], o[:4]) for a, o in zip(arr["action"], arr["observation.state"])]
    assert np.allclose(arr["latency.head_mismatch_rad"], mismatch, atol=1e-4)
    assert np.any(np.abs(np.diff(arr["observation.joint_position"], axis=0)) > 1e-4)  # the robot moved with the operator


class _Link:
    def __init__(self) -> None:
        self.sample: OperatorSample | None = None

    def latest(self) -> OperatorSample | None:
        return self.sample


class _Inner(ReplaySource):
    """A replay source posing as teleop: it has a link, the sample behind its targets and an event list."""

    def __init__(self, targets, start_ns) -> None:
        super().__init__(targets, start_ns)
        self.link = _Link()
        self.events: list = []

    @property
    def last_sample(self) -> OperatorSample | None:
        return self.link.sample


def _sample(seq: int, receive_ns: int, trigger: float) -> OperatorSample:
    pose = TrackedPose(np.array([0.3, -0.2, 1.2]), IDENTITY)
    return OperatorSample(
        receive_ns, "v1", seq, 1, TrackedPose(HEAD, IDENTITY), None, ControllerInput(pose, trigger=trigger), {}, mood="sad"
    )


def test_lockstep_rows_are_resampled_at_10_hz_on_the_loop_clock(tmp_path: Path, description: RobotDescription) -> None:
    start, period = 5_000_000_000, round(1e9 / 120)
    targets = [BodyTargets(head_orientation=axis_angle_to_quaternion([0, 0, 1], 0.2 * k / 60), stamp_ns=k * 2 * period) for k in range(120)]
    inner = _Inner(targets, start)
    clock = SyntheticClock(start_ns=start, read_ns=1)
    writer = EpisodeWriter(tmp_path / "ds", build_features(description.joint_names)).start()
    notices: list[dict] = []
    recorder = Recorder(writer, description, RecorderConfig(default_mood="happy"), on_change=notices.append)
    tick_times: list[int] = []
    with SimBackend(description, SimConfig(realtime=False)) as sim:
        loop = build_loop(description, sim, RecordingSource(inner, recorder, sim), LoopConfig(rate_hz=120), clock=clock)
        for tick in range(320):
            if tick == 12:
                recorder.start()  # the CLI: default mood
            if tick == 132:
                recorder.stop()
            # A v1 trigger press/release bracket later on (mood from the sample).
            inner.link.sample = _sample(tick, clock.t_ns, trigger=1.0 if 180 <= tick < 300 else 0.0)
            tick_times.append(clock.t_ns)
            loop.tick(clock.t_ns)
            sim.step(1 / 120)
            clock.t_ns += period
    writer.close()
    assert [n["recording_event"]["event"] for n in notices] == ["started", "stopped", "started", "stopped"]
    reader = LeRobotReader(tmp_path / "ds")
    assert [e["tasks"] for e in reader.episodes] == [["happy"], ["sad"]]
    assert [e["teleop/source"] for e in reader.episodes] == ["cli", "trigger"]
    for ep, first_tick in ((0, 12), (1, 180)):
        arr = reader.episode_arrays(ep)
        n = len(arr["index"])
        assert n == 10  # 120 ticks = 1 s = 10 rows
        t0 = tick_times[first_tick]
        times = np.array(tick_times)
        ticks = [int(times[times >= t0 + k * 100_000_000][0]) for k in range(n)]  # first tick at or after each slot
        assert np.array_equal(arr["time.loop_ns"], ticks)
    arr = reader.episode_arrays(0)
    # The action is the target the replay source gave at that tick.
    for k, t_ns in enumerate(arr["time.loop_ns"]):
        i = max(j for j in range(len(targets)) if start + targets[j].stamp_ns <= t_ns)
        assert np.allclose(arr["action"][k, :4], targets[i].head_orientation, atol=1e-6)
    assert validate(tmp_path / "ds") == []


def test_a_start_without_a_mood_is_refused_with_a_notice(tmp_path: Path, description: RobotDescription) -> None:
    writer = EpisodeWriter(tmp_path / "ds", build_features(description.joint_names)).start()
    notices: list[dict] = []
    recorder = Recorder(writer, description, on_change=notices.append)
    with pytest.raises(ValueError, match="without a mood"):
        recorder.start()
    with pytest.raises(ValueError, match="unknown mood 'joyful'"):
        recorder.start("joyful")
    with pytest.raises(ValueError, match="unknown mood"):
        Recorder(writer, description, RecorderConfig(default_mood="joyful"))

    class Event:
        kind, mood = "episode_start", None

    recorder.observe(1, lambda: None, None, [Event()])  # type: ignore[arg-type]
    assert not recorder.recording and notices[-1]["recording_event"]["event"] == "refused"
    assert "no mood" in notices[-1]["recording_event"]["reason"]
    writer.close()
