"""``measure chain``: the hop joins on synthetic stamps (known delays in, the same out), and short real runs."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from kinematics.robot_interface import CameraIntrinsics
from teleop_rt.demo.operator_client import Pong, ReceivedFrame
from teleop_rt.measure.chain_analysis import TickLog, analyse, first_frame_at_or_after, head_step_yaw
from teleop_rt.measure.chain_stage import ChainBenchConfig, run_chain_stage
from teleop_rt.video_link import FrameHopLog
from video.packet import HEADER_SIZE, FrameHeader, pack_frame, parse_header

MS = 1_000_000
OFFSET = 5 * MS  # runtime clock - client clock
DRIVER_OFFSET = 7 * MS  # driver clock - runtime clock
IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])


def synthetic_run() -> tuple[ChainBenchConfig, TickLog, list[tuple[int, int]], list[ReceivedFrame], list[Pong]]:
    """A 2 s run at 100 Hz with known delays on every hop (the runtime's realtime == monotonic here)."""
    cfg = ChainBenchConfig(duration_s=2.0, operator_rate_hz=100.0, step_period_s=1.0, step_deg=20.0, settle_deg=2.0)
    n = 200
    sends = [(k, 1_000 * MS + 10 * MS * k) for k in range(n)]
    receive = [sent + OFFSET + 2 * MS for _, sent in sends]  # 2 ms on the way
    ticks = TickLog(2 * n)
    i = 0
    for k in range(n):
        for extra in (3 * MS, 8 * MS):  # two ticks see each sample: only the first one counts
            ticks.tick_ns[i] = receive[k] + extra
            ticks.command_ns[i] = receive[k] + extra + MS // 2
            ticks.seq[i], ticks.receive_ns[i], ticks.active[i] = k, receive[k], True
            ticks.command_seq[i] = i + 1
            if i > 0:  # the state acknowledging the previous command came back 4 ms after it
                ticks.ack_seq[i], ticks.ack_ns[i] = i, ticks.command_ns[i - 1] + 4 * MS
                ticks.ack_sent_ns[i] = ticks.command_ns[i - 1] + 3 * MS // 2 + DRIVER_OFFSET  # sent by the driver 1.5 ms in
            i += 1
    ticks.n = i
    frames = []
    for k in range(0, n, 3):  # a frame every third sample, its correction from that sample
        capture = receive[k] + MS
        send = capture + 6 * MS
        settled = k < 100 or k >= 130  # the step at sample 100 (t = 1 s): the robot camera catches up 0.3 s later
        header = FrameHeader(
            frame_id=k // 3,
            capture_ns=capture,
            send_ns=send,
            intrinsics=CameraIntrinsics(640, 480, 500.0, 500.0, 320.0, 240.0),
            q_robot=IDENTITY,
            q_operator=IDENTITY,
            q_diff=IDENTITY,
            raw_angle_deg=1.0 if settled else 20.0,
            operator_sent_ns=sends[k][1],
            operator_seq=k,
        )
        frames.append(ReceivedFrame(send - OFFSET + 3 * MS // 2, pack_frame(header, b"jpeg")[:HEADER_SIZE]))
    pongs = []
    for j in range(10):  # 1 ms each way, 0.1 ms in the server
        t1 = 900 * MS + j * 100 * MS
        t2 = t1 + OFFSET + MS
        t3 = t2 + MS // 10
        pongs.append(Pong(t1, t2, t3, t3 - OFFSET + MS))
    return cfg, ticks, sends, frames, pongs


def test_known_delays_come_back_on_every_hop() -> None:
    cfg, ticks, sends, frames, pongs = synthetic_run()
    result = analyse(cfg, ticks, sends, frames, pongs, wire_offset_ns=0, counts={}, driver_offset=(DRIVER_OFFSET, 0.2 * MS))
    s = result.samples
    assert result.offset_ms == pytest.approx(5.0) and result.offset_uncertainty_ms == pytest.approx(1.0)
    assert result.driver_offset_ms == pytest.approx(7.0)
    expect = {
        "operator_to_link": 2.0,
        "link_to_tick": 3.0,
        "tick_to_command": 0.5,
        "arrival_to_command": 3.5,
        "command_to_state": 4.0,
        "command_to_driver": 1.5,
        "driver_to_runtime": 2.5,
        "capture_to_socket": 6.0,
        "socket_to_client": 1.5,
        "capture_to_client": 7.5,
    }
    for name, value in expect.items():
        assert np.allclose(s[name], value), (name, s[name][:5])
    assert s["link_to_tick"].size == 200  # one per sample, not per tick
    assert s["command_to_state"].size == 399  # every command but the last, whose ack never came
    # a frame every third sample: a sample waits 0, 1 or 2 samples (10 ms each) for the frame that answers it
    mtp = s["motion_to_photon"]
    assert set(np.round(mtp, 3)) == {10.5, 20.5, 30.5}
    assert s["correction_sample_age"] == pytest.approx(np.full(67, 10.5))
    # a client placing the screen with its current head errs by the step while a frame of the old head is in flight
    err = s["current_head_screen_error"]
    assert set(np.round(err, 6)) == {0.0, 20.0} and np.count_nonzero(err) == 1  # frame 99 arrives after sample 100 was sent
    assert result.report.figures["current_head_screen_error"].unit == "deg"
    # the step at sample 100: the correction answers with frame 102, the robot camera with frame 132
    assert s["step_motion_to_photon"] == pytest.approx([30.5]) and s["view_motion_to_photon"] == pytest.approx([330.5])
    report = result.report
    assert report.ratios["step_motion_to_photon/view_motion_to_photon"] == pytest.approx(30.5 / 330.5)
    assert report.budgets["arrival_to_command.p99"].holds and report.budgets["capture_to_socket.p99"].holds
    assert any("+5.000 ms +/- 1.000 ms" in note for note in report.notes)


def test_without_pongs_the_cross_clock_hops_are_left_out() -> None:
    cfg, ticks, sends, frames, _ = synthetic_run()
    result = analyse(cfg, ticks, sends, frames, [], wire_offset_ns=0, counts={})
    assert "operator_to_link" not in result.samples and "socket_to_client" not in result.samples
    assert "motion_to_photon" in result.samples  # one clock, the client's: needs no offset
    assert any("no pong" in note for note in result.report.notes)


def test_first_frame_at_or_after() -> None:
    frames = np.array([3, 2, 6, 9])  # a late frame carrying an older sample does not answer a newer one
    assert first_frame_at_or_after(frames, np.array([0, 3, 4, 6, 7, 10])).tolist() == [0, 0, 2, 2, 3, -1]
    assert first_frame_at_or_after(np.array([], dtype=np.int64), np.array([1])).tolist() == [-1]


def test_head_steps_alternate() -> None:
    assert head_step_yaw(0.1, 20.0, 2.0) == pytest.approx(np.radians(10.0))
    assert head_step_yaw(2.1, 20.0, 2.0) == pytest.approx(np.radians(-10.0))


@pytest.mark.parametrize(
    "bad",
    [
        {"duration_s": 0.5},
        {"backend": "ros"},
        {"video_process": True, "backend": "sim"},
        {"settle_deg": 30.0},
        {"zenoh_netem": (None, None)},
        {"ping_hz": float("nan")},
    ],
)
def test_bad_config_is_refused(bad: dict) -> None:
    with pytest.raises(ValueError):
        ChainBenchConfig(**bad)


# -- real runs --------------------------------------------------------------------------------------


def test_the_frame_hops_come_back_per_frame() -> None:
    """Known delays on each hop of a frame's way (the video process's log), joined with the frames the client got."""
    cfg, ticks, sends, frames, pongs = synthetic_run()
    headers = [parse_header(f.header) for f in frames]
    delays = {"rendered_ns": 9, "camera_sent_ns": 1, "arrival_ns": 2, "encoded_ns": 3, "put_ns": 1}  # [ms] after the one before
    log: dict[str, list[int]] = {c: [] for c in FrameHopLog.COLUMNS}
    for h in headers + [replace(headers[0], frame_id=10_000)]:  # one frame the client never got: left out
        t = h.capture_ns
        log["frame_id"].append(h.frame_id)
        log["capture_ns"].append(t)
        for name, d in delays.items():
            t += d * MS
            log[name].append(t)
        log["handover_ns"].append(h.send_ns)
    log["rendered_ns"][0] = 0  # an image without a ready time: its render and the hop after it are left out
    result = analyse(cfg, ticks, sends, frames, pongs, 0, {}, None, {k: np.array(v, dtype=np.int64) for k, v in log.items()})
    n = len(frames)
    expected = {"capture_to_rendered": 9.0, "rendered_to_camera_put": 1.0, "camera_put_to_arrival": 2.0, "arrival_to_encoded": 3.0}
    for name, ms in expected.items():
        assert result.samples[name].size == (n - 1 if "rendered" in name else n), name
        np.testing.assert_allclose(result.samples[name], ms, err_msg=name)
    np.testing.assert_allclose(result.samples["encoded_to_put"], 1.0)
    np.testing.assert_allclose(result.samples["put_to_handover"], 6.0 - 16.0)  # the synthetic send is 6 ms after capture
    np.testing.assert_allclose(result.samples["rendered_to_socket"], 6.0 - 9.0)
    assert "capture_to_rendered" in result.report.figures and any("rendered_to_socket" in n for n in result.report.notes)


def test_real_run_in_the_runtime_layout_splits_capture_to_socket_per_frame() -> None:
    """The default: the stand-in and the video pipeline as the runtime's children (teleop-rt demo's layout)."""
    result = run_chain_stage(ChainBenchConfig(duration_s=3.0, realtime=False, step_period_s=1.0), progress=None)
    total = result.samples["capture_to_socket_joined"]  # the frames the client got that were found in the hop log
    assert total.size > 0 and result.counts["frames_received"] > 0
    assert result.counts["frames_without_hops"] == result.samples["capture_to_socket"].size - total.size
    hops = [result.samples[k] for k in ("capture_to_rendered", "rendered_to_camera_put", "camera_put_to_arrival")]
    hops += [result.samples[k] for k in ("arrival_to_encoded", "encoded_to_put", "put_to_handover")]
    assert all(h.size == total.size for h in hops), "every frame the client got has all its stamps"
    np.testing.assert_allclose(np.sum(hops, axis=0), total, atol=1e-6)  # the hops add up to the whole, frame by frame
    assert np.all(result.samples["capture_to_rendered"] > 0) and np.all(result.samples["arrival_to_encoded"] >= 0)
    video_input = result.counts["video_input"]
    assert isinstance(video_input, dict) and video_input["frames_via_shm"] > 0  # the stand-in's frames through shared memory
    assert any("video pipeline in its own process" in n for n in result.report.notes)


def test_real_run_on_the_in_process_stand_in_measures_every_hop() -> None:
    result = run_chain_stage(ChainBenchConfig(duration_s=3.0, backend="sim", realtime=False, step_period_s=1.0), progress=None)
    for name in (
        "operator_to_link",
        "link_to_tick",
        "tick_to_command",
        "arrival_to_command",
        "capture_to_socket",
        "socket_to_client",
        "motion_to_photon",
    ):
        assert result.samples[name].size > 0, name
    assert "command_to_state" not in result.samples  # the in-process stand-in has no acknowledgements
    assert result.counts["frames_received"] > 0 and result.counts["operator_error"] is None
    # one machine, one realtime clock: the ping/pong estimate must contain the true offset, 0
    assert result.offset_ms is not None and abs(result.offset_ms) <= result.offset_uncertainty_ms
    # the client's own clock: a frame can only answer a sample after it was sent
    assert np.all(result.samples["motion_to_photon"] > 0)


def test_cli_with_the_stand_in_as_its_own_process_over_zenoh(tmp_path: Path) -> None:
    out = tmp_path / "chain.json"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "teleop_rt",
            "--log-level",
            "WARNING",
            "measure",
            "chain",
            "--backend",
            "zenoh",
            "--duration",
            "3",
            "--no-realtime",
            "--step-period",
            "1",
            "--json",
            str(out),
        ],
        capture_output=True,
        text=True,
        check=False,
        timeout=240,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    data = json.loads(out.read_text())
    assert data["stage"] == "chain" and "arrival_to_command.p99" in data["budgets"]
    assert data["figures"]["command_to_state"]["n"] > 0  # the driver's states acknowledge the commands
    assert data["figures"]["command_to_driver"]["n"] == data["figures"]["command_to_state"]["n"]  # split at the driver's stamp
    samples = json.loads((tmp_path / "chain_samples.json").read_text())
    assert len(samples["samples"]["command_to_state"]) == data["figures"]["command_to_state"]["n"]
    assert "command_to_state" in proc.stdout and "clock offset driver - runtime" in proc.stdout


@pytest.mark.parametrize(
    ("args", "code", "message"),
    [
        (["--duration", "nan"], 2, "duration"),
        (["--connect", "tcp/127.0.0.1:1"], 2, "connect needs backend 'zenoh'"),
        (["--backend", "zenoh", "--connect", "not an endpoint", "--duration", "2"], 1, "Endpoints must be of the form"),
    ],
)
def test_cli_refuses_bad_flags(args: list[str], code: int, message: str) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "teleop_rt", "measure", "chain", *args], capture_output=True, text=True, check=False, timeout=60
    )
    assert proc.returncode == code and message in proc.stderr and "Traceback" not in proc.stderr, proc.stderr[-2000:]


def test_against_drivers_that_are_already_running() -> None:
    """``--connect``: the chain measured against a driver someone else started (the real robot's path)."""
    from drivers.testing import DriverProcess, free_port

    port = free_port()
    with DriverProcess(["sim", "--listen", f"tcp/127.0.0.1:{port}", "--cameras", "head"]):
        cfg = ChainBenchConfig(duration_s=2.0, backend="zenoh", realtime=False, connect=(f"tcp/127.0.0.1:{port}",), drivers=("sim",))
        result = run_chain_stage(cfg, progress=None)
    assert result.samples["command_to_state"].size > 0 and result.samples["motion_to_photon"].size > 0
    assert result.driver_offset_ms is not None and abs(result.driver_offset_ms) <= result.driver_offset_uncertainty_ms
    assert any("already running at" in note for note in result.report.notes)
    with pytest.raises(ValueError, match="connect"):
        ChainBenchConfig(connect=("tcp/127.0.0.1:1",))  # needs backend zenoh
