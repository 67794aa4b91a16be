"""The main job and the server as a user runs them: subprocesses, real sockets, real files."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import cv2
import pytest
from websockets.sync.client import connect

from tests.helpers import run_cli as cli


def test_demo_writes_a_video_and_a_summary(tmp_path: Path) -> None:
    # Run from another folder with a relative --out, as a user would: the children (which run in the repository root)
    # must still write beside the summary. PYTHONPATH: this checkout's code, wherever the package is installed from.
    repo = Path(__file__).resolve().parent.parent
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(repo), os.environ.get("PYTHONPATH")])))
    args = [sys.executable, "-m", "teleop_rt", "demo", "--duration", "4", "--out", "out/demo", "--no-realtime"]
    proc = subprocess.run(args, capture_output=True, text=True, timeout=300, cwd=tmp_path, env=env)  # hang guard
    assert proc.returncode == 0, proc.stderr[-2000:]
    tmp_path = tmp_path / "out" / "demo"
    summary = json.loads((tmp_path / "summary.json").read_text())
    counts = summary["counts"]
    assert counts["engagements"] >= 1 and counts["samples_accepted"] > 0 and counts["operator_error"] is None
    assert counts["rejected"] == {}
    assert summary["figures"]["tick_us"]["n"] > 0
    video = cv2.VideoCapture(str(tmp_path / "demo.mp4"))
    ok, frame = video.read()
    assert ok and frame.shape == (480, 1280, 3)
    assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == counts["video_frames"] > 30
    assert "video:" in proc.stdout and "tick_us" in proc.stdout
    assert counts["layout"] == "processes" and "x its limit" in counts["peak_joint_speed"]
    # the machine's floor and the IK alone, measured before the run, and issue 13's goals stated against them
    figures = summary["figures"]
    assert figures["floor_sleep_wake_error_us"]["n"] > 0 and figures["ik_alone_paced_us"]["n"] > 0
    assert "machine floor" in counts["machine_floor"]
    assert re.search(r"goal < 1: (holds|missed)", counts["goal_tick_p99_vs_ik_alone_plus_floor"])


def _children(pid: int) -> set[int]:
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True).stdout
    return {int(x) for x in out.split()}


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return Path(f"/proc/{pid}/stat").exists() and Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"


def test_the_demo_runs_its_stand_in_composer_and_operator_as_children_that_never_outlive_it(tmp_path: Path) -> None:
    demo = subprocess.Popen(
        # no machine-floor or IK probes before the run: the children are what this test is about
        [
            sys.executable,
            "-m",
            "teleop_rt",
            "demo",
            "--duration",
            "60",
            "--out",
            str(tmp_path),
            "--no-realtime",
            "--floor-s",
            "0",
            "--ik-probe-ticks",
            "0",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 120  # a hang guard: the stand-in renders its first frames on a loaded machine too
        children: set[int] = set()
        while len(children) < 5 and time.monotonic() < deadline and demo.poll() is None:
            time.sleep(0.2)
            children = _children(demo.pid)
        assert len(children) == 5, children  # the stand-in, the video process, the link process, the composer, the operator
        commands = {c: Path(f"/proc/{c}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")[:120] for c in children}
        demo.kill()  # no chance to clean up: the children must still go
        demo.wait(10)
        deadline = time.monotonic() + 30
        while any(_alive(c) for c in children) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not [c for c in children if _alive(c)], [commands[c] for c in children if _alive(c)]
    finally:
        if demo.poll() is None:
            demo.kill()


def test_serve_accepts_a_v1_headset_and_reports_status(tmp_path: Path) -> None:
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "teleop_rt",
            "serve",
            "--port",
            "0",
            "--token",
            "s3cret",
            "--duration",
            "300",
            "--no-realtime",
        ],  # stopped below
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        match = re.search(r"ws://127\.0\.0\.1:(\d+)", line)
        assert match, line
        with connect(f"ws://127.0.0.1:{match.group(1)}") as ws:
            ws.send(json.dumps({"type": "hello", "version": 1, "token": "s3cret", "client": "test"}))
            seen = set()
            deadline = time.monotonic() + 120  # hang guards: the stand-in's first frame comes late on a loaded machine
            while time.monotonic() < deadline and not {"status", "video"} <= seen:
                message = ws.recv(timeout=60)
                seen.add("video" if isinstance(message, bytes) else json.loads(message)["type"])
            assert {"welcome", "status", "video"} <= seen  # compensated head-camera frames arrive as binary
    finally:
        proc.terminate()
        out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err[-2000:]
    assert "stopped" in out


def test_serve_refuses_to_run_without_a_token_or_legacy() -> None:
    proc = cli("serve", "--duration", "1")
    assert proc.returncode == 2 and "token" in proc.stderr


@pytest.mark.parametrize(
    "args",
    [
        ["demo", "--duration", "-1"],
        ["demo", "--duration", "nan"],
        ["demo", "--protocol", "carrier-pigeon"],
        ["demo", "--floor-s", "inf"],
        ["demo", "--ik-probe-ticks", "-5"],
        ["serve", "--port", "70000", "--token", "x"],
        ["serve", "--stale-ms", "0", "--token", "x"],
        ["serve", "--backend", "ros1", "--token", "x"],
        ["serve", "--child-restarts", "-1", "--token", "x"],
        ["serve", "--child-restart-backoff", "nan", "--token", "x"],
    ],
)
def test_bad_flags_get_a_clear_error(args: list[str]) -> None:
    proc = cli(*args, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert "error" in proc.stderr.lower() and "Traceback" not in proc.stderr


def test_policy_commands_without_torch_say_which_extra_to_install(tmp_path: Path) -> None:
    code = (
        "import sys; sys.modules['torch'] = None\n"  # as on a machine installed without the policy extra
        "from teleop_rt.cli import main\n"
        f"sys.exit(main(['demo', '--autonomous', '--duration', '1', '--no-video', '--no-realtime', '--out', {str(tmp_path)!r}]))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "pip install -e '.[policy]'" in proc.stderr and "Traceback" not in proc.stderr
