"""Import of the authors' JSON-lines recordings (Unity frames) into robot-frame episodes, and the dataset CLI."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import pytest

from kinematics.description import RobotDescription
from kinematics.rotations import axis_angle_to_quaternion, quaternion_to_matrix, unity_quaternion_to_robot
from policy.dataset import MOODS, DatasetError, LeRobotReader, validate
from teleop_rt.recording import cli as dataset_cli
from teleop_rt.recording.unity_import import UnityImportError, import_unity

FACE = {
    "EyesClosedL": 0.05,
    "EyesClosedR": 0.04,
    "DimplerL": 0.3,
    "DimplerR": 0.28,
    "ChinRaiserB": 0.0,
    "BrowLowererL": 0.1,
    "BrowLowererR": 0.12,
}


def unity_yaw(angle: float) -> dict[str, float]:
    """A Unity rotation about its y (up) axis; positive turns right (Unity is left-handed)."""
    return {"x": 0.0, "y": math.sin(angle / 2), "z": 0.0, "w": math.cos(angle / 2)}


def frame(k: int, mood: str | None) -> dict:
    f = {
        "TargetObject": {"position": {"x": 0.1, "y": 0.8, "z": 0.6}, "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
        "LeftHand": {"position": {"x": -0.25, "y": 1.1, "z": 0.35 + 0.01 * k}, "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
        "RightHand": {"position": {"x": 0.25, "y": 1.1, "z": 0.35}, "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
        "Head": {"position": {"x": 0.0, "y": 1.62, "z": 0.0}, "rotation": unity_yaw(0.0 if k == 0 else 0.3)},
        "Eye": {"rotation": unity_yaw(0.0 if k == 0 else 0.3)},
        "FacialExpression": FACE,
    }
    if mood is not None:
        f["ActionName"] = mood
    return f


def write_lines(path: Path, frames: list) -> Path:
    path.write_text("\n".join(f if isinstance(f, str) else json.dumps(f) for f in frames) + "\n")
    return path


def test_unity_frames_become_robot_frame_episodes(tmp_path: Path, description: RobotDescription) -> None:
    src = write_lines(tmp_path / "rec.jsonl", [frame(k, "Happy") for k in range(5)] + [frame(k, "sad") for k in range(5, 8)])
    report = import_unity([src], tmp_path / "ds", description)
    assert [(e.mood, e.length) for e in report.episodes] == [("happy", 5), ("sad", 3)]
    assert validate(tmp_path / "ds") == []
    reader = LeRobotReader(tmp_path / "ds")
    arr = reader.episode_arrays(0)
    assert np.all(arr["task_index"] == MOODS.index("happy")) and np.all(arr["operator.mood_index"] == MOODS.index("happy"))
    # Positions: p_robot = (z, -x, y) of Unity's.
    assert np.allclose(arr["operator.left_controller"][:, :3], [[0.35 + 0.01 * k, 0.25, 1.1] for k in range(5)], atol=1e-6)
    assert np.allclose(arr["operator.right_controller"][0, :3], [0.35, -0.25, 1.1], atol=1e-6)
    assert np.allclose(arr["operator.head"][0, :3], [0.0, 0.0, 1.62], atol=1e-6)
    assert np.allclose(arr["operator.target_object"][0, :3], [0.6, -0.1, 0.8], atol=1e-6)
    # Rotations: a Unity turn to the right is a negative yaw about the robot's z.
    q = arr["operator.head"][1, 3:]
    assert np.allclose(q, unity_quaternion_to_robot([0.0, math.sin(0.15), 0.0, math.cos(0.15)]), atol=1e-6)
    assert np.allclose(q, axis_angle_to_quaternion([0, 0, 1], -0.3), atol=1e-6)
    assert np.allclose(arr["operator.blend_shapes"][0], list(FACE.values()), atol=1e-6)
    # The action is the retargeted target: the head turned right from the neutral (first) frame.
    R0, R1 = quaternion_to_matrix(arr["action"][0, :4]), quaternion_to_matrix(arr["action"][1, :4])
    R_rel = R0.T @ R1
    assert math.atan2(R_rel[1, 0], R_rel[0, 0]) == pytest.approx(-0.3, abs=1e-4)
    # The observation is a kinematic playback of that action: the robot head turns the same way.
    Ro0, Ro4 = quaternion_to_matrix(arr["observation.state"][0, :4]), quaternion_to_matrix(arr["observation.state"][4, :4])
    assert math.atan2((Ro0.T @ Ro4)[1, 0], (Ro0.T @ Ro4)[0, 0]) < -0.05
    assert not np.any(arr["observation.target_valid"])
    assert reader.episodes[1]["teleop/source"] == "import:rec.jsonl"


@pytest.mark.parametrize(
    "bad, message",
    [
        ('{"Head": {"rotation": {"x": 0, "y": 0, "z": 0, "w": 1}}, "ActionName": "joyful"}', "rec.jsonl:3: unknown mood"),
        ('{"Head": {"rotation": {"x": NaN, "y": 0, "z": 0, "w": 1}}, "ActionName": "sad"}', "rec.jsonl:3: non-finite number"),
        ('{"LeftHand": {"position": {"x": 0, "y": 1, "z": 0}}, "ActionName": "sad"}', "rec.jsonl:3: missing field"),
        ('{"Head": {"rotation": {"x": 0, "y": 0, "z": 0, "w": 1}}, "ActionName": "sad", "FacialExp', "rec.jsonl:3: malformed json"),
    ],
)
def test_a_bad_line_refuses_the_file_and_writes_nothing(tmp_path: Path, description: RobotDescription, bad: str, message: str) -> None:
    root = tmp_path / "ds"
    import_unity([write_lines(tmp_path / "ok.jsonl", [frame(0, "calm"), frame(1, "calm")])], root, description)
    before = sorted(p.relative_to(root) for p in root.rglob("*"))
    src = write_lines(tmp_path / "rec.jsonl", [frame(0, "sad"), frame(1, "sad"), bad, frame(3, "sad")])
    with pytest.raises(UnityImportError, match=message):
        import_unity([src], root, description)
    assert sorted(p.relative_to(root) for p in root.rglob("*")) == before and validate(root) == []
    report = import_unity([src], root, description, skip_bad=True)  # or drop the bad line, counted; the gap ends the episode
    assert [e.length for e in report.episodes] == [2, 1] and len(report.skipped) == 1 and message in report.skipped[0]
    assert validate(root) == []  # each piece's timestamps are its own: none closes over the dropped line


def test_importing_the_same_file_twice_skips_it_with_a_message(tmp_path: Path, description: RobotDescription) -> None:
    root = tmp_path / "ds"
    src = write_lines(tmp_path / "rec.jsonl", [frame(0, "sad"), frame(1, "sad"), frame(2, "calm")])
    first = import_unity([src], root, description)
    assert [(e.mood, e.length) for e in first.episodes] == [("sad", 2), ("calm", 1)]
    again = import_unity([src, src], root, description)
    assert again.episodes == [] and again.already == [str(src), str(src)]
    assert f"{src}: already imported into this dataset, skipped" in again.lines()
    assert LeRobotReader(root).info["total_episodes"] == 2
    other = write_lines(tmp_path / "other.jsonl", [frame(0, "sad"), frame(1, "happy")])  # another file still imports
    assert len(import_unity([other], root, description).episodes) == 2


def test_frames_without_a_label_need_a_mood(tmp_path: Path, description: RobotDescription) -> None:
    src = write_lines(tmp_path / "rec.jsonl", [frame(k, None) for k in range(3)])
    with pytest.raises(UnityImportError, match="rec.jsonl:1: missing field: no ActionName"):
        import_unity([src], tmp_path / "ds", description)
    report = import_unity([src], tmp_path / "ds", description, mood="bored")
    assert [(e.mood, e.length) for e in report.episodes] == [("bored", 3)]


def run_cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="teleop-rt")
    dataset_cli.register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return int(args.func(args))


def test_cli_import_info_validate_replay(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = write_lines(tmp_path / "rec.jsonl", [frame(k, "curious") for k in range(12)])
    root = tmp_path / "ds"
    assert run_cli(["dataset", "import-unity", str(src), "--out", str(root)]) == 0
    assert "imported 1 episode(s), 12 frame(s)" in capsys.readouterr().out
    assert run_cli(["dataset", "info", str(root)]) == 0
    out = capsys.readouterr().out
    assert "LeRobot v3.0" in out and "1 episode(s), 12 frame(s)" in out and "curious" in out
    assert run_cli(["dataset", "validate", str(root)]) == 0
    assert "valid LeRobot v3.0 dataset" in capsys.readouterr().out
    assert run_cli(["dataset", "replay", str(root), "--episode", "0"]) == 0
    out = capsys.readouterr().out
    assert "replayed episode 0 on the stand-in (lock-step): 12 frames" in out and "0 IK holds" in out
    assert run_cli(["dataset", "replay", str(root), "--episode", "3"]) == 2
    assert "no episode 3" in capsys.readouterr().err
    for command in ("info", "validate", "replay"):  # not a dataset: a clear error, no traceback
        code = run_cli(["dataset", command, str(tmp_path / "nope")])
        captured = capsys.readouterr()
        assert code in (1, 2) and "not a dataset" in captured.err + captured.out
    # Tampering: validate says what and where, exit 1.
    f = root / "data/chunk-000/file-000.parquet"
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0xFF
    f.write_bytes(bytes(data))
    assert run_cli(["dataset", "validate", str(root)]) == 1
    assert "data/chunk-000/file-000.parquet: checksum differs from meta/episodes" in capsys.readouterr().out
    bad = write_lines(
        tmp_path / "bad.jsonl", [frame(0, "angry"), '{"Head": {"rotation": {"x": 0, "y": 0, "z": 0, "w": 1}}, "ActionName": "meh"}']
    )
    assert run_cli(["dataset", "import-unity", str(bad), "--out", str(tmp_path / "ds2")]) == 2
    assert "bad.jsonl:2: unknown mood" in capsys.readouterr().err


def test_replay_follows_the_recorded_head(tmp_path: Path, description: RobotDescription) -> None:
    from teleop_rt.recording.replay import replay_lockstep

    frames = [frame(0, "calm")]
    for k in range(1, 20):
        f = frame(k, "calm")
        f["Head"]["rotation"] = unity_yaw(0.3 * k / 19)
        frames.append(f)
    root = tmp_path / "ds"
    import_unity([write_lines(tmp_path / "rec.jsonl", frames)], root, description)
    result = replay_lockstep(root, 0, description)
    assert result.frames == 20 and result.ik_failures == 0
    assert result.head_error_rad[-1] < math.radians(2.0)  # settled on the last recorded head orientation


@pytest.mark.parametrize("fps", [None, 0, -10, "fast", True, math.inf, math.nan])
def test_a_dataset_without_a_usable_fps_is_refused_when_opened_and_replay_says_so(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], fps: object
) -> None:
    # A foreign (or hand-edited) dataset: opening it says what is wrong instead of a later failure inside float().
    root = tmp_path / "ds"
    assert (
        run_cli(
            ["dataset", "import-unity", str(write_lines(tmp_path / "rec.jsonl", [frame(k, "calm") for k in range(4)])), "--out", str(root)]
        )
        == 0
    )
    info_path = root / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    if fps is None:
        del info["fps"]
    else:
        info["fps"] = fps
    info_path.write_text(json.dumps(info))  # inf and nan as JSON's Infinity / NaN, which Python's json reads back
    with pytest.raises(DatasetError, match=r"meta/info.json: 'fps' must be a positive finite number, got"):
        LeRobotReader(root)
    capsys.readouterr()
    assert run_cli(["dataset", "replay", str(root), "--episode", "0"]) == 2
    err = capsys.readouterr().err
    assert "meta/info.json: 'fps' must be a positive finite number" in err and "Traceback" not in err


def test_cli_replay_over_zenoh_drives_the_driver_process(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from drivers.session import DRIVER_PORTS
    from drivers.testing import DriverProcess

    src = write_lines(tmp_path / "rec.jsonl", [frame(k, "curious") for k in range(12)])
    root = tmp_path / "ds"
    assert run_cli(["dataset", "import-unity", str(src), "--out", str(root)]) == 0
    capsys.readouterr()
    driver = DriverProcess(["sim", "--listen", f"tcp/127.0.0.1:{DRIVER_PORTS['sim']}", "--cameras", "none"])
    try:
        driver.start()
        assert run_cli(["dataset", "replay", str(root), "--episode", "0", "--backend", "zenoh"]) == 0
    finally:
        driver.kill()
    out = capsys.readouterr().out
    assert "replayed episode 0 over Zenoh" in out and "1 engagement(s), 0 fault(s), 0 IK holds" in out
