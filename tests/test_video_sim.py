"""The stand-in's head camera through the streamer: frames stamped with the state they show, orientation at capture."""

from __future__ import annotations

import numpy as np
import pytest

from kinematics.fk import ForwardKinematics
from kinematics.robot_interface import JointCommand
from kinematics.rotations import matrix_to_quaternion, quaternion_angle
from sim_backend import SimBackend, SimConfig
from video.encoder import decode_jpeg
from video.history import JointStateHistory
from video.packet import parse_frame
from video.sources import BackendFrameSource
from video.streamer import VideoStreamConfig, VideoStreamer


@pytest.fixture(scope="module")
def sim(description):
    backend = SimBackend(description, SimConfig(realtime=False, width=160, height=120))
    backend.connect()
    yield backend
    backend.disconnect()


def test_head_camera_frames_carry_the_neck_orientation_at_capture(sim, description) -> None:
    d = description
    history = JointStateHistory(d)
    sent: list[bytes] = []
    source = BackendFrameSource(sim, "head")
    streamer = VideoStreamer(source, history, lambda b: sent.append(b) or True, config=VideoStreamConfig(rate_hz=None))
    neck = d.group_indices("neck")
    target = np.array(sim.read_state().position)
    target[neck[0]] = 0.6  # a turn the neck needs ~0.4 s for at 1.5 rad/s
    zero = np.zeros(d.n_joints)
    history.append_state(sim.read_state())
    rendered = []
    for _ in range(12):
        sim.send_command(JointCommand(stamp_ns=sim.read_state().stamp_ns, position=target, velocity=zero))
        for _ in range(10):  # 40 ms of physics in 4 ms state steps, every state into the history
            sim.step(0.004)
            history.append_state(sim.read_state())
        rendered.append((sim.render("head"), np.array(sim.read_state().position)))
        result = streamer.step()
        assert result.outcome == "sent", result
    fk = ForwardKinematics(d)
    yaws = []
    for data, (frame, q) in zip(sent, rendered):
        p = parse_frame(data)
        truth = matrix_to_quaternion(fk.frame_transform(q, d.frames.head_camera)[:3, :3])
        assert quaternion_angle(p.header.q_robot, truth) < 1e-6  # the stand-in stamps a frame with the state it shows
        assert p.header.frame_id == frame.frame_id
        assert decode_jpeg(p.payload).shape == (120, 160, 3)
        yaws.append(q[neck[0]])
    assert max(yaws) - min(yaws) > 0.2  # the neck really turned during the stream
    assert streamer.stats().errors == {}
