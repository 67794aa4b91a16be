"""The recorder's writer in its own process (issue #13): real child processes, real files, real Zenoh sessions.

The same snapshots go through the in-process writer and through the writer process: the datasets must hold the
same rows. Hostile messages on the writer's key are refused and counted; a killed writer process is seen; nothing
outlives its parent.
"""

from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zenoh

from drivers.session import session_config
from drivers.testing import wait_for
from kinematics.description import RobotDescription
from kinematics.robot_interface import JointState
from policy.dataset import LeRobotReader, build_features, validate
from policy.dataset.journal import STAGING_DIR
from policy.dataset.lock import DatasetLock, DatasetLockedError
from teleop_rt.recording import EpisodeWriter, Recorder, RecorderConfig, TickSnapshot, WriterConfig
from teleop_rt.recording.synthetic import synthetic_snapshot as _snapshot
from teleop_rt.recording.wire import MAX_MESSAGE_BYTES, WireError, decode_message, encode_row, encode_snapshot, snapshot_object
from teleop_rt.recording.writer_link import WriterProcess

HANG_S = 300.0  # hang guards only
REPO = Path(__file__).resolve().parents[1]
PERIOD = round(1e9 / 120)
START = 7_000_000_000


def _drive(recorder: Recorder, description: RobotDescription) -> None:
    """The same 10 Hz slots, stall and bad value for both writers: two takes, a stalled tick that repeats slots, a NaN state."""
    now = START
    for tick in range(420):
        if tick in (5, 250):
            recorder.start("happy" if tick == 5 else "sad")
        if tick in (200, 400):
            recorder.stop()
        snap = _snapshot(description, tick, now)
        if 96 <= tick <= 104:  # a joint state the in-process writer refuses as malformed (one 10 Hz slot falls in here)
            snap = TickSnapshot(now, JointState(now, np.full(description.n_joints, np.nan), np.zeros(description.n_joints)), None, None)
        recorder.observe(now, lambda s=snap: s)
        now += PERIOD * (40 if tick == 120 else 1)  # a stall of a third of a second: slots repeat


def _record_in_process(root: Path, description: RobotDescription) -> dict:
    writer = EpisodeWriter(root, build_features(description.joint_names)).start()
    recorder = Recorder(writer, description, RecorderConfig(trigger_brackets=False))
    _drive(recorder, description)
    writer.close()
    return recorder.status()


def _record_through_process(root: Path, description: RobotDescription) -> dict:
    writer = WriterProcess(root).start()
    try:
        notices: list[dict] = []
        recorder = Recorder(writer, description, RecorderConfig(trigger_brackets=False), on_change=notices.append)
        _drive(recorder, description)
        assert [n["recording_event"]["event"] for n in notices] == ["started", "stopped", "started", "stopped"]
    finally:
        writer.close()
    assert not writer.alive and writer.process.proc is not None and writer.process.proc.returncode == 0
    return recorder.status()


def test_a_take_through_the_writer_process_is_the_same_dataset_as_in_process(tmp_path: Path, description: RobotDescription) -> None:
    here = _record_in_process(tmp_path / "here", description)
    there = _record_through_process(tmp_path / "there", description)
    for root in (tmp_path / "here", tmp_path / "there"):
        assert validate(root) == [], root
    a, b = LeRobotReader(tmp_path / "here"), LeRobotReader(tmp_path / "there")
    assert len(a) == len(b) == 2
    for ea, eb in zip(a.episodes, b.episodes):
        for col in ("tasks", "length", "teleop/source", "teleop/rows_dropped", "teleop/rows_repeated", "teleop/recovered"):
            assert ea[col] == eb[col], col
    assert a.episodes[0]["teleop/rows_dropped"] == 1 and a.episodes[0]["teleop/rows_repeated"] == 2  # the NaN row, the stall
    for i in range(2):
        ra, rb = a.episode_arrays(i), b.episode_arrays(i)
        assert set(ra) == set(rb)
        for key in ra:
            assert np.array_equal(ra[key], rb[key]), f"episode {i}: {key} differs"
    for name in ("episodes", "overflows", "rejected_rows", "repeated_rows", "pending_commits", "error"):
        assert here[name] == there[name], (name, here[name], there[name])
    assert here["rejected_rows"] == 1 and here["episodes"] == 2


# --- the wire, without processes ----------------------------------------------------------------------------------


def test_messages_round_trip_and_bad_ones_are_refused(description: RobotDescription) -> None:
    snap = _snapshot(description, 11, START)
    body = encode_snapshot(snap)
    msg = decode_message(encode_row(3, "20260101T000000-abcdef01", 4, True, body), description.n_joints)
    assert (msg.kind, msg.n, msg.k, msg.repeated) == ("row", 3, 4, True)
    assert msg.snap is not None and snapshot_object(msg.snap) == snapshot_object(snap)
    with pytest.raises(ValueError):
        encode_snapshot(TickSnapshot(1, JointState(1, np.full(description.n_joints, np.inf), np.zeros(description.n_joints)), None, None))


def _bad_messages(description: RobotDescription, rid: str) -> list[bytes]:
    good = json.loads(encode_row(1, rid, 0, False, encode_snapshot(_snapshot(description, 1, START))))

    def variant(path: list[str], value: object) -> bytes:
        obj = json.loads(json.dumps(good))
        node = obj
        for p in path[:-1]:
            node = node[p]
        node[path[-1]] = value
        return json.dumps(obj).encode()

    return [
        b"not json",
        b"\xff\xfe",
        b"[]",
        b"{" * 100_000,
        b" " * (MAX_MESSAGE_BYTES + 1),
        variant(["v"], 2),
        variant(["type"], "drop_table"),
        variant(["n"], -1),
        variant(["n"], True),
        variant(["rid"], "../../etc"),
        variant(["rid"], "not-the-running-take"),  # a row of another take
        variant(["snap", "state", "position"], [0.0] * (description.n_joints - 1)),
        variant(["snap", "state", "position", 0], 1e400),  # json.dumps writes Infinity
        variant(["snap", "targets", "head"], [0, 0, 0, 2]),  # not a unit quaternion
        variant(["snap", "targets", "left_eye", 3], 5.0),  # eye scale out of range
        variant(["snap", "target_pose"], [99.0, 0, 0, 0, 0, 0, 1]),  # a target 99 m away
        variant(["snap", "sample", "mood"], "joyful"),
        variant(["snap", "sample", "seq"], "7"),
        variant(["snap", "extra"], 1),
        json.dumps({"v": 1, "type": "begin", "n": 9, "rid": "x1", "mood": "joyful", "source": "cli", "start_unix_ns": 1}).encode(),
        json.dumps({"v": 1, "type": "end", "n": 9, "rid": rid, "rows": -3, "dropped": 0}).encode(),
        b'{"v": 1, "type": "row", "n": NaN}',
    ]


def test_every_bad_message_is_a_wire_error(description: RobotDescription) -> None:
    for i, raw in enumerate(_bad_messages(description, "20260101T000000-abcdef01")):
        if i == 10:  # a well-formed row of another take: only the writer knows it is not the running one
            continue
        with pytest.raises(WireError):
            decode_message(raw, description.n_joints)


# --- the process ------------------------------------------------------------------------------------------------


def test_bad_messages_at_the_writers_key_are_refused_counted_and_change_nothing(tmp_path: Path, description: RobotDescription) -> None:
    root = tmp_path / "ds"
    writer = WriterProcess(root).start()
    session = zenoh.open(session_config(connect=[writer.endpoint]))
    try:
        recorder = Recorder(writer, description, RecorderConfig(trigger_brackets=False))
        now = START
        recorder.start("calm")
        for tick in range(60):
            recorder.observe(now, lambda t=tick, n=now: _snapshot(description, t, n))
            now += PERIOD
        rid = writer.recording_id
        assert rid is not None
        bad = _bad_messages(description, rid)
        pub = session.declare_publisher(writer.keys.input, congestion_control=zenoh.CongestionControl.BLOCK)  # none dropped here
        wait_for(lambda: pub.matching_status.matching, HANG_S, "the writer's subscriber seen by the test's session")
        for raw in bad:
            pub.put(raw)
        st = wait_for(
            lambda: (s := writer.status())["process"]["rejected"] >= len(bad) and s, HANG_S, "the refusals counted", lambda: writer.status()
        )
        assert st["process"]["last_refused"] and st["error"] is None
        for tick in range(60, 120):
            recorder.observe(now, lambda t=tick, n=now: _snapshot(description, t, n))
            now += PERIOD
        recorder.stop()
        recorder.observe(now, lambda: _snapshot(description, 0, now))
    finally:
        session.close()
        writer.close()
    assert validate(root) == []
    reader = LeRobotReader(root)
    # every bad message was refused and changed nothing: one take, the loop's own 10 rows (1 s at 10 Hz)
    assert len(reader) == 1 and reader.episodes[0]["tasks"] == ["calm"]
    assert reader.episodes[0]["length"] == 10 and reader.episodes[0]["teleop/rows_dropped"] == 0


def test_the_dataset_lock_refusal_and_a_disk_error_come_through_the_process(tmp_path: Path, description: RobotDescription) -> None:
    root = tmp_path / "ds"
    with DatasetLock(root):
        with pytest.raises(DatasetLockedError, match="in use by pid"):
            WriterProcess(root).start()
    writer = WriterProcess(root, config=WriterConfig(queue_size=1024)).start()  # the 300 rows come at once, not at 10 Hz
    try:
        assert writer.process.proc is not None
        pid = writer.process.proc.pid
        resource.prlimit(pid, resource.RLIMIT_FSIZE, (32 * 1024, resource.RLIM_INFINITY))  # the child's files: 32 kB at most
        recorder = Recorder(writer, description, RecorderConfig(trigger_brackets=False))
        now = START
        recorder.start("fear")
        for tick in range(12 * 300):  # 30 s of rows: far more than 32 kB of journal and of parquet
            recorder.observe(now, lambda t=tick, n=now: _snapshot(description, t, n))
            now += PERIOD
        recorder.stop()
        recorder.observe(now, lambda: _snapshot(description, 0, now))
        st = wait_for(lambda: (s := recorder.status())["error"] and s, HANG_S, "the disk error in the recording status")
        assert "File too large" in st["error"], st
        resource.prlimit(pid, resource.RLIMIT_FSIZE, (resource.RLIM_INFINITY, resource.RLIM_INFINITY))  # space again
        wait_for(lambda: recorder.status()["episodes"] == 1 and recorder.status()["error"] is None, HANG_S, "the commit after the retry")
    finally:
        writer.close()
    assert validate(root) == [] and LeRobotReader(root).episodes[0]["length"] == 300


def test_a_killed_writer_process_stops_the_take_and_refuses_the_next(tmp_path: Path, description: RobotDescription) -> None:
    root = tmp_path / "ds"
    writer = WriterProcess(root).start()
    notices: list[dict] = []
    recorder = Recorder(writer, description, RecorderConfig(trigger_brackets=False), on_change=notices.append)
    now = START
    try:
        recorder.start("bored")
        for tick in range(120):
            recorder.observe(now, lambda t=tick, n=now: _snapshot(description, t, n))
            now += PERIOD
        wait_for(lambda: writer.status()["process"]["received"] >= 5, HANG_S, "rows at the writer")
        # received is not yet journalled: the recovery below needs rows in the journal file when the child dies
        journal = root / STAGING_DIR / f"{writer.recording_id}.jsonl"
        wait_for(lambda: journal.exists() and journal.read_text().count('{"r"') >= 5, HANG_S, "rows in the journal")
        os.kill(writer.process.proc.pid, signal.SIGKILL)  # type: ignore[union-attr]  # started: it has a process
        wait_for(lambda: writer.failed, HANG_S, "the dead writer seen")
        recorder.observe(now, lambda: _snapshot(description, 0, now))
        assert not recorder.recording
        assert notices[-1]["recording_event"]["event"] == "stopped" and "died" in notices[-1]["recording_event"]["reason"]
        # the token goes while the child exits: the OS may not have reaped it yet when the loss is seen
        wait_for(lambda: recorder.status()["writer_process"]["alive"] is False, HANG_S, "the dead writer reaped")
        assert "recording writer process died" in recorder.status()["error"]
        recorder.start("calm")
        recorder.observe(now + PERIOD, lambda: _snapshot(description, 0, now))
        assert not recorder.recording and notices[-1]["recording_event"]["event"] == "refused"
        assert "died" in notices[-1]["recording_event"]["reason"]
    finally:
        writer.close()
    # The crash semantics of today: the next writer recovers the take's journal.
    again = EpisodeWriter(root, build_features(description.joint_names))
    try:
        assert any(m.startswith("recovered episode 0 (bored") for m in again.startup_messages), again.startup_messages
        assert any("took over a stale lock" in m for m in again.startup_messages)
    finally:
        again.close()
    assert validate(root) == []


PARENT = r"""
import sys, time
from teleop_rt.recording.synthetic import synthetic_snapshot as _snapshot
from teleop_rt.recording.writer_link import WriterProcess
w = WriterProcess(sys.argv[1]).start()
print(w.process.proc.pid, flush=True)
time.sleep(600)
"""


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


@pytest.mark.parametrize("how", [signal.SIGKILL, signal.SIGTERM])
def test_the_writer_process_never_outlives_its_parent(tmp_path: Path, how: signal.Signals) -> None:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    parent = subprocess.Popen([sys.executable, "-c", PARENT, str(tmp_path / "ds")], stdout=subprocess.PIPE, text=True, env=env, cwd=REPO)
    try:
        assert parent.stdout is not None
        child = int(parent.stdout.readline())
        assert _alive(child)
        parent.send_signal(how)
        parent.wait(HANG_S)
        wait_for(lambda: not _alive(child), HANG_S, "the writer process gone with its parent")
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait(HANG_S)


# --- the runtime ------------------------------------------------------------------------------------------------


def test_the_runtime_records_through_its_writer_process_and_sees_it_die(tmp_path: Path) -> None:
    from teleop_rt.loop import LoopConfig
    from teleop_rt.operator.server import OperatorLinkConfig
    from teleop_rt.runtime import Runtime, RuntimeConfig

    root = tmp_path / "ds"
    config = RuntimeConfig(
        link=OperatorLinkConfig(port=0, token="t" * 16),
        loop=LoopConfig(realtime=False),
        stream_cameras=(),
        dataset=root,
        mood="happy",
        recording_process=True,
    )
    runtime = Runtime(config)
    assert isinstance(runtime.writer, WriterProcess) and runtime.recorder is not None
    recorder = runtime.recorder
    try:
        runtime.start()
        recorder.start()
        wait_for(lambda: recorder.status()["rows"] >= 10, HANG_S, "rows of the first take")
        recorder.stop()
        wait_for(lambda: (runtime.last_status or {}).get("recording", {}).get("episodes") == 1, HANG_S, "the take committed, in the status")
        recorder.start("sad")
        wait_for(lambda: recorder.status()["rows"] >= 5, HANG_S, "rows of the second take")
        ticks = runtime.loop.timer.stats().ticks
        runtime.writer.process.sigkill()

        def seen() -> dict | None:
            rec = dict((runtime.last_status or {}).get("recording") or {})
            return rec if rec.get("error") and not rec.get("active") else None

        rec = wait_for(seen, HANG_S, "the dead writer process in the runtime's status")
        assert "recording writer process died" in rec["error"] and rec["writer_process"]["alive"] is False
        wait_for(lambda: runtime.loop.timer.stats().ticks > ticks + 100, HANG_S, "the loop ticking on")
        assert runtime.loop_error is None
    finally:
        runtime.stop()
    assert not runtime.writer.alive
    assert validate(root) == [] or any("journal(s) not yet in the dataset" in p for p in validate(root))
    again = EpisodeWriter(root, build_features(runtime.description.joint_names))  # the killed take: recovered
    try:
        assert any(m.startswith("recovered episode 1 (sad") for m in again.startup_messages), again.startup_messages
    finally:
        again.close()


def test_serve_exits_2_when_the_dataset_is_in_use(tmp_path: Path) -> None:
    from tests.helpers import run_cli

    root = tmp_path / "ds"
    with DatasetLock(root):
        out = run_cli(
            "serve", "--record", str(root), "--recording-process", "--token", "t" * 16, "--duration", "5", "--no-realtime", timeout=HANG_S
        )
    assert out.returncode == 2 and "in use by pid" in out.stderr and "Traceback" not in out.stderr, out.stderr[-2000:]


def test_ctrl_c_stops_serve_and_its_writer_process_in_order(tmp_path: Path) -> None:
    """Ctrl-C reaches the whole process group: the writer waits for the runtime's orderly stop, then goes with it."""
    root = tmp_path / "ds"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    args = [sys.executable, "-m", "teleop_rt", "serve", "--record", str(root), "--recording-process", "--token", "t" * 16]
    serve = subprocess.Popen(
        [*args, "--no-realtime", "--no-panel"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        cwd=REPO,
        start_new_session=True,
    )
    try:
        assert serve.stdout is not None
        assert "serving on" in serve.stdout.readline()  # started: the writer process is up (it starts first)
        children = {
            int(x) for x in subprocess.run(["ps", "-o", "pid=", "--ppid", str(serve.pid)], capture_output=True, text=True).stdout.split()
        }
        assert children and all(_alive(c) for c in children)
        os.killpg(serve.pid, signal.SIGINT)  # what a terminal's Ctrl-C does
        _, err = serve.communicate(timeout=HANG_S)
        assert serve.returncode == 0, err[-2000:]
        assert "writer process died" not in err, err[-2000:]  # it stopped after the runtime, not on the Ctrl-C itself
        wait_for(lambda: not any(_alive(c) for c in children), HANG_S, "no child left")
    finally:
        if serve.poll() is None:
            os.killpg(serve.pid, signal.SIGKILL)
            serve.wait(HANG_S)
    assert validate(root) == []


def test_measure_recording_reports_both_writers_interleaved() -> None:
    from teleop_rt.measure.recording_stage import run_recording_stage

    report = run_recording_stage(rows=20)
    assert report.baselines["in_process_writer_row_cpu_us"].n == 20 and report.figures["process_total_row_cpu_us"].n == 20
    assert len(report.ratios) == 2 and all(r > 0 for r in report.ratios.values())
    assert any("20 of 20 heard" in n for n in report.notes) and any("load average" in n for n in report.notes)


def test_a_discarded_take_leaves_nothing_behind(tmp_path: Path, description: RobotDescription) -> None:
    from teleop_rt.recording.recorder import RowBuilder, _PendingRow

    root = tmp_path / "ds"
    builder = RowBuilder(description)
    with WriterProcess(root) as writer:
        writer.begin("angry")
        for k in range(8):
            assert writer.put(_PendingRow(builder, _snapshot(description, 12 * k, START + k * 100_000_000)))
        wait_for(lambda: writer.status()["process"]["received"] >= 9, HANG_S, "the take at the writer")
        writer.discard()
        writer.begin("calm")
        for k in range(3):
            writer.put(_PendingRow(builder, _snapshot(description, 12 * k, START + k * 100_000_000)))
    reader = LeRobotReader(root)
    assert [e["tasks"] for e in reader.episodes] == [["calm"]] and reader.episodes[0]["length"] == 3
    assert validate(root) == [] and not list((root / ".recording").glob("*.jsonl"))
