"""The LeRobot v3.0 layout written with pyarrow: info.json, tasks, episodes, data files, validation."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from kinematics.description import RobotDescription
from kinematics.rotations import axis_angle_to_quaternion
from kinematics.targets import BodyTargets, EyeParams, Pose
from policy.dataset import MOODS, LeRobotReader, LeRobotWriter, RowError, build_features, targets_from_action, validate
from policy.dataset.lerobot import EPISODE_COLUMNS, INFO_KEYS
from policy.dataset.synthetic import synthetic_row
from policy.dataset.targets import action_vector
from teleop_rt.operator import sample as operator_sample


@pytest.fixture()
def features(description: RobotDescription) -> dict:
    return build_features(description.joint_names)


def write(root: Path, features: dict, lengths=(12, 7, 30), moods=("happy", "sad", "curious")) -> LeRobotWriter:
    w = LeRobotWriter(root, features)
    for i, (n, m) in enumerate(zip(lengths, moods)):
        w.append_episode([synthetic_row(features, k) for k in range(n)], m, recording_id=f"r{i}")
    return w


def test_layout_matches_lerobot_v3(tmp_path: Path, features: dict) -> None:
    root = tmp_path / "ds"
    write(root, features)
    info = json.loads((root / "meta/info.json").read_text())
    assert set(INFO_KEYS) <= set(info)
    assert info["codebase_version"] == "v3.0" and info["fps"] == 10
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (3, 49, 7)
    assert info["splits"] == {"train": "0:3"}
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    for name, spec in info["features"].items():
        assert {"dtype", "shape", "names"} <= set(spec), name
        assert spec["names"] is None or len(spec["names"]) == spec["shape"][0], name
    assert info["features"]["observation.joint_position"]["names"] == list(features["observation.joint_position"]["names"])
    assert info["features"]["action"]["names"][:4] == ["head.qx", "head.qy", "head.qz", "head.qw"]

    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert tasks.column("task").to_pylist() == list(MOODS) and tasks.column("task_index").to_pylist() == list(range(7))
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]  # pandas.read_parquet -> LeRobot's frame

    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet")
    assert set(EPISODE_COLUMNS) <= set(eps.column_names)
    assert any(c.startswith("stats/action/") for c in eps.column_names)
    e = eps.to_pydict()
    assert e["episode_index"] == [0, 1, 2] and e["tasks"] == [["happy"], ["sad"], ["curious"]]
    assert e["dataset_from_index"] == [0, 12, 19] and e["dataset_to_index"] == [12, 19, 49] and e["length"] == [12, 7, 30]
    assert e["data/chunk_index"] == [0, 0, 0] and e["data/file_index"] == [0, 1, 2]

    stats = json.loads((root / "meta/stats.json").read_text())
    assert stats["action"]["count"] == [49] and len(stats["action"]["mean"]) == 32

    data = pq.read_table(root / "data/chunk-000/file-002.parquet")
    assert {"timestamp", "frame_index", "episode_index", "index", "task_index", "observation.state", "action"} <= set(data.column_names)
    assert data.schema.field("action").type == pa.list_(pa.float32(), 32)
    assert data.column("index").to_pylist() == list(range(19, 49))
    assert data.column("task_index").to_pylist() == [MOODS.index("curious")] * 30
    assert np.allclose(data.column("timestamp").to_numpy(), np.arange(30) / 10)
    assert validate(root) == []


def test_rows_read_back_with_their_values(tmp_path: Path, features: dict) -> None:
    root = tmp_path / "ds"
    write(root, features)
    reader = LeRobotReader(root)
    arr = reader.episode_arrays(1)
    want = np.array([synthetic_row(features, k)["action"] for k in range(7)], dtype=np.float32)
    assert np.array_equal(arr["action"], want)
    assert arr["observation.joint_position"].shape == (7, 20) and arr["operator.present"].dtype == bool


def test_moods_and_blend_shapes_agree_with_the_operator_link() -> None:
    from policy.dataset import features as F

    assert F.MOODS == operator_sample.MOODS and F.BLEND_SHAPES == operator_sample.BLEND_SHAPES


def test_action_vector_round_trips_to_body_targets(description: RobotDescription) -> None:
    t = BodyTargets(
        head_orientation=axis_angle_to_quaternion([0, 0, 1], 0.4),
        left_hand=Pose.make([0.5, 0.3, 1.0], axis_angle_to_quaternion([1, 0, 0], 0.2)),
        right_hand=None,
        ears=(0.3, -0.2),
        left_eye=EyeParams(upper_lid=-0.2, scale=0.5),
    )
    held = Pose.make([0.4, -0.3, 0.9])
    v, active = action_vector(t, held, held)
    assert list(active) == [True, False] and np.allclose(v[11:14], held.position)
    back = targets_from_action(v.astype(np.float32), active)
    assert back.right_hand is None and np.allclose(back.left_hand.position, t.left_hand.position, atol=1e-6)
    assert np.allclose(back.head_orientation, t.head_orientation, atol=1e-6) and back.left_eye.upper_lid == pytest.approx(-0.2)


def test_bad_rows_and_labels_are_refused_and_nothing_is_written(tmp_path: Path, features: dict) -> None:
    root = tmp_path / "ds"
    w = write(root, features, lengths=(5,), moods=("calm",))
    nan = synthetic_row(features, 1)
    nan["action"] = np.full(32, np.nan)
    missing = synthetic_row(features, 1)
    del missing["operator.gaze"]
    with pytest.raises(RowError, match="action: contains NaN"):
        w.append_episode([synthetic_row(features, 0), nan], "calm", recording_id="x")
    with pytest.raises(RowError, match="missing field.*operator.gaze"):
        w.append_episode([missing], "calm", recording_id="y")
    with pytest.raises(ValueError, match="unknown mood 'joyful'"):
        w.append_episode([synthetic_row(features, 0)], "joyful", recording_id="z")
    assert validate(root) == [] and len(LeRobotReader(root)) == 1
    assert sorted(p.name for p in (root / "data/chunk-000").iterdir()) == ["file-000.parquet"]


def _rewrite(path: Path, mutate) -> None:
    table = pq.read_table(path)
    pq.write_table(mutate(table), path)


def test_validate_catches_tampering(tmp_path: Path, features: dict) -> None:
    root = tmp_path / "ds"
    write(root, features)
    f = root / "data/chunk-000/file-001.parquet"

    # A value changed after recording: the checksum tells.
    def bump(t: pa.Table) -> pa.Table:
        seq = t.column("operator.seq").to_numpy() + 1
        return t.set_column(t.schema.get_field_index("operator.seq"), "operator.seq", pa.array(seq))

    _rewrite(f, bump)
    problems = validate(root)
    assert any("file-001.parquet: checksum differs" in p and "episode 1" in p for p in problems), problems

    # Frames removed: the count and the index range tell.
    write(tmp_path / "ds2", features)
    f2 = tmp_path / "ds2/data/chunk-000/file-002.parquet"
    _rewrite(f2, lambda t: t.slice(0, 20))
    assert any("has 20 frames, meta/episodes says 30" in p for p in validate(tmp_path / "ds2"))

    # Totals edited in info.json.
    write(tmp_path / "ds3", features)
    info_path = tmp_path / "ds3/meta/info.json"
    info = json.loads(info_path.read_text())
    info["total_frames"] = 50
    info_path.write_text(json.dumps(info))
    assert any("total_frames is 50" in p for p in validate(tmp_path / "ds3"))

    # A truncated data file.
    write(tmp_path / "ds4", features)
    f4 = tmp_path / "ds4/data/chunk-000/file-000.parquet"
    f4.write_bytes(f4.read_bytes()[:100])
    assert any("file-000.parquet" in p and ("unreadable" in p or "checksum" in p) for p in validate(tmp_path / "ds4"))

    # A stray data file nobody references.
    write(tmp_path / "ds5", features)
    (tmp_path / "ds5/data/chunk-000/file-007.parquet").write_bytes(f2.read_bytes())
    assert any("file-007.parquet: not referenced" in p for p in validate(tmp_path / "ds5"))


def test_reopening_repairs_an_interrupted_commit(tmp_path: Path, features: dict) -> None:
    root = tmp_path / "ds"
    write(root, features, lengths=(5, 6), moods=("fear", "bored"))
    # A crash after the data file was renamed but before meta/episodes was: an orphan file.
    (root / "data/chunk-000/file-002.parquet").write_bytes((root / "data/chunk-000/file-001.parquet").read_bytes())
    w = LeRobotWriter(root, features)
    assert any("file-002.parquet" in r for r in w.repairs)
    assert validate(root) == []
    w.append_episode([synthetic_row(features, k) for k in range(3)], "angry", recording_id="r9")
    assert validate(root) == [] and LeRobotReader(root).episodes[2]["length"] == 3


def test_reader_errors_are_clear(tmp_path: Path, features: dict) -> None:
    from policy.dataset import DatasetError

    with pytest.raises(DatasetError, match="not a dataset"):
        LeRobotReader(tmp_path)
    write(tmp_path / "ds", features, lengths=(3,), moods=("calm",))
    with pytest.raises(DatasetError, match="no episode 4"):
        LeRobotReader(tmp_path / "ds").episode_arrays(4)
