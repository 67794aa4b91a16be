"""The recorder under disk faults and rivals: real limits (RLIMIT_FSIZE -> EFBIG), a real full tmpfs (ENOSPC), real lock files.

What must hold: a refused commit is reported in the status and retried; no
row of one take lands in another; errors are logged rate-limited (no
traceback per row); a second recorder on the same folder is refused before
it touches anything.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import uuid
from pathlib import Path

import numpy as np
import pytest

from kinematics.description import RobotDescription
from policy.dataset import LeRobotReader, build_features, validate
from policy.dataset.lock import DatasetLockedError
from policy.dataset.synthetic import synthetic_row
from teleop_rt.measure.reliability import fill_disk
from teleop_rt.recording.writer import EpisodeWriter, WriterConfig

REPO = Path(__file__).resolve().parents[1]

FSIZE_RECORDER = r"""
import json, resource, sys, time
from kinematics.description import load_description
from policy.dataset import build_features
from policy.dataset.synthetic import synthetic_row
from teleop_rt.recording.writer import EpisodeWriter, WriterConfig

root, limit = sys.argv[1], int(sys.argv[2])
F = build_features(load_description().joint_names)
w = EpisodeWriter(root, F, WriterConfig(queue_size=1100, retry_initial_s=0.05, retry_max_s=0.2)).start()
resource.setrlimit(resource.RLIMIT_FSIZE, (limit, resource.RLIM_INFINITY))  # from here no file may grow past `limit`
def say(what):
    print(json.dumps({"at": what, **w.status()}), flush=True)
def until(cond):
    t = time.monotonic() + 60
    while not cond() and time.monotonic() < t:
        time.sleep(0.01)
w.begin("happy")  # a take too large for the limit: its journal and its data file are refused
for k in range(1000):
    w.put(synthetic_row(F, k))
w.end()
w.wait_journalled()
until(lambda: w.commit_failures >= 1)
say("big take ended")
w.begin("sad")  # a small take after it: committed on its own, with only its own rows
for k in range(5):
    w.put(synthetic_row(F, k))
w.end()
until(lambda: w.dataset.total_episodes == 1 and w.status()["pending_commits"] == 1)
say("small take committed")
resource.setrlimit(resource.RLIMIT_FSIZE, (resource.RLIM_INFINITY, resource.RLIM_INFINITY))  # the limit lifted
w.wait_idle(120)
say("limit lifted")
w.close()
"""


def _episodes_hold_only_their_own_rows(root: Path, features: dict, want: dict[str, int]) -> None:
    reader = LeRobotReader(root)
    got = {e["tasks"][0]: e["length"] for e in reader.episodes}
    assert got == want, got
    for e in reader.episodes:
        arr = reader.episode_arrays(e["episode_index"])
        rows = np.array([synthetic_row(features, k)["observation.state"] for k in range(e["length"])], dtype=np.float32)
        assert np.allclose(arr["observation.state"], rows), f"episode {e['episode_index']} ({e['tasks']}) holds rows of another take"


def test_a_file_size_limit_is_reported_retried_and_never_mixes_takes(tmp_path: Path, description: RobotDescription) -> None:
    features = build_features(description.joint_names)
    root = tmp_path / "ds"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.run(
        [sys.executable, "-c", FSIZE_RECORDER, str(root), str(128 * 1024)], capture_output=True, text=True, env=env, timeout=600
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    status = {s["at"]: s for s in map(json.loads, proc.stdout.splitlines())}
    big = status["big take ended"]
    assert big["error"] and "File too large" in big["error"] and big["pending_commits"] == 1, big
    assert big["journal_failures"] >= 1 and big["commit_failures"] >= 1
    small = status["small take committed"]
    assert small["episodes"] == 1 and small["pending_commits"] == 1 and small["error"], small  # the big one still waits
    lifted = status["limit lifted"]
    assert lifted["episodes"] == 2 and lifted["pending_commits"] == 0 and lifted["error"] is None, lifted
    assert "Traceback" not in proc.stderr  # errors are one line each, rate-limited
    assert proc.stderr.count("File too large") <= 6, proc.stderr[-3000:]
    _episodes_hold_only_their_own_rows(root, features, {"sad": 5, "happy": 1000})
    assert validate(root) == []


def _mount_tmpfs(where: Path, size: str) -> bool:
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    where.mkdir(parents=True)
    return subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)], capture_output=True).returncode == 0


@pytest.fixture
def small_disk(tmp_path: Path):
    mnt = tmp_path / f"mnt-{uuid.uuid4().hex[:6]}"
    if not _mount_tmpfs(mnt, "2m"):
        pytest.skip("needs root and tmpfs to make a real full disk (the RLIMIT_FSIZE test covers the rest)")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def test_a_full_disk_is_reported_and_both_takes_commit_once_space_is_freed(small_disk: Path, description: RobotDescription) -> None:
    features = build_features(description.joint_names)
    root = small_disk / "ds"
    writer = EpisodeWriter(root, features, WriterConfig(queue_size=1000, retry_initial_s=0.05, retry_max_s=0.2)).start()
    try:
        filler = fill_disk(small_disk, 40 * 1024)
        writer.begin("happy")
        for k in range(200):
            writer.put(synthetic_row(features, k))
        writer.end()
        assert writer.wait_journalled()
        writer.begin("sad")
        for k in range(4):
            writer.put(synthetic_row(features, k))
        writer.end()
        assert writer.wait_journalled()
        assert not writer.wait_idle(1.0)  # nothing can be committed on a full disk ...
        st = writer.status()
        assert st["error"] and "No space left on device" in st["error"] and st["pending_commits"] == 2 and st["episodes"] == 0, st
        filler.unlink()  # ... space freed: the retries go through, in order
        assert writer.wait_idle(120)
        st = writer.status()
        assert st["error"] is None and st["pending_commits"] == 0 and st["episodes"] == 2, st
    finally:
        writer.close()
    _episodes_hold_only_their_own_rows(root, features, {"happy": 200, "sad": 4})
    assert validate(root) == []  # no temp file, no journal left behind


def test_closing_on_a_full_disk_leaves_the_take_for_the_next_start(small_disk: Path, description: RobotDescription) -> None:
    features = build_features(description.joint_names)
    root = small_disk / "ds"
    writer = EpisodeWriter(root, features, WriterConfig(retry_initial_s=0.05, retry_max_s=0.2)).start()
    filler = fill_disk(small_disk, 96 * 1024)  # room for the journal (about 2.5 kB a row), not for the commit's files
    writer.begin("curious")
    for k in range(20):
        writer.put(synthetic_row(features, k))
    writer.end()
    writer.close()
    assert any("stays in .recording/" in e for e in writer.errors), list(writer.errors)
    assert any("journal(s) not yet in the dataset" in p for p in validate(root))
    filler.unlink()
    again = EpisodeWriter(root, features)
    assert any(m.startswith("recovered episode 0 (curious, 20 rows") and "(finished)" in m for m in again.startup_messages), (
        again.startup_messages
    )
    again.close()
    _episodes_hold_only_their_own_rows(root, features, {"curious": 20})
    assert validate(root) == []


RIVAL = r"""
import sys
from kinematics.description import load_description
from policy.dataset import build_features
from policy.dataset.lock import DatasetLockedError
from teleop_rt.recording.writer import EpisodeWriter
try:
    EpisodeWriter(sys.argv[1], build_features(load_description().joint_names))
except DatasetLockedError as exc:
    print(f"refused: {exc}")
    sys.exit(3)
print("took it")
"""


def test_a_second_recorder_is_refused_and_touches_nothing(tmp_path: Path, description: RobotDescription) -> None:
    features = build_features(description.joint_names)
    root = tmp_path / "ds"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    with EpisodeWriter(root, features) as first:
        first.begin("happy")
        for k in range(5):
            first.put(synthetic_row(features, k))
        assert first.wait_journalled()
        live = sorted((root / ".recording").glob("*.jsonl"))
        before = {p: p.read_bytes() for p in live}
        rival = subprocess.run([sys.executable, "-c", RIVAL, str(root)], capture_output=True, text=True, env=env, timeout=300)
        assert rival.returncode == 3, rival.stdout + rival.stderr
        assert f"pid {os.getpid()}" in rival.stdout and "in use by" in rival.stdout
        assert {p: p.read_bytes() for p in live} == before  # its start-up repair never ran: the live journal is untouched
        with pytest.raises(DatasetLockedError):  # in the same process too
            EpisodeWriter(root, features)
        first.put(synthetic_row(features, 5))
        first.end()
    _episodes_hold_only_their_own_rows(root, features, {"happy": 6})
    # Released at close: the next recorder takes it without a word about stale locks.
    again = EpisodeWriter(root, features)
    assert not any("stale" in m for m in again.startup_messages)
    again.close()


def test_a_stale_lock_of_a_dead_recorder_is_taken_over(tmp_path: Path, description: RobotDescription) -> None:
    features = build_features(description.joint_names)
    root = tmp_path / "ds"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    dead = subprocess.run(
        [
            sys.executable,
            "-c",
            "import os, sys\n"
            + RIVAL.split("try:")[0]
            + "w = EpisodeWriter(sys.argv[1], build_features(load_description().joint_names))\nos._exit(0)",
            str(root),
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert dead.returncode == 0, dead.stderr
    owner = json.loads((root / ".recording" / "lock").read_text())  # it died holding it (no release)
    writer = EpisodeWriter(root, features)
    assert any(m.startswith(f"took over a stale lock of pid {owner['pid']} on host") for m in writer.startup_messages), (
        writer.startup_messages
    )
    writer.close()


def _cli(argv: list[str]) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run([sys.executable, "-m", "teleop_rt", *argv], capture_output=True, text=True, env=env, timeout=300, cwd=REPO)


def test_validate_reports_leftovers_and_repair_recovers_them(tmp_path: Path, description: RobotDescription) -> None:
    from policy.dataset.journal import JournalWriter

    features = build_features(description.joint_names)
    root = tmp_path / "ds"
    with EpisodeWriter(root, features) as w:  # one finished episode
        w.begin("calm")
        for k in range(3):
            w.put(synthetic_row(features, k))
    # What a kill -9 leaves: a journal without its end line, a temp file of an interrupted metadata write.
    j = JournalWriter(
        root / ".recording" / "20990101T000000-crashed.jsonl",
        {"recording_id": "20990101T000000-crashed", "mood": "fear", "start_unix_ns": 5, "source": "operator", "fps": 10},
    )
    for k in range(4):
        j.append(synthetic_row(features, k), repeated=k == 2)
    j.abandon()
    (root / "meta" / ".tmp-999-info.json").write_text("{")
    problems = validate(root)
    assert any("meta/.tmp-999-info.json: temp file of an interrupted write" in p for p in problems), problems
    assert any(
        ".recording/: 1 journal(s) not yet in the dataset (20990101T000000-crashed.jsonl)" in p and "dataset repair" in p for p in problems
    ), problems
    out = _cli(["dataset", "validate", str(root)])
    assert out.returncode == 1 and "journal(s) not yet in the dataset" in out.stdout
    from policy.dataset.lock import DatasetLock

    with DatasetLock(root):  # refused while a recorder holds the dataset
        busy = _cli(["dataset", "repair", str(root)])
        assert busy.returncode == 2 and "in use by pid" in busy.stderr and "Traceback" not in busy.stderr
    out = _cli(["dataset", "repair", str(root)])
    assert out.returncode == 0, out.stderr
    assert "removed meta/.tmp-999-info.json: interrupted metadata write" in out.stdout
    assert "recovered episode 1 (fear, 4 rows = 0.4 s) from recording 20990101T000000-crashed (interrupted, cut at the crash)" in out.stdout
    assert validate(root) == []
    e = LeRobotReader(root).episodes[1]
    assert e["teleop/recovered"] and e["teleop/rows_repeated"] == 1  # the repeated slot is counted, crash or not
    assert _cli(["dataset", "repair", str(root)]).stdout.strip().endswith("nothing to repair")


def test_autonomous_refuses_record() -> None:
    out = _cli(["autonomous", "--record", "out/never", "--duration", "1", "--no-mood-zenoh"])
    assert out.returncode == 2 and "--record is not supported in autonomous mode" in out.stderr, out.stderr[-2000:]
