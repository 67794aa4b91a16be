"""What a person sees (issue #18): progress of the long commands and ``serve``'s status panel.

Each command runs for real, as small as it can (a few-second synthetic dataset, a handful of training steps, two
short roll-outs): once with stderr on a pseudo-terminal (a bar, drawn with terminal escapes) and once through a pipe
(plain lines a log can keep). ``serve`` is driven through a pseudo-terminal while a v1 operator engages.
"""

from __future__ import annotations

import fcntl
import json
import os
import pty
import re
import select
import signal
import struct
import subprocess
import sys
import termios
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from websockets.sync.client import connect

REPO = Path(__file__).resolve().parents[1]
ENV = dict(
    os.environ, PYTHONPATH=str(REPO), LP_NUM_THREADS="1", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), TERM="xterm-256color", COLUMNS="160"
)
HANG_GUARD_S = 600  # subprocess hang guard only, never a timing assertion
ESC = "\x1b["
BAR = "━"  # rich's bar glyph


class PtyProcess:
    """A child with stdin/stdout/stderr on one pseudo-terminal (160 x 40); its output collected by a reader thread."""

    def __init__(self, argv: list[str]) -> None:
        master, slave = pty.openpty()
        fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 160, 0, 0))
        self.proc = subprocess.Popen(argv, stdin=slave, stdout=slave, stderr=slave, env=ENV, cwd=REPO, close_fds=True)
        os.close(slave)
        self._master = master
        self._chunks: list[bytes] = []
        self._lock = threading.Lock()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        while True:
            ready, _, _ = select.select([self._master], [], [], 0.5)
            if not ready:
                if self.proc.poll() is not None:
                    return
                continue
            try:
                data = os.read(self._master, 65536)
            except OSError:  # EIO: the child closed the terminal
                return
            if not data:
                return
            with self._lock:
                self._chunks.append(data)

    @property
    def text(self) -> str:
        with self._lock:
            return b"".join(self._chunks).decode("utf-8", "replace")

    def wait_for(self, what: Callable[[str], object], label: str, timeout_s: float = HANG_GUARD_S) -> object:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            found = what(self.text)
            if found:
                return found
            if self.proc.poll() is not None and not self._reader.is_alive():
                break
            time.sleep(0.1)
        raise AssertionError(f"no {label} in the terminal:\n{plain(self.text)[-3000:]}")

    def finish(self, timeout_s: float = HANG_GUARD_S) -> int:
        rc = self.proc.wait(timeout_s)
        self._reader.join(10)
        os.close(self._master)
        return rc

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def plain(text: str) -> str:
    """The text without terminal escapes."""
    return re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", text)


def in_pty(argv: list[str]) -> tuple[int, str]:
    p = PtyProcess(argv)
    try:
        return p.finish(), p.text
    finally:
        p.kill()


def in_pipe(argv: list[str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(argv, capture_output=True, text=True, env=ENV, cwd=REPO, timeout=HANG_GUARD_S)


def teleop_rt(*args: str | Path) -> list[str]:
    return [sys.executable, "-m", "teleop_rt", *map(str, args)]


def assert_bar(rc: int, text: str, label: str, total: int) -> None:
    """A terminal: rich's bar with the label and the final count, drawn with escapes."""
    assert rc == 0, plain(text)[-3000:]
    assert ESC in text and BAR in text, text[-2000:]
    assert re.search(rf"{re.escape(label)}.*{BAR}.*\b{total}/{total}\b", plain(text)), plain(text)[-2000:]


def assert_lines(proc: subprocess.CompletedProcess[str], label: str, total: int) -> list[str]:
    """A pipe: plain ``label: i/n`` lines on stderr, the last one complete, no escapes and no carriage returns."""
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = [line for line in proc.stderr.splitlines() if line.startswith(f"{label}: ")]
    assert lines, proc.stderr[-3000:]
    assert lines[-1].startswith(f"{label}: {total}/{total} (100%)"), lines
    assert ESC not in proc.stderr and "\r" not in proc.stderr and BAR not in proc.stderr
    return lines


# -- a small dataset every command below works on ------------------------------------------------------------------


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """2 episodes x 7 moods x 4 s (longer than evaluate's 3 s CNN window), written by ``dataset synthetic`` through a pipe."""
    root = tmp_path_factory.mktemp("ux") / "synthetic"
    proc = in_pipe(teleop_rt("dataset", "synthetic", root, "--seconds", "4", "--episodes-per-mood", "2"))
    lines = assert_lines(proc, "synthetic demo", 14)
    assert "mood " in lines[-1] and "ETA" not in lines[-1]  # the mood beside the count; nothing left to wait for
    assert "wrote 14 synthetic episode(s)" in proc.stdout  # results stay on stdout
    return root


def test_synthetic_demo_draws_a_bar_in_a_terminal_and_lines_in_a_pipe(dataset: Path, tmp_path: Path) -> None:
    rc, text = in_pty(teleop_rt("dataset", "synthetic", tmp_path / "d", "--seconds", "0.5"))
    assert_bar(rc, text, "synthetic demo", 7)
    # The part's own entry point (no teleop_rt, so no bar): plain lines, and --quiet silences them.
    part = in_pipe([sys.executable, "-m", "policy.flow.synthetic_demo", str(tmp_path / "p"), "--seconds", "0.5"])
    assert part.returncode == 0 and "synthetic demo: episode 7/7" in part.stderr, part.stderr[-2000:]
    quiet = in_pipe(teleop_rt("dataset", "synthetic", tmp_path / "q", "--seconds", "0.5", "--quiet"))
    assert quiet.returncode == 0 and "synthetic demo:" not in quiet.stderr and "wrote 7" in quiet.stdout


def test_train_shows_steps_and_losses(dataset: Path, tmp_path: Path) -> None:
    argv = ["--max-steps", "4", "--batch-size", "16", "--down-dims", "16", "32", "--val-every", "1", "--epochs", "2", "--threads", "1"]
    lines = assert_lines(in_pipe(teleop_rt("train", dataset, "--out", tmp_path / "pipe", *argv)), "train", 4)
    assert "loss " in lines[-1] and "val_loss " in lines[-1] and "step/s" in lines[-1], lines
    rc, text = in_pty(teleop_rt("train", dataset, "--out", tmp_path / "pty", *argv))
    assert_bar(rc, text, "train", 4)
    assert "step/s" in plain(text) and "loss" in plain(text)


def test_evaluate_shows_the_roll_outs_and_their_mood(dataset: Path, tmp_path: Path) -> None:
    argv = ["--dataset", dataset, "--rollouts", "1", "--seconds", "2", "--window", "5", "--moods", "calm", "happy", "--cnn-epochs", "1"]
    lines = assert_lines(in_pipe(teleop_rt("evaluate", "--out", tmp_path / "pipe", *argv)), "evaluate", 2)
    assert "mood happy" in lines[-1], lines
    rc, text = in_pty(teleop_rt("evaluate", "--out", tmp_path / "pty", *argv))
    assert_bar(rc, text, "evaluate", 2)


def test_replay_and_import_show_progress(dataset: Path, tmp_path: Path) -> None:
    replay = in_pipe(teleop_rt("dataset", "replay", dataset, "--episode", "0"))
    assert replay.returncode == 0, replay.stderr[-2000:]
    ticks = int(re.search(r"(\d+) ticks", replay.stdout).group(1))  # type: ignore[union-attr]  # asserted by the next line
    assert_lines(replay, "replay", ticks)
    rc, text = in_pty(teleop_rt("dataset", "replay", dataset, "--episode", "0"))
    assert_bar(rc, text, "replay", ticks)

    q = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
    frame = {
        "TargetObject": {"position": {"x": 0.1, "y": 0.8, "z": 0.6}, "rotation": q},
        "LeftHand": {"position": {"x": -0.25, "y": 1.1, "z": 0.35}, "rotation": q},
        "RightHand": {"position": {"x": 0.25, "y": 1.1, "z": 0.35}, "rotation": q},
        "Head": {"position": {"x": 0.0, "y": 1.62, "z": 0.0}, "rotation": q},
        "Eye": {"rotation": q},
        "ActionName": "calm",
    }
    src = tmp_path / "rec.jsonl"
    src.write_text("\n".join(json.dumps(frame) for _ in range(120)) + "\n")
    lines = assert_lines(in_pipe(teleop_rt("dataset", "import-unity", src, "--out", tmp_path / "pipe")), "import-unity", 120)
    assert "file rec.jsonl" in lines[-1]
    rc, text = in_pty(teleop_rt("dataset", "import-unity", src, "--out", tmp_path / "pty"))
    assert_bar(rc, text, "import-unity", 120)


def test_measure_all_shows_the_stage_and_its_condition(tmp_path: Path) -> None:
    argv = ["--stages", "ik", "--conditions", "none", "--quick"]
    lines = assert_lines(in_pipe(teleop_rt("measure", "all", "--out", tmp_path / "pipe", *argv)), "measure all", 1)
    assert any("stage ik, condition idle" in line for line in lines), lines
    rc, text = in_pty(teleop_rt("measure", "all", "--out", tmp_path / "pty", *argv))
    assert_bar(rc, text, "measure all", 1)


# -- serve's panel ---------------------------------------------------------------------------------------------------

TOKEN = "panel-token"
Q_ID = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}


def _operator(port: int, stop: threading.Event) -> None:
    """A v1 operator: hello, then samples at 60 Hz; it presses re-centre (engage) after its first few."""
    with connect(f"ws://127.0.0.1:{port}", open_timeout=60) as ws:
        ws.send(json.dumps({"type": "hello", "version": 1, "token": TOKEN, "client": "panel-test"}))
        seq = 0
        while not stop.is_set():
            seq += 1
            sample = {
                "type": "sample",
                "seq": seq,
                "sent_ns": time.time_ns(),
                "head": {"position": {"x": 0.0, "y": 1.6, "z": 0.0}, "orientation": Q_ID, "tracked": True},
                "buttons": {"recentre": seq > 10},
            }
            ws.send(json.dumps(sample))
            stop.wait(1 / 60)


@pytest.fixture
def serve_in_pty() -> Iterator[PtyProcess]:
    p = PtyProcess(teleop_rt("serve", "--port", "0", "--token", TOKEN, "--no-realtime"))
    try:
        yield p
    finally:
        p.kill()


def test_serve_shows_a_live_panel_that_follows_the_operator(serve_in_pty: PtyProcess) -> None:
    p = serve_in_pty
    port = int(p.wait_for(lambda t: (m := re.search(r"ws://127\.0\.0\.1:(\d+)", plain(t))) and m.group(1), "serving line"))  # type: ignore[arg-type]  # a str once found
    p.wait_for(lambda t: re.search(r"mode\s+WAITING", plain(t)), "WAITING panel")
    assert "╭" in p.text and re.search(r"loop\s+\d", plain(p.text)) and re.search(r"operator\s+none connected", plain(p.text))
    stop = threading.Event()
    operator = threading.Thread(target=_operator, args=(port, stop), daemon=True)
    operator.start()
    try:
        p.wait_for(lambda t: re.search(r"mode\s+ACTIVE", plain(t)), "ACTIVE panel")
        p.wait_for(
            lambda t: re.search(r"operator\s+v1 from 127\.0\.0\.1:\d+, \d+ samples/s, last sample \d+ ms ago", plain(t)),
            "the operator's line",
        )
    finally:
        stop.set()
        operator.join(30)
    p.proc.send_signal(signal.SIGINT)
    assert p.finish() == 0, plain(p.text)[-3000:]
    assert "teleop-rt: stopped;" in plain(p.text) and "Traceback" not in p.text


def test_serve_without_a_terminal_prints_summary_lines_not_a_panel() -> None:
    proc = in_pipe(teleop_rt("serve", "--port", "0", "--token", TOKEN, "--no-realtime", "--duration", "7"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = [line for line in proc.stdout.splitlines() if line.startswith("teleop-rt: link:") and "| mode " in line]
    assert lines, proc.stdout[-3000:]
    waiting = [line for line in lines if "mode WAITING" in line]  # the first may be from before the loop's first status
    assert waiting and "loop " in waiting[0] and "operator none connected" in waiting[0], lines
    assert "╭" not in proc.stdout and ESC not in proc.stdout


# -- the renderer's rules, the README's pictures and the commands that draw them ---------------------------------------


def test_plain_lines_are_rate_limited_but_the_last_count_always_shows() -> None:
    import io

    from teleop_rt.progress import ProgressRenderer

    out = io.StringIO()
    with ProgressRenderer("job", unit="step", stream=out, interval_s=1e9) as progress:
        for i in range(1, 101):
            progress(i, None if i < 100 else 100, loss=1.0 / i)
    lines = out.getvalue().splitlines()
    assert len(lines) == 2 and lines[0].startswith("job: 1 loss 1;") and lines[1].startswith("job: 100/100 (100%) loss 0.01;"), lines
    unfinished = io.StringIO()
    with ProgressRenderer("job", stream=unfinished, interval_s=1e9) as progress:
        for i in range(1, 6):
            progress(i, 10)
    assert unfinished.getvalue().splitlines()[-1].startswith("job: 5/10 (50%)")  # where it stopped, on close
    quiet = io.StringIO()
    with ProgressRenderer("job", stream=quiet, quiet=True) as progress:
        progress(1, 1)
        progress.note("skipped")
    assert quiet.getvalue() == ""


def test_a_closed_log_does_not_stop_the_job() -> None:
    import io

    from teleop_rt.progress import ProgressRenderer

    out = io.StringIO()
    out.close()
    with ProgressRenderer("job", stream=out, terminal=False) as progress:
        progress(1, 2)
        progress.note("still here")
        progress(2, 2)


def test_the_pictured_layout_is_what_the_demo_starts(tmp_path: Path) -> None:
    from teleop_rt.demo import layout
    from teleop_rt.demo.run import DemoConfig, _ComposerChild, _OperatorChild
    from teleop_rt.standin import StandInProcess

    config = DemoConfig()
    assert _OperatorChild("ws://127.0.0.1:1", config, "t", False)._proc.module == layout.OPERATOR_MODULE
    assert _ComposerChild("tcp/127.0.0.1:1", tmp_path / "x.mp4", config)._proc.module == layout.COMPOSER_MODULE
    standin = StandInProcess()
    command = [a for a in standin.process.args if not a.startswith("-")][1]  # after --realtime SPEC: the driver's name
    assert layout.STANDIN_COMMAND == f"python -m {standin.process.module} {command}", standin.process.args
    from teleop_rt.video_link import VideoProcess

    video = VideoProcess((standin.endpoint,), lambda b: True, lambda m: True, lambda: None, lambda: 0, lambda: False)
    assert video.process.module == layout.VIDEO_MODULE
    processes, links = layout.demo_layout()
    names = {p.name for p in processes}
    assert all(link.source in names and link.target in names for link in links)
    png = layout.draw(tmp_path / "layout.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size < 300_000


def test_a_still_of_a_video_and_what_it_refuses(tmp_path: Path) -> None:
    import cv2
    import numpy as np

    from teleop_rt.demo.still import write_still

    mp4 = tmp_path / "v.mp4"
    writer = cv2.VideoWriter(str(mp4), cv2.VideoWriter_fourcc(*"mp4v"), 10, (64, 32))
    for k in range(10):
        writer.write(np.full((32, 64, 3), 20 * k, dtype=np.uint8))
    writer.release()
    assert write_still(mp4, tmp_path / "s.jpg", at=0.5) == (64, 32)
    assert cv2.imread(str(tmp_path / "s.jpg")).shape == (32, 64, 3)
    for bad_at in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="--at"):
            write_still(mp4, tmp_path / "t.jpg", at=bad_at)
    (tmp_path / "not.mp4").write_text("not a video")
    with pytest.raises(ValueError, match="no frames"):
        write_still(tmp_path / "not.mp4", tmp_path / "u.jpg")
    assert not (tmp_path / "t.jpg").exists() and not (tmp_path / "u.jpg").exists()


def test_the_readme_shows_its_three_small_pictures_and_how_each_is_made() -> None:
    readme = (REPO / "README.md").read_text()
    for picture, command in (
        ("docs/images/demo_frame.jpg", "python -m teleop_rt.demo.still"),
        ("docs/images/loop_histogram.png", "teleop-rt measure loop --duration 10 --png docs/images/loop_histogram.png"),
        ("docs/images/process_layout.png", "python -m teleop_rt.demo.layout docs/images/process_layout.png"),
    ):
        assert f"]({picture})" in readme and command in readme.replace("\n", " "), picture
        assert 0 < (REPO / picture).stat().st_size < 300_000, picture


def test_serve_no_panel_on_a_terminal_prints_lines() -> None:
    rc, text = in_pty(teleop_rt("serve", "--port", "0", "--token", TOKEN, "--no-realtime", "--duration", "7", "--no-panel"))
    assert rc == 0, plain(text)[-3000:]
    assert "╭" not in text and re.search(r"teleop-rt: link: .* \| mode (STARTING|WAITING)", plain(text)), plain(text)[-3000:]
