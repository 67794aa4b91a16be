"""kill -9 of a recording process at random moments: finished episodes intact, <= 1 s of the running one lost, recovery reported."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from kinematics.description import RobotDescription
from policy.dataset import LeRobotReader, build_features, validate
from policy.dataset.synthetic import synthetic_row
from teleop_rt.recording.writer import EpisodeWriter

RECORDER = r"""
import json, sys, time
from kinematics.description import load_description
from policy.dataset import build_features
from policy.dataset.synthetic import synthetic_row
from teleop_rt.recording.writer import EpisodeWriter

root = sys.argv[1]
F = build_features(load_description().joint_names)
w = EpisodeWriter(root, F).start()
print(json.dumps({"startup": w.startup_messages}), flush=True)
t = time.monotonic()
for ep, (mood, length) in enumerate([("happy", 8), ("sad", 8), ("fear", 400)]):
    w.begin(mood)
    for k in range(length):
        t += 0.1
        time.sleep(max(0.0, t - time.monotonic()))
        assert w.put(synthetic_row(F, k))
        print(f"row {ep} {k}", flush=True)
    w.end()
    w.wait_journalled()
    print(f"ended {ep}", flush=True)
    w.wait_idle()
    print(f"committed {ep}", flush=True)
"""


def _run_trial(root: Path, kill_after_s: float, out: dict) -> None:
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    proc = subprocess.Popen([sys.executable, "-c", RECORDER, str(root)], stdout=subprocess.PIPE, text=True, env=env)
    lines: list[str] = []
    first = proc.stdout.readline()  # startup done: from here on it records
    out["startup"] = json.loads(first)["startup"]
    timer = threading.Timer(kill_after_s, lambda: proc.send_signal(signal.SIGKILL))
    timer.start()
    for line in proc.stdout:
        lines.append(line.strip())
    proc.wait()
    timer.cancel()
    out["lines"] = lines
    out["rc"] = proc.returncode


def _check_after_kill(root: Path, features: dict, res: dict, where: str, lengths_put: dict[int, int], moods: list[str]) -> EpisodeWriter:
    """What a restart after kill -9 must give: finished episodes intact, the running one cut by <= 1 s, no take mixed."""
    committed = {int(ln.split()[1]) for ln in res["lines"] if ln.startswith("committed")}
    rows_put: dict[int, int] = {}
    for ln in res["lines"]:
        if ln.startswith("row"):
            _, ep, k = ln.split()
            rows_put[int(ep)] = int(k) + 1
    writer = EpisodeWriter(root, features)  # the next start recovers (or discards) what the kill left, and says so
    messages = writer.startup_messages
    assert validate(root) == [], where
    reader = LeRobotReader(root)
    for e in reader.episodes:  # episodes are the takes in order, each only its own rows: no take mixed into another
        i = e["episode_index"]
        assert e["tasks"] == [moods[i]], where
        arr = reader.episode_arrays(i)
        want = np.array([synthetic_row(features, k)["observation.state"] for k in range(e["length"])], dtype=np.float32)
        assert np.allclose(arr["observation.state"], want), where
        if e["teleop/recovered"]:  # cut at the crash: the start says it recovered it
            assert any(m.startswith(f"recovered episode {i} ") for m in messages), (where, messages)
    lengths = {e["episode_index"]: e["length"] for e in reader.episodes}
    for ep in committed:  # finished episodes: all there, untouched
        assert lengths[ep] == lengths_put[ep] and not reader.episodes[ep]["teleop/recovered"], where
    for ep, put in rows_put.items():
        if ep in committed:
            continue
        got = lengths.get(ep, 0)
        if f"ended {ep}" in res["lines"]:  # ended and journalled, killed before its commit finished
            assert got == put, f"{where}: episode {ep} ended with {put} rows, {got} after the restart"
        else:  # <= 1 s (10 rows) lost; a take of one row (killed as it started) is dropped, not kept
            assert put - 10 <= got <= put + 1, f"{where}: episode {ep}: {put} rows put, {got} recovered"
    assert not list((root / ".recording").glob("*.jsonl")), where  # nothing left half-done
    return writer


def test_sigkill_at_random_moments_loses_at_most_one_second(tmp_path: Path, description: RobotDescription) -> None:
    features = build_features(description.joint_names)
    rng = np.random.default_rng()
    kill_times = [float(x) for x in rng.uniform(0.3, 2.6, size=5)]
    results: list[dict] = [{} for _ in kill_times]
    threads = [threading.Thread(target=_run_trial, args=(tmp_path / f"ds{i}", t, results[i])) for i, t in enumerate(kill_times)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(300)
    for i, (t_kill, res) in enumerate(zip(kill_times, results)):
        where = f"trial {i} (kill -9 after {t_kill:.2f} s): {res.get('lines', [])[-3:]}"
        assert res["rc"] == -signal.SIGKILL, where
        root = tmp_path / f"ds{i}"
        writer = _check_after_kill(root, features, res, where, {0: 8, 1: 8, 2: 400}, ["happy", "sad", "fear"])
        # And recording continues after the recovery.
        with writer:
            writer.begin("calm")
            for k in range(3):
                writer.put(synthetic_row(features, k))
            writer.end()
            assert writer.wait_idle()
        assert validate(root) == [] and LeRobotReader(root).episodes[-1]["tasks"] == ["calm"], where


LONG_TAKE = r"""
import json, sys, time
from kinematics.description import load_description
from policy.dataset import build_features
from policy.dataset.synthetic import synthetic_row
from teleop_rt.recording.writer import EpisodeWriter, WriterConfig

root, long_rows = sys.argv[1], int(sys.argv[2])
F = build_features(load_description().joint_names)
w = EpisodeWriter(root, F, WriterConfig(queue_size=long_rows + 16)).start()
print(json.dumps({"startup": w.startup_messages}), flush=True)
w.begin("happy")
for k in range(long_rows):
    assert w.put(synthetic_row(F, k))
print(f"row 0 {long_rows - 1}", flush=True)
w.end()
w.wait_journalled()
print("ended 0", flush=True)
w.begin("sad")  # the long take commits behind; this one journals at once
t, said = time.monotonic(), False
for k in range(400):
    t += 0.1
    time.sleep(max(0.0, t - time.monotonic()))
    assert w.put(synthetic_row(F, k))
    print(f"row 1 {k}", flush=True)
    if w.committed and not said:
        said = True
        print("committed 0", flush=True)
"""


def test_sigkill_during_the_commit_of_a_long_take_keeps_the_next_take(tmp_path: Path, description: RobotDescription) -> None:
    """The next take journals while the long one commits: a kill then loses <= 1 s of it, and the long take is whole."""
    features = build_features(description.joint_names)
    rng = np.random.default_rng()
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    for trial, extra in enumerate(rng.uniform(0.05, 0.8, size=2)):
        root = tmp_path / f"ds{trial}"
        proc = subprocess.Popen([sys.executable, "-c", LONG_TAKE, str(root), "1500"], stdout=subprocess.PIPE, text=True, env=env)
        res: dict = {"startup": json.loads(proc.stdout.readline())["startup"], "lines": []}
        for line in proc.stdout:  # kill -9 a moment after the second take started, while the first commits
            res["lines"].append(line.strip())
            if line.startswith("row 1 0"):
                threading.Timer(float(extra), lambda p=proc: p.send_signal(signal.SIGKILL)).start()
        proc.wait()
        where = f"trial {trial} (kill -9 {extra:.2f} s into the second take): {res['lines'][-3:]}"
        assert proc.returncode == -signal.SIGKILL, where
        _check_after_kill(root, features, res, where, {0: 1500, 1: 400}, ["happy", "sad"])
        assert LeRobotReader(root).episodes[0]["length"] == 1500, where  # the long take: whole, committed or from its finished journal


def test_a_journal_that_cannot_be_used_is_discarded_with_a_message(tmp_path: Path, description: RobotDescription) -> None:
    features = build_features(description.joint_names)
    root = tmp_path / "ds"
    staging = root / ".recording"
    staging.mkdir(parents=True)
    (staging / "garbage.jsonl").write_bytes(b"\x00\x01 not json")
    (staging / "nomood.jsonl").write_text(json.dumps({"journal": "teleop-rt/1", "recording_id": "m", "mood": "joyful"}) + "\n")
    row = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in synthetic_row(features, 0).items()}
    torn = json.dumps({"journal": "teleop-rt/1", "recording_id": "t", "mood": "sad", "start_unix_ns": 1, "source": "operator"}) + "\n"
    one = torn.replace('"t"', '"o"', 1) + json.dumps({"r": row}) + "\n"
    torn += json.dumps({"r": row}) + "\n" + json.dumps({"r": row}) + "\n" + json.dumps({"r": row})[:50]
    (staging / "torn.jsonl").write_text(torn)
    (staging / "one.jsonl").write_text(one)  # a take killed as it started: one row is not a demonstration
    writer = EpisodeWriter(root, features)
    msgs = " | ".join(writer.startup_messages)
    assert "discarded interrupted recording garbage.jsonl: garbage.jsonl: no readable header" in msgs
    assert "discarded interrupted recording nomood.jsonl: unknown mood 'joyful'" in msgs
    assert "recovered episode 0 (sad, 2 rows = 0.2 s) from recording t (interrupted, cut at the crash; 1 torn line(s) dropped)" in msgs
    assert "discarded interrupted recording one.jsonl: 1 usable row(s), fewer than 2" in msgs
    assert sorted(p.name for p in (staging / "discarded").iterdir()) == ["garbage.jsonl", "nomood.jsonl", "one.jsonl"]
    assert validate(root) == []


def test_the_queue_never_blocks_and_counts_overflow(tmp_path: Path, description: RobotDescription) -> None:
    from teleop_rt.recording.writer import WriterConfig

    features = build_features(description.joint_names)
    writer = EpisodeWriter(tmp_path / "ds", features, WriterConfig(queue_size=4))  # thread not started: a stalled writer
    writer.begin("happy")
    accepted = [writer.put(synthetic_row(features, k)) for k in range(10)]
    n = sum(accepted)  # the queue holds 4 items (the begin takes one), and put() returned at once each time
    assert 1 <= n <= 4 and accepted == [True] * n + [False] * (10 - n) and writer.overflows == 10 - n
    assert writer.status()["overflows"] == 10 - n
    writer.end()
    writer.start()
    writer.close()
    e = LeRobotReader(tmp_path / "ds").episodes[0]
    assert e["length"] == n and e["teleop/rows_dropped"] == 10 - n


def test_bad_rows_are_refused_and_the_episode_keeps_recording(tmp_path: Path, description: RobotDescription) -> None:
    features = build_features(description.joint_names)
    with EpisodeWriter(tmp_path / "ds", features) as writer:
        with pytest.raises(ValueError, match="unknown mood 'joyful'"):
            writer.begin("joyful")
        assert not writer.recording
        writer.begin("angry")
        bad = synthetic_row(features, 1)
        bad["operator.head"] = [np.nan] * 7
        missing = synthetic_row(features, 2)
        del missing["action"]
        for row in (synthetic_row(features, 0), bad, missing, synthetic_row(features, 3)):
            writer.put(row)
        writer.end()
        assert writer.wait_idle()
        assert writer.rejected_rows == 2
    e = LeRobotReader(tmp_path / "ds").episodes[0]
    assert e["length"] == 2 and e["teleop/rows_dropped"] == 2 and validate(tmp_path / "ds") == []
