"""``teleop-rt measure reliability``: the recorder under kill -9, file-size limits and a full disk; the link under fuzz.

A bounded campaign (figures for the README's "Reliability" section):

* ``--kills N`` trials: a recorder process (the real :class:`EpisodeWriter`,
  synthetic 10 Hz rows) records short takes and a long one (``--long-rows``,
  put at once, so that its commit takes seconds) followed at once by the
  next take; it is killed with SIGKILL at a random moment, a third of the
  trials right after the long take ended (during its commit). A restart then
  must give: every finished episode intact, the running take cut by at most
  1 s (10 rows), no take's rows in another episode, ``validate`` clean.
* ``--fsize-runs N``: a recorder under ``RLIMIT_FSIZE`` (EFBIG): how long
  from the first refused write to the status saying so (polled at the
  runtime's 4 Hz status rate), and after the limit is lifted every take
  committed with only its own rows.
* ``--enospc-runs N``: the same on a real full disk (a small tmpfs; needs root,
  skipped otherwise).
* ``--fuzz N``: :func:`teleop_rt.measure.fuzz.run_campaign`.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

_REPO = Path(__file__).resolve().parents[2]

_KILL_CHILD = r"""
import json, sys, time
from kinematics.description import load_description
from policy.dataset import build_features
from policy.dataset.synthetic import synthetic_row
from teleop_rt.recording.writer import EpisodeWriter, WriterConfig

root, long_rows = sys.argv[1], int(sys.argv[2])
F = build_features(load_description().joint_names)
w = EpisodeWriter(root, F, WriterConfig(queue_size=long_rows + 64)).start()
print("ready", flush=True)
t = time.monotonic()
plan = [("happy", 8, False), ("angry", long_rows, True), ("sad", 30, False), ("fear", 400, False)]
for ep, (mood, n, burst) in enumerate(plan):
    w.begin(mood)
    for k in range(n):
        if not burst:
            t += 0.1
            time.sleep(max(0.0, t - time.monotonic()))
        w.put(synthetic_row(F, k))
        if not burst:
            print(f"row {ep} {k}", flush=True)
    if burst:
        print(f"row {ep} {n - 1}", flush=True)
    w.end()
    w.wait_journalled()
    print(f"ended {ep}", flush=True)
    t = time.monotonic()
"""

_MOODS = ["happy", "angry", "sad", "fear"]

_FAULT_CHILD = r"""
import json, os, resource, sys, time
from pathlib import Path
from kinematics.description import load_description
from policy.dataset import build_features
from policy.dataset.synthetic import synthetic_row
from teleop_rt.recording.writer import EpisodeWriter, WriterConfig

root, limit, filler = sys.argv[1], int(sys.argv[2]), sys.argv[3]
F = build_features(load_description().joint_names)
w = EpisodeWriter(root, F, WriterConfig(retry_initial_s=0.1, retry_max_s=0.5)).start()
if limit:
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, resource.RLIM_INFINITY))
puts, seen, since = [], None, None
w.begin("happy")
t = next_status = time.monotonic()
for k in range(200):  # 20 s at 10 Hz; the disk refuses the journal on the way
    t += 0.1
    while time.monotonic() < t:
        if seen is None and time.monotonic() >= next_status:  # what the runtime's 4 Hz status would carry
            next_status += 0.25
            if w.status()["error"]:
                seen, since = time.monotonic(), w.error_since
        time.sleep(0.005)
    puts.append(time.monotonic())
    w.put(synthetic_row(F, k))
    if seen is not None and k > 40:
        break
w.end()
w.begin("sad")
for k in range(5):
    w.put(synthetic_row(F, k))
w.end()
w.wait_journalled()
time.sleep(1.0)
err = w.status()["error"]
if limit:
    resource.setrlimit(resource.RLIMIT_FSIZE, (resource.RLIM_INFINITY, resource.RLIM_INFINITY))
else:
    os.unlink(filler)
ok = w.wait_idle(120)
st = w.status()
w.close()
print(json.dumps({"seen": seen, "since": since, "error": err, "committed_after": ok, "final": st}), flush=True)
"""


@dataclass
class KillTrial:
    kill_after_s: float
    during_long_commit: bool
    finished_damaged: int = 0
    rows_lost: int = 0  # of the take running at the kill
    mixed: int = 0
    invalid: int = 0
    note: str = ""


@dataclass
class FaultRun:
    kind: str
    notice_delay_s: float | None  # first refused write -> the status says so
    mixed: int = 0
    lost_takes: int = 0
    note: str = ""


@dataclass
class ReliabilityReport:
    kills: list[KillTrial] = field(default_factory=list)
    faults: list[FaultRun] = field(default_factory=list)
    fuzz: Any = None
    skipped: list[str] = field(default_factory=list)

    def lines(self) -> list[str]:
        out = []
        if self.kills:
            k = self.kills
            during = sum(t.during_long_commit for t in k)
            lost = [t.rows_lost for t in k]
            out.append(f"kill -9: {len(k)} trials ({during} during the commit of a long take)")
            out.append(
                f"  finished episodes damaged: {sum(t.finished_damaged for t in k)}; takes mixed: {sum(t.mixed for t in k)}; invalid datasets: {sum(t.invalid for t in k)}"
            )
            out.append(f"  rows lost of the running take: max {max(lost)} ({max(lost) / 10:.1f} s), median {float(np.median(lost)):.0f}")
            burst = [t for t in k if t.note.startswith("killed during the long take")]
            out.append(
                f"  {len(burst)} trial(s) killed while the long take's rows were queued all at once (a test artefact; not counted as loss)"
            )
            out += [f"  ! {t.note}" for t in k if t.note and t not in burst]
        for kind in ("EFBIG", "ENOSPC"):
            runs = [f for f in self.faults if f.kind == kind]
            if not runs:
                continue
            delays = [f.notice_delay_s for f in runs if f.notice_delay_s is not None]
            told = f"median {np.median(delays):.2f} s, max {max(delays):.2f} s" if delays else "never"
            out.append(
                f"{kind}: {len(runs)} run(s): operator told (status error) {told} after the first refused write; "
                f"takes mixed: {sum(f.mixed for f in runs)}; takes lost: {sum(f.lost_takes for f in runs)}"
            )
            out += [f"  ! {f.note}" for f in runs if f.note]
        out += [f"skipped: {s}" for s in self.skipped]
        if self.fuzz is not None:
            out += self.fuzz.lines()
        return out

    @property
    def ok(self) -> bool:
        kills_ok = all(t.finished_damaged == 0 and t.mixed == 0 and t.invalid == 0 and t.rows_lost <= 10 for t in self.kills)
        faults_ok = all(
            f.mixed == 0 and f.lost_takes == 0 and f.notice_delay_s is not None and f.notice_delay_s <= 1.0 for f in self.faults
        )
        return kills_ok and faults_ok and (self.fuzz is None or self.fuzz.ok)


def _env() -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=str(_REPO))


def _check_episodes(root: Path, moods_of: dict[int, str], features: dict) -> tuple[int, dict[str, int]]:
    """(episodes whose rows are not exactly their own take's, lengths by mood)."""
    from policy.dataset import LeRobotReader
    from policy.dataset.synthetic import synthetic_row

    reader = LeRobotReader(root)
    mixed = 0
    lengths = {}
    for e in reader.episodes:
        mood = e["tasks"][0]
        lengths[mood] = e["length"]
        arr = reader.episode_arrays(e["episode_index"])
        want = np.array([synthetic_row(features, k)["observation.state"] for k in range(e["length"])], dtype=np.float32)
        if not np.allclose(arr["observation.state"], want) or mood not in moods_of.values():
            mixed += 1
    return mixed, lengths


def _kill_trial(root: Path, trial: KillTrial, long_rows: int, features: dict) -> KillTrial:
    from policy.dataset import validate
    from teleop_rt.recording.writer import EpisodeWriter

    proc = subprocess.Popen([sys.executable, "-c", _KILL_CHILD, str(root), str(long_rows)], stdout=subprocess.PIPE, text=True, env=_env())
    if proc.stdout is None:  # cannot happen with stdout=PIPE; a check rather than an assert
        raise RuntimeError("the recording child has no stdout pipe")
    first = proc.stdout.readline().strip()
    if first != "ready":  # it failed to start (an import error, a locked dataset): say so, leave no child behind
        proc.kill()
        proc.wait()
        raise RuntimeError(f"the recording child did not get ready (said {first!r}, exit status {proc.returncode})")
    lines: list[str] = []
    timer = None
    if not trial.during_long_commit:
        timer = threading.Timer(trial.kill_after_s, proc.send_signal, args=(signal.SIGKILL,))
        timer.start()
    for line in proc.stdout:
        lines.append(line.strip())
        if trial.during_long_commit and line.startswith("ended 1"):  # the long take is journalled; its commit runs now
            timer = threading.Timer(trial.kill_after_s, proc.send_signal, args=(signal.SIGKILL,))
            timer.start()
    proc.wait()
    if timer is not None:
        timer.cancel()
    if proc.returncode != -signal.SIGKILL:
        trial.note = f"the recorder ended on its own ({proc.returncode}) before the kill"
    put: dict[int, int] = {}
    for line in lines:
        if line.startswith("row"):
            _, ep_text, k_text = line.split()
            put[int(ep_text)] = int(k_text) + 1
    ended = {int(line.split()[1]) for line in lines if line.startswith("ended")}
    EpisodeWriter(root, features).close()  # the restart: recovery
    problems = validate(root)
    trial.invalid = int(bool(problems))
    mixed, lengths = _check_episodes(root, dict(enumerate(_MOODS)), features)
    trial.mixed = mixed
    for ep, n in put.items():
        got = lengths.get(_MOODS[ep], 0)
        if ep in ended:
            trial.finished_damaged += int(got != n)
        elif ep == 1:  # killed while the long take's rows were put all at once: queued rows are lost, as documented
            trial.note = f"killed during the long take's burst of {n} rows (not a real-time take): {n - got} queued rows lost"
        else:
            trial.rows_lost = max(trial.rows_lost, n - got)
    return trial


def _fault_run(kind: str, root: Path, limit: int, filler: Path | None, features: dict) -> FaultRun:
    proc = subprocess.run(
        [sys.executable, "-c", _FAULT_CHILD, str(root), str(limit), str(filler or "")],
        capture_output=True,
        text=True,
        env=_env(),
        timeout=600,
    )
    run = FaultRun(kind, None)
    if proc.returncode != 0:
        run.note = f"recorder failed: {proc.stderr[-500:]}"
        run.lost_takes = 2
        return run
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    if out["seen"] is not None and out["since"] is not None:
        run.notice_delay_s = max(0.0, out["seen"] - out["since"])  # the refused write -> the 4 Hz status carries it
    else:
        run.note = "the status never showed the error"
    mixed, lengths = _check_episodes(root, {0: "happy", 1: "sad"}, features)
    run.mixed = mixed
    run.lost_takes = 2 - len(lengths)
    return run


def run_reliability(
    kills: int, fsize_runs: int, enospc_runs: int, fuzz: int, long_rows: int = 3000, seed: int = 0, workers: int = 2
) -> ReliabilityReport:
    from kinematics.description import load_description
    from policy.dataset import build_features

    features = build_features(load_description().joint_names)
    rng = np.random.default_rng(seed)
    report = ReliabilityReport()
    with tempfile.TemporaryDirectory(prefix="teleop-rt-reliability-") as tmp:
        base = Path(tmp)
        trials = []
        for i in range(kills):
            during = i % 3 == 2
            trials.append(KillTrial(float(rng.uniform(0.0, 1.5) if during else rng.uniform(0.2, 6.0)), during))
        with ThreadPoolExecutor(max_workers=workers) as pool:
            report.kills = list(pool.map(lambda it: _kill_trial(base / f"kill{it[0]}", it[1], long_rows, features), enumerate(trials)))
        for i in range(fsize_runs):
            report.faults.append(_fault_run("EFBIG", base / f"fsize{i}", 96 * 1024, None, features))
        for i in range(enospc_runs):
            mnt = base / f"mnt{i}"
            mnt.mkdir()
            if (
                os.geteuid() != 0
                or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mnt)], capture_output=True).returncode != 0
            ):
                report.skipped.append("ENOSPC runs: need root and tmpfs")
                break
            try:
                filler = fill_disk(mnt, 120 * 1024)  # room for the dataset's start and some rows
                report.faults.append(_fault_run("ENOSPC", mnt / "ds", 0, filler, features))
            finally:
                subprocess.run(["umount", "-l", str(mnt)], check=False)
    if fuzz:
        from teleop_rt.measure.fuzz import run_campaign

        report.fuzz = run_campaign(fuzz, seed)
    return report


def register(measure_stages: Any) -> Any:
    """Add ``reliability`` to the ``measure`` stage sub-parsers."""
    from kinematics.support.cli_args import int_in, seed

    p = measure_stages.add_parser(
        "reliability", help="the recorder under kill -9, file-size limits and a full disk; the link under fuzz (bounded campaign)"
    )
    p.add_argument(
        "--kills",
        type=int_in(0, 10_000, "a number of trials"),
        default=50,
        help="kill -9 trials (default 50; a third during a long commit)",
    )
    p.add_argument("--long-rows", type=int_in(100, 100_000, "rows"), default=3000, help="rows of the long take (default 3000)")
    p.add_argument("--fsize-runs", type=int_in(0, 1000, "runs"), default=3, help="runs under RLIMIT_FSIZE (default 3)")
    p.add_argument("--enospc-runs", type=int_in(0, 1000, "runs"), default=3, help="runs on a full tmpfs (root only; default 3)")
    p.add_argument("--fuzz", type=int_in(0, 10_000_000, "messages"), default=100_000, help="fuzzed link messages (default 100000; 0: none)")
    p.add_argument("--seed", type=seed, default=0)
    p.set_defaults(func=_cmd)
    return p


def _cmd(args: Any) -> int:
    t0 = time.monotonic()
    report = run_reliability(args.kills, args.fsize_runs, args.enospc_runs, args.fuzz, args.long_rows, args.seed)
    print("\n".join(report.lines()))
    print(f"{'PASS' if report.ok else 'FAIL'} in {time.monotonic() - t0:.0f} s")
    return 0 if report.ok else 1


def fill_disk(disk: Path, leave: int) -> Path:
    """Fill the file system at ``disk`` with one file, then give back ``leave`` bytes; returns the file."""
    filler = disk / "filler"
    with open(filler, "wb") as f:
        try:
            while True:
                f.write(b"\0" * 65536)
                f.flush()
        except OSError:
            pass
    os.truncate(filler, max(0, filler.stat().st_size - leave))
    return filler
