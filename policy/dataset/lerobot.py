"""A LeRobot v3.0 dataset on disk, written and read with pyarrow only (no ``lerobot`` dependency).

Layout (``root/``)::

    meta/info.json                                 codebase_version "v3.0", fps, features, totals, path templates
    meta/tasks.parquet                             the seven moods as tasks (task_index = one-hot position)
    meta/stats.json                                per-feature min/max/mean/std/count over the dataset
    meta/episodes/chunk-000/file-000.parquet       one row per episode: indices, length, file location, stats/...
    data/chunk-XXX/file-YYY.parquet                the frames

Writing rules (what keeps finished episodes safe):

* Each episode goes to a **new** data file (file index = episode index mod
  ``chunks_size``, chunk = episode index div ``chunks_size``); an existing
  data file is never rewritten. LeRobot v3.0 readers locate episodes through
  ``meta/episodes`` (``data/chunk_index``, ``data/file_index``,
  ``dataset_from_index``, ``dataset_to_index``), so one file per episode is
  a valid v3.0 layout; every file stays far below ``data_files_size_in_mb``.
* Every file is written to a temp name, fsynced and renamed. The commit point
  of an episode is the rename of ``meta/episodes/...parquet``; ``info.json``,
  ``stats.json`` and ``tasks.parquet`` are derived from it and rewritten
  after it. On open, a data file no episode references (a crash between the
  two renames) is removed, and derived files that disagree with the episode
  table are rewritten (both reported in :attr:`LeRobotWriter.repairs`).
* Each episode row carries ``teleop/data_sha256``, the checksum of its data
  file, so :func:`validate` detects any change to a finished episode.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from numpy.typing import NDArray

from policy.dataset import stats as S
from policy.dataset.features import CODEBASE_VERSION, DEFAULT_FEATURES, FPS, MOODS, NUMPY_DTYPES, ROBOT_TYPE, RowError, check_row, row_keys
from policy.dataset.io import TMP_PREFIX, atomic_write_json, atomic_write_parquet

CHUNKS_SIZE = 1000
DATA_FILES_SIZE_IN_MB = 100
VIDEO_FILES_SIZE_IN_MB = 500
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"

INFO_KEYS = (
    "codebase_version",
    "robot_type",
    "total_episodes",
    "total_frames",
    "total_tasks",
    "chunks_size",
    "data_files_size_in_mb",
    "video_files_size_in_mb",
    "fps",
    "splits",
    "data_path",
    "video_path",
    "features",
)
EPISODE_COLUMNS = (
    "episode_index",
    "tasks",
    "length",
    "data/chunk_index",
    "data/file_index",
    "dataset_from_index",
    "dataset_to_index",
    "meta/episodes/chunk_index",
    "meta/episodes/file_index",
)
#: teleop-rt's own episode columns (LeRobot keeps unknown columns).
TELEOP_COLUMNS = {
    "teleop/recording_id": pa.string(),
    "teleop/start_unix_ns": pa.int64(),
    "teleop/source": pa.string(),  # operator | cli | import:<file> | recovered
    "teleop/recovered": pa.bool_(),
    "teleop/rows_dropped": pa.int64(),  # rows lost to a full writer queue or refused as malformed
    "teleop/data_sha256": pa.string(),
    "teleop/rows_repeated": pa.int64(),  # rows repeating a missed 10 Hz slot (the loop was late)
}
#: Values of teleop columns for episodes written before the column existed.
TELEOP_DEFAULTS: dict[str, Any] = {"teleop/rows_repeated": 0}

_ARROW = {"float32": pa.float32(), "float64": pa.float64(), "int64": pa.int64(), "bool": pa.bool_()}


class DatasetError(Exception):
    """The dataset on disk is not what this module wrote (message says what and where)."""


class CommittedButStale(OSError):
    """The episode is committed (in ``meta/episodes``) but the derived metadata could not be rewritten.

    ``meta`` is the committed episode; do not append it again. The derived
    files are fixed by :meth:`LeRobotWriter.rewrite_derived` or on the next open.
    """

    def __init__(self, meta: EpisodeMeta, cause: OSError) -> None:
        super().__init__(cause.errno, f"episode {meta.episode_index} committed, derived metadata not rewritten: {cause.strerror or cause}")
        self.meta = meta


@dataclass(frozen=True)
class EpisodeMeta:
    """One committed episode."""

    episode_index: int
    mood: str
    length: int
    from_index: int
    to_index: int
    path: Path
    recording_id: str
    source: str
    recovered: bool
    rows_dropped: int
    rows_repeated: int = 0


def data_path(episode_index: int, chunks_size: int = CHUNKS_SIZE) -> str:
    """Relative data file of an episode."""
    return DATA_PATH.format(chunk_index=episode_index // chunks_size, file_index=episode_index % chunks_size)


def arrow_schema(features: dict[str, dict[str, Any]]) -> pa.Schema:
    """The data files' schema: scalars for shape [1], fixed-size lists otherwise (HF ``Sequence(length=n)``)."""
    fields = []
    for name, spec in features.items():
        if spec["dtype"] == "video":
            continue
        t = _ARROW[spec["dtype"]]
        fields.append(pa.field(name, t if spec["shape"] == [1] else pa.list_(t, spec["shape"][0]), nullable=False))
    return pa.schema(fields)


def frames_table(features: dict[str, dict[str, Any]], columns: dict[str, NDArray[Any]]) -> pa.Table:
    """A data table from per-feature arrays (n,) or (n, dim)."""
    schema = arrow_schema(features)
    arrays = []
    for field in schema:
        spec = features[field.name]
        values = np.ascontiguousarray(columns[field.name], dtype=NUMPY_DTYPES[spec["dtype"]])
        if spec["shape"] == [1]:
            arrays.append(pa.array(values.reshape(-1), type=field.type))
        else:
            flat = pa.array(values.reshape(-1), type=_ARROW[spec["dtype"]])
            arrays.append(pa.FixedSizeListArray.from_arrays(flat, spec["shape"][0]))
    return pa.Table.from_arrays(arrays, schema=schema)


def rows_to_columns(rows: Sequence[dict[str, Any]], features: dict[str, dict[str, Any]]) -> dict[str, NDArray[Any]]:
    """Stack checked rows (see :func:`~policy.dataset.features.check_row`) into per-feature arrays."""
    out: dict[str, NDArray[Any]] = {}
    for key in row_keys(features):
        spec = features[key]
        out[key] = np.array([r[key] for r in rows], dtype=NUMPY_DTYPES[spec["dtype"]])
    return out


def tasks_table() -> pa.Table:
    """``meta/tasks.parquet``: the seven moods, task_index = position in :data:`MOODS`.

    Written with pandas metadata so ``pandas.read_parquet`` gives LeRobot's
    frame (index ``task``, column ``task_index``).
    """
    table = pa.table({"task_index": pa.array(range(len(MOODS)), pa.int64()), "task": pa.array(MOODS, pa.string())})
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}
        ],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


class LeRobotWriter:
    """Appends episodes to a LeRobot v3.0 dataset (creating it if needed).

    Not thread-safe: one writer (one thread) per dataset folder.
    """

    def __init__(self, root: str | Path, features: dict[str, dict[str, Any]], robot_type: str = ROBOT_TYPE, fps: int = FPS) -> None:
        """Open or create ``root``.

        Raises:
            DatasetError: ``root`` holds a dataset with other features or fps.
        """
        self.root = Path(root)
        self.features = features
        self.robot_type = robot_type
        self.fps = fps
        self.repairs: list[str] = []
        self._episodes: list[dict[str, Any]] = []
        self._stats: list[dict[str, dict[str, list[float]]]] = []
        self.root.mkdir(parents=True, exist_ok=True)
        info_file = self.root / INFO_PATH
        if info_file.exists():
            info = json.loads(info_file.read_text())
            if info.get("features") != features or info.get("fps") != fps:
                raise DatasetError(f"{info_file}: features or fps differ from this recorder's; record into a new folder")
        episodes_file = self.root / EPISODES_PATH
        if episodes_file.exists():
            table = pq.read_table(episodes_file)
            for row in table.to_pylist():
                stats = {}
                for key in features:
                    if f"stats/{key}/mean" in row:
                        stats[key] = {s: row[f"stats/{key}/{s}"] for s in S.STAT_KEYS}
                self._stats.append(stats)
                self._episodes.append({k: v for k, v in row.items() if not k.startswith("stats/")})
        self._repair()

    # -- state -----------------------------------------------------------------

    @property
    def total_episodes(self) -> int:
        return len(self._episodes)

    @property
    def total_frames(self) -> int:
        return int(self._episodes[-1]["dataset_to_index"]) if self._episodes else 0

    def recording_ids(self) -> set[str]:
        """``teleop/recording_id`` of every committed episode."""
        return {e["teleop/recording_id"] for e in self._episodes}

    def _repair(self) -> None:
        """Remove data files no episode references; rewrite derived meta if it disagrees."""
        referenced = {self.root / data_path(e["episode_index"]) for e in self._episodes}
        data_dir = self.root / "data"
        if data_dir.exists():
            for f in sorted(data_dir.glob("chunk-*/*")):
                if f.name.startswith(TMP_PREFIX) or (f.suffix == ".parquet" and f not in referenced):
                    f.unlink()
                    self.repairs.append(f"removed {f.relative_to(self.root)}: written but never committed (interrupted write)")
        for f in (self.root / "meta").glob(f"**/{TMP_PREFIX}*") if (self.root / "meta").exists() else []:
            f.unlink()
            self.repairs.append(f"removed {f.relative_to(self.root)}: interrupted metadata write")
        info_file = self.root / INFO_PATH
        want = self._info()
        have = json.loads(info_file.read_text()) if info_file.exists() else None
        if have != want or not (self.root / TASKS_PATH).exists() or not (self.root / STATS_PATH).exists():
            if have is not None:
                self.repairs.append("rewrote meta/info.json, stats.json, tasks.parquet from meta/episodes (interrupted commit)")
            self._write_derived()

    # -- writing ---------------------------------------------------------------

    def _info(self) -> dict[str, Any]:
        n = self.total_episodes
        return {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self.robot_type,
            "total_episodes": n,
            "total_frames": self.total_frames,
            "total_tasks": len(MOODS),
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": DATA_FILES_SIZE_IN_MB,
            "video_files_size_in_mb": VIDEO_FILES_SIZE_IN_MB,
            "fps": self.fps,
            "splits": {"train": f"0:{n}"},
            "data_path": DATA_PATH,
            "video_path": None,  # no video features yet (head-camera video: see docs/dataset.md)
            "features": self.features,
        }

    def _write_derived(self) -> None:
        atomic_write_parquet(self.root / TASKS_PATH, tasks_table())
        atomic_write_json(self.root / STATS_PATH, S.aggregate(self._stats))
        atomic_write_json(self.root / INFO_PATH, self._info())

    def append_episode(
        self,
        rows: Sequence[dict[str, Any]],
        mood: str,
        *,
        recording_id: str,
        start_unix_ns: int = 0,
        source: str = "cli",
        recovered: bool = False,
        rows_dropped: int = 0,
        rows_repeated: int = 0,
    ) -> EpisodeMeta:
        """Commit one episode (rows in time order, at ``fps``); returns its metadata.

        ``timestamp``, ``frame_index``, ``episode_index``, ``index`` and
        ``task_index`` are filled here; rows carry the other features.

        Raises:
            RowError: a row does not fit the features (nothing is written).
            ValueError: no rows, or an unknown mood.
        """
        if not rows:
            raise ValueError("an episode needs at least one row")
        if mood not in MOODS:
            raise ValueError(f"unknown mood {mood!r}; expected one of {', '.join(MOODS)}")
        checked = [check_row(r, self.features) for r in rows]
        n = len(checked)
        ep = self.total_episodes
        start = self.total_frames
        columns = rows_to_columns(checked, self.features)
        columns["timestamp"] = np.arange(n, dtype=np.float64) / self.fps
        columns["frame_index"] = np.arange(n)
        columns["episode_index"] = np.full(n, ep)
        columns["index"] = np.arange(start, start + n)
        columns["task_index"] = np.full(n, MOODS.index(mood))
        table = frames_table(self.features, columns)
        rel = data_path(ep)
        data = atomic_write_parquet(self.root / rel, table)
        ep_stats = {k: S.column_stats(columns[k]) for k in self.features if self.features[k]["dtype"] != "video"}
        record = {
            "episode_index": ep,
            "tasks": [mood],
            "length": n,
            "data/chunk_index": ep // CHUNKS_SIZE,
            "data/file_index": ep % CHUNKS_SIZE,
            "dataset_from_index": start,
            "dataset_to_index": start + n,
            "meta/episodes/chunk_index": 0,
            "meta/episodes/file_index": 0,
            "teleop/recording_id": recording_id,
            "teleop/start_unix_ns": int(start_unix_ns),
            "teleop/source": source,
            "teleop/recovered": bool(recovered),
            "teleop/rows_dropped": int(rows_dropped),
            "teleop/data_sha256": _sha256(data),
            "teleop/rows_repeated": int(rows_repeated),
        }
        self._write_episodes(self._episodes + [record], self._stats + [ep_stats])  # the commit point
        self._episodes.append(record)
        self._stats.append(ep_stats)
        meta = EpisodeMeta(
            ep, mood, n, start, start + n, self.root / rel, recording_id, source, recovered, rows_dropped, int(rows_repeated)
        )
        try:
            self._write_derived()
        except OSError as exc:  # committed all the same: the derived files are rewritten by rewrite_derived() or the next open
            raise CommittedButStale(meta, exc) from exc
        return meta

    def rewrite_derived(self) -> None:
        """Rewrite ``info.json``, ``stats.json``, ``tasks.parquet`` from the episode table (after a :class:`CommittedButStale`)."""
        self._write_derived()

    def _write_episodes(self, episodes: list[dict[str, Any]], stats: list[dict[str, dict[str, list[float]]]]) -> None:
        cols: dict[str, pa.Array] = {
            "episode_index": pa.array([e["episode_index"] for e in episodes], pa.int64()),
            "tasks": pa.array([e["tasks"] for e in episodes], pa.list_(pa.string())),
        }
        for key in EPISODE_COLUMNS[2:]:
            cols[key] = pa.array([e[key] for e in episodes], pa.int64())
        for key, t in TELEOP_COLUMNS.items():
            cols[key] = pa.array([e.get(key, TELEOP_DEFAULTS.get(key)) for e in episodes], t)
        for key in stats[0] if stats else ():
            for s in S.STAT_KEYS:
                t = pa.list_(pa.int64()) if s == "count" else pa.list_(pa.float64())
                cols[f"stats/{key}/{s}"] = pa.array([st[key][s] for st in stats], t)
        atomic_write_parquet(self.root / EPISODES_PATH, pa.table(cols))


# ------------------------------------------------------------------------------------------- reading


class LeRobotReader:
    """Reads a LeRobot v3.0 dataset folder (any that follows the layout, not only ours)."""

    def __init__(self, root: str | Path) -> None:
        """Raises:
        DatasetError: no ``meta/info.json`` or ``meta/episodes``, or no positive finite ``fps`` in it.
        """
        self.root = Path(root)
        info_file = self.root / INFO_PATH
        if not info_file.exists():
            raise DatasetError(f"{self.root}: not a dataset (no {INFO_PATH})")
        try:
            self.info: dict[str, Any] = json.loads(info_file.read_bytes().decode("utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError, OSError) as exc:
            raise DatasetError(f"{info_file}: not JSON ({exc})") from None
        if not isinstance(self.info, dict):
            raise DatasetError(f"{info_file}: not a JSON object")
        features = self.info.get("features", {})
        if not isinstance(features, dict) or not all(isinstance(v, dict) for v in features.values()):
            raise DatasetError(f"{info_file}: 'features' is not an object of feature objects")
        self.features: dict[str, dict[str, Any]] = features
        fps = self.info.get("fps")
        if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not math.isfinite(fps) or fps <= 0:
            # Every frame time is index / fps: without a usable one nothing can be read, replayed or trained in time.
            raise DatasetError(f"{info_file}: 'fps' must be a positive finite number, got {fps!r}")
        self.fps: float = fps
        ep_dir = self.root / "meta" / "episodes"
        files = sorted(ep_dir.glob("chunk-*/file-*.parquet")) if ep_dir.exists() else []
        rows: list[dict[str, Any]] = []
        for f in files:
            try:
                table = pq.read_table(f)
                keep = [c for c in table.column_names if not c.startswith("stats/")]
                rows.extend(table.select(keep).to_pylist())
            except (pa.ArrowException, OSError, UnicodeDecodeError, ValueError) as exc:  # a damaged footer can garble names too
                raise DatasetError(f"{f.relative_to(self.root)}: unreadable parquet ({type(exc).__name__}: {exc})") from None
        if not all(isinstance(e.get("episode_index"), int) for e in rows):
            raise DatasetError(f"{EPISODES_PATH}: an episode without an integer episode_index")
        self.episodes = sorted(rows, key=lambda e: e["episode_index"])

    def __len__(self) -> int:
        return len(self.episodes)

    def episode_meta(self, episode_index: int) -> dict[str, Any]:
        """The ``meta/episodes`` row of an episode.

        Raises:
            DatasetError: no such episode.
        """
        for e in self.episodes:
            if e["episode_index"] == episode_index:
                return e
        raise DatasetError(f"no episode {episode_index} (the dataset has {len(self.episodes)})")

    def episode_file(self, episode_index: int) -> Path:
        """The data file holding an episode."""
        e = self.episode_meta(episode_index)
        template = self.info.get("data_path", DATA_PATH)
        return self.root / template.format(chunk_index=e["data/chunk_index"], file_index=e["data/file_index"])

    def episode_table(self, episode_index: int) -> pa.Table:
        """The episode's frames (rows of its data file between the episode's global indices)."""
        e = self.episode_meta(episode_index)
        path = self.episode_file(episode_index)
        try:
            table = pq.read_table(path)
        except (pa.ArrowInvalid, OSError) as exc:
            raise DatasetError(f"{path.relative_to(self.root)}: unreadable parquet ({exc})") from None
        index = table.column("index").to_numpy()
        mask = (index >= e["dataset_from_index"]) & (index < e["dataset_to_index"])
        return table.filter(pa.array(mask))

    def episode_arrays(self, episode_index: int) -> dict[str, NDArray[Any]]:
        """The episode's features as numpy arrays: (n,) for scalars, (n, dim) for vectors."""
        table = self.episode_table(episode_index)
        out = {}
        for name in table.column_names:
            col = table.column(name).combine_chunks()
            if pa.types.is_fixed_size_list(col.type):
                out[name] = col.flatten().to_numpy(zero_copy_only=False).reshape(len(col), col.type.list_size)
            else:
                out[name] = col.to_numpy(zero_copy_only=False)
        return out

    def tasks(self) -> list[str]:
        """Task strings ordered by task_index."""
        t = pq.read_table(self.root / TASKS_PATH).to_pydict()
        return [task for _, task in sorted(zip(t["task_index"], t["task"]))]


# ------------------------------------------------------------------------------------------- validation


def validate(root: str | Path) -> list[str]:
    """Check a dataset folder against the LeRobot v3.0 layout and its own metadata.

    Returns:
        Problems, one clear sentence each, naming the file; empty when valid.
        Never raises on a damaged dataset.
    """
    try:
        return _validate(Path(root))
    except (KeyError, TypeError, ValueError, AttributeError, IndexError, OverflowError, pa.ArrowException, OSError) as exc:
        # Metadata of the right syntax but the wrong shape (a null where a number belongs, ...): say so, do not crash.
        return [f"{root}: metadata of an unexpected shape ({type(exc).__name__}: {exc})"]


def _validate(root: Path) -> list[str]:
    problems: list[str] = []
    try:
        reader = LeRobotReader(root)
    except DatasetError as exc:
        return [str(exc)]
    info = reader.info
    for key in INFO_KEYS:
        if key not in info:
            problems.append(f"{INFO_PATH}: missing key {key!r}")
    if problems:
        return problems
    if info["codebase_version"] != CODEBASE_VERSION:
        problems.append(f"{INFO_PATH}: codebase_version is {info['codebase_version']!r}, expected {CODEBASE_VERSION!r}")
    for name, spec in info["features"].items():
        if not {"dtype", "shape", "names"} <= set(spec):
            problems.append(f"{INFO_PATH}: feature {name!r} lacks dtype/shape/names")
        elif spec["names"] is not None and spec["dtype"] != "video" and len(spec["names"]) != spec["shape"][0]:
            problems.append(f"{INFO_PATH}: feature {name!r} has {len(spec['names'])} names for shape {spec['shape']}")
    for name in DEFAULT_FEATURES:
        if name not in info["features"]:
            problems.append(f"{INFO_PATH}: standard feature {name!r} missing")
    if problems:
        return problems
    episodes = reader.episodes
    for col in EPISODE_COLUMNS:
        if episodes and col not in episodes[0]:
            problems.append(f"{EPISODES_PATH}: missing column {col!r}")
    if problems:
        return problems
    n = len(episodes)
    if info["total_episodes"] != n:
        problems.append(f"{INFO_PATH}: total_episodes is {info['total_episodes']} but meta/episodes lists {n}")
    if info["splits"].get("train") != f"0:{n}":
        problems.append(f"{INFO_PATH}: splits.train is {info['splits'].get('train')!r}, expected '0:{n}'")
    try:
        tasks = reader.tasks()
    except (OSError, pa.ArrowInvalid, KeyError) as exc:
        problems.append(f"{TASKS_PATH}: unreadable ({exc})")
        tasks = []
    if len(tasks) != info["total_tasks"]:
        problems.append(f"{TASKS_PATH}: {len(tasks)} tasks but info.json says total_tasks {info['total_tasks']}")
    if not (root / STATS_PATH).exists():
        problems.append(f"{STATS_PATH}: missing")
    expected_next = 0
    schema = arrow_schema(info["features"])
    referenced = set()
    for i, e in enumerate(episodes):
        where = f"episode {e['episode_index']}"
        if e["episode_index"] != i:
            problems.append(f"{EPISODES_PATH}: episode indices are not 0..{n - 1} (found {e['episode_index']} at position {i})")
            break
        if e["dataset_from_index"] != expected_next:
            problems.append(f"{EPISODES_PATH}: {where} starts at index {e['dataset_from_index']}, expected {expected_next}")
        if e["dataset_to_index"] - e["dataset_from_index"] != e["length"]:
            problems.append(f"{EPISODES_PATH}: {where} length {e['length']} does not match its index range")
        expected_next = e["dataset_to_index"]
        path = reader.episode_file(i)
        referenced.add(path)
        rel = path.relative_to(root)
        if not path.exists():
            problems.append(f"{rel}: missing ({where})")
            continue
        digest = e.get("teleop/data_sha256")
        if digest and _sha256(path.read_bytes()) != digest:
            problems.append(f"{rel}: checksum differs from meta/episodes ({where} was modified after it was written)")
        try:
            table = pq.read_table(path)
            columns = set(table.column_names)  # a flipped byte in the footer can garble the names themselves
        except (pa.ArrowException, OSError, UnicodeDecodeError, ValueError) as exc:
            problems.append(f"{rel}: unreadable parquet ({type(exc).__name__}: {exc})")
            continue
        if columns != set(schema.names):
            missing = sorted(set(schema.names) - columns)
            extra = sorted(columns - set(schema.names))
            problems.append(f"{rel}: columns differ from info.json features (missing {missing}, unexpected {extra})")
            continue
        for field in schema:
            if not table.schema.field(field.name).type.equals(field.type):
                problems.append(f"{rel}: column {field.name!r} is {table.schema.field(field.name).type}, expected {field.type}")
        try:
            arr = reader.episode_arrays(i)
        except DatasetError as exc:
            problems.append(str(exc))
            continue
        if len(arr["index"]) != e["length"]:
            problems.append(f"{rel}: {where} has {len(arr['index'])} frames, meta/episodes says {e['length']}")
            continue
        checks = [
            ("episode_index", np.all(arr["episode_index"] == i)),
            ("index", np.array_equal(arr["index"], np.arange(e["dataset_from_index"], e["dataset_to_index"]))),
            ("frame_index", np.array_equal(arr["frame_index"], np.arange(e["length"]))),
            ("timestamp", np.allclose(arr["timestamp"], np.arange(e["length"]) / info["fps"], atol=1e-4)),
            ("task_index", np.all((arr["task_index"] >= 0) & (arr["task_index"] < max(1, len(tasks))))),
        ]
        for col, ok in checks:
            if not ok:
                problems.append(f"{rel}: column {col!r} inconsistent with meta/episodes for {where}")
        for name, values in arr.items():
            if values.dtype.kind == "f" and not np.all(np.isfinite(values)):
                problems.append(f"{rel}: column {name!r} contains NaN or inf ({where})")
    if n and info["total_frames"] != expected_next:
        problems.append(f"{INFO_PATH}: total_frames is {info['total_frames']} but the episodes end at index {expected_next}")
    data_dir = root / "data"
    if data_dir.exists():
        for f in sorted(data_dir.glob("chunk-*/*.parquet")):
            if f not in referenced and not f.name.startswith(TMP_PREFIX):
                problems.append(f"{f.relative_to(root)}: not referenced by meta/episodes (left over from an interrupted write)")
    return problems + leftovers(root)


def leftovers(root: str | Path) -> list[str]:
    """Interrupted work in a dataset folder: temp files (``.tmp-*``) and journals waiting in ``.recording/``.

    ``teleop-rt dataset repair`` (or the recorder's next start) resolves them;
    while a recorder runs, its own running take shows here too.
    """
    from policy.dataset.journal import pending  # journal imports this module
    from policy.dataset.lock import is_locked

    root = Path(root)
    out = []
    for sub in ("meta", "data"):
        if (root / sub).exists():
            for f in sorted((root / sub).glob(f"**/{TMP_PREFIX}*")):
                out.append(f"{f.relative_to(root)}: temp file of an interrupted write (dataset repair removes it)")
    journals = pending(root)
    if journals:
        owner = is_locked(root)
        who = (
            f"; a recorder (pid {owner.get('pid')} on {owner.get('host')!r}) is writing this dataset now"
            if owner
            else "; run `teleop-rt dataset repair` to recover them"
        )
        names = ", ".join(p.name for p in journals[:5]) + (" ..." if len(journals) > 5 else "")
        out.append(f".recording/: {len(journals)} journal(s) not yet in the dataset ({names}){who}")
    return out


__all__ = [
    "CommittedButStale",
    "DatasetError",
    "EpisodeMeta",
    "LeRobotReader",
    "LeRobotWriter",
    "RowError",
    "validate",
]
