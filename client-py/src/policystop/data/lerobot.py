"""LeRobot-format datasets (v2.x, one parquet file per episode) in and out of our episode store.

LeRobot v2.x layout (docs/dataset-format.md, "LeRobot datasets")::

    <dataset>/
      meta/info.json           codebase_version, fps, features {name: {dtype, shape, names}},
                               total_episodes, chunks_size, data_path template, ...
      meta/episodes.jsonl      {"episode_index", "tasks", "length", ...} per line
      meta/tasks.jsonl         {"task_index", "task"} per line
      meta/episodes_stats.jsonl  per-episode min/max/mean/std/count of every feature (v2.1)
      data/chunk-000/episode_000000.parquet   one row per frame

`import_lerobot` reads a local dataset into a new store: the features named by a `LeRobotMapping`
(concatenated in order) become `state` and `action`, every episode a demonstration whose `seed`
is its episode_index (or the `seed` our exporter put in episodes.jsonl) and whose `success` is
"any next.success" (True where the dataset has no next.success). `export_lerobot` writes a store
as a v2.1 dataset that LeRobot's own loader reads.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from policystop.data.store import Episode, EpisodeStore, EpisodeWriter, StoreError

READABLE_VERSIONS = ("v2.0", "v2.1")
WRITTEN_VERSION = "v2.1"
DEFAULT_DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
DEFAULT_CHUNKS_SIZE = 1000  # episodes per data/chunk-XXX folder, LeRobot's default
# Our tasks step at 10 Hz (docs/dataset-format.md, "Tasks"); a store may say otherwise in
# `control_hz` (collect writes it, import_lerobot copies the dataset's fps into it).
DEFAULT_FPS = 10
SUCCESS_FEATURE = "next.success"
DONE_FEATURE = "next.done"
# The per-frame bookkeeping columns every LeRobot dataset has, with LeRobot's dtypes.
INDEX_FEATURES = {"timestamp": "float32", "frame_index": "int64", "episode_index": "int64",
                  "index": "int64", "task_index": "int64"}


@dataclass(frozen=True)
class LeRobotMapping:
    """Which LeRobot features become our `state` and `action`: each list concatenated in order
    along the feature axis (a scalar feature contributes one column)."""

    state_keys: tuple[str, ...] = ("observation.state",)
    action_keys: tuple[str, ...] = ("action",)

    def as_attrs(self) -> dict[str, list[str]]:
        return {"state": list(self.state_keys), "action": list(self.action_keys)}


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        raise StoreError(f"{path} is missing: not a LeRobot v2.x dataset")
    lines = [line for line in path.read_text().splitlines() if line.strip()]
    try:
        return [json.loads(line) for line in lines]
    except json.JSONDecodeError as error:
        raise StoreError(f"{path}: not JSON lines ({error})") from error


def _read_info(dataset: Path) -> dict[str, Any]:
    path = dataset / "meta" / "info.json"
    if not path.is_file():
        raise StoreError(f"{dataset} has no meta/info.json: not a LeRobot dataset")
    info = json.loads(path.read_text())
    version = info.get("codebase_version")
    if version not in READABLE_VERSIONS:
        # v3.0 packs many episodes per file with a parquet episode index: another layout
        raise StoreError(f"{path}: codebase_version {version!r}; only "
                         f"{', '.join(READABLE_VERSIONS)} (one parquet file per episode) are read")
    for key in ("fps", "features", "data_path", "chunks_size"):
        if key not in info:
            raise StoreError(f"{path} lacks {key!r}")
    return info


def _feature_width(info: dict[str, Any], key: str) -> int:
    features = info["features"]
    if key not in features:
        raise StoreError(f"feature {key!r} is not in meta/info.json; the dataset has "
                         f"{', '.join(sorted(features))}")
    shape = list(features[key].get("shape", []))
    if len(shape) != 1 or features[key].get("dtype") in ("image", "video", "string"):
        raise StoreError(f"feature {key!r} ({features[key].get('dtype')}, shape {shape}) is not a "
                         "1-D numeric vector: only those map to state or action")
    return int(shape[0])


def _column_matrix(table: pa.Table, key: str, width: int, where: Path) -> np.ndarray:
    """A feature's column as a [T, width] float32 array: a list column of `width` values per row,
    or (width 1) a scalar column."""
    if key not in table.column_names:
        raise StoreError(f"{where} has no column {key!r}")
    column = table.column(key).combine_chunks()
    if column.null_count:
        raise StoreError(f"{where}: column {key!r} has {column.null_count} missing values")
    if pa.types.is_list(column.type) or pa.types.is_large_list(column.type) \
            or pa.types.is_fixed_size_list(column.type):
        lengths = pc.list_value_length(column).to_numpy(zero_copy_only=False)
        if len(lengths) and (lengths != width).any():
            row = int(np.argmax(lengths != width))
            raise StoreError(f"{where}: column {key!r} row {row} has {int(lengths[row])} values, "
                             f"meta/info.json declares {width}")
        values = column.flatten().to_numpy(zero_copy_only=False)
    else:
        if width != 1:
            raise StoreError(f"{where}: column {key!r} holds one value per row, meta/info.json "
                             f"declares {width}")
        values = column.to_numpy(zero_copy_only=False)
    if not np.issubdtype(values.dtype, np.number) and values.dtype != np.bool_:
        raise StoreError(f"{where}: column {key!r} is {column.type}, not numeric")
    return values.astype(np.float32).reshape(len(column), width)


def _mapped(table: pa.Table, keys: Sequence[str], widths: dict[str, int],
            where: Path) -> np.ndarray:
    return np.concatenate([_column_matrix(table, key, widths[key], where) for key in keys], axis=1)


def _episode_seeds(entries: list[dict[str, Any]], episodes_path: Path) -> tuple[list[int], str]:
    """Every entry's `seed` where our exporter wrote one into each, else its episode_index."""
    with_seed = [entry for entry in entries if "seed" in entry]
    if not with_seed:
        return [int(entry["episode_index"]) for entry in entries], "episode_index"
    if len(with_seed) != len(entries):
        raise StoreError(f"{episodes_path}: {len(with_seed)} of {len(entries)} episodes carry a "
                         "'seed': either all or none")
    return [int(entry["seed"]) for entry in entries], "episodes.jsonl seed"


def import_lerobot(dataset: str | os.PathLike, out: str | os.PathLike,
                   mapping: LeRobotMapping = LeRobotMapping(), task: str | None = None,
                   ) -> EpisodeStore:
    """Read the local LeRobot v2.x dataset folder `dataset` into a new store at `out`.

    Refused with a StoreError before or while reading (and then no store is left at `out`): an
    existing `out`, a feature of the mapping missing from info.json or a parquet file, a width
    other than info.json's, frames out of order (frame_index not 0, 1, ...), an episode whose row
    count or episode_index disagrees with episodes.jsonl. `task` becomes the store's `task`
    attribute (our task name; the dataset's own task strings are kept as `lerobot.tasks`).
    """
    dataset, out = Path(dataset), Path(out)
    if out.exists():
        raise StoreError(f"{out} exists: import into a new store")
    if not mapping.state_keys or not mapping.action_keys:
        raise StoreError("the mapping needs at least one state key and one action key")
    info = _read_info(dataset)
    widths = {key: _feature_width(info, key) for key in (*mapping.state_keys, *mapping.action_keys)}
    episodes_path = dataset / "meta" / "episodes.jsonl"
    entries = _read_jsonl(episodes_path)
    for line, entry in enumerate(entries, 1):
        if "episode_index" not in entry or "length" not in entry:
            raise StoreError(f"{episodes_path} line {line} lacks episode_index or length")
    entries.sort(key=lambda entry: entry["episode_index"])
    if "total_episodes" in info and info["total_episodes"] != len(entries):
        raise StoreError(f"meta/info.json counts {info['total_episodes']} episodes, "
                         f"{episodes_path} lists {len(entries)}")
    seeds, seed_from = _episode_seeds(entries, episodes_path)
    has_success = SUCCESS_FEATURE in info["features"]
    tasks = [entry["task"] for entry in _read_jsonl(dataset / "meta" / "tasks.jsonl")]
    attrs = {
        "source": "lerobot",
        "lerobot": {"dataset": str(dataset.resolve()), "codebase_version": info["codebase_version"],
                    "fps": info["fps"], "mapping": mapping.as_attrs(), "tasks": tasks,
                    "seed": f"the LeRobot {seed_from}",
                    "success": f"any {SUCCESS_FEATURE}" if has_success
                    else f"no {SUCCESS_FEATURE} in the dataset: every episode a success"},
        "control_hz": info["fps"],
        "obs_dim": sum(widths[key] for key in mapping.state_keys),
        "act_dim": sum(widths[key] for key in mapping.action_keys),
    }
    if task is not None:
        attrs["task"] = task
    try:
        with EpisodeWriter(out, mode="w", attrs=attrs) as writer:
            for entry, seed in zip(entries, seeds):
                writer.append(_read_episode(dataset, info, entry, seed, mapping, widths,
                                            has_success))
    except BaseException:
        shutil.rmtree(out, ignore_errors=True)
        raise
    return EpisodeStore(out)


def _read_episode(dataset: Path, info: dict[str, Any], entry: dict[str, Any], seed: int,
                  mapping: LeRobotMapping, widths: dict[str, int], has_success: bool) -> Episode:
    index = int(entry["episode_index"])
    path = dataset / info["data_path"].format(episode_chunk=index // int(info["chunks_size"]),
                                              episode_index=index)
    if not path.is_file():
        raise StoreError(f"episode {index}: {path} is missing")
    table = pq.read_table(path)
    if table.num_rows != int(entry["length"]):
        raise StoreError(f"{path} has {table.num_rows} rows, meta/episodes.jsonl gives episode "
                         f"{index} length {entry['length']}")
    for column in ("frame_index", "episode_index"):
        if column not in table.column_names:
            raise StoreError(f"{path} has no column {column!r}")
    frames = table.column("frame_index").to_numpy()
    if not np.array_equal(frames, np.arange(table.num_rows)):
        row = int(np.argmax(frames != np.arange(table.num_rows)))
        raise StoreError(f"{path}: rows out of frame order: row {row} has frame_index "
                         f"{int(frames[row])} (expected 0, 1, ... in order)")
    if (table.column("episode_index").to_numpy() != index).any():
        raise StoreError(f"{path}: rows of another episode_index than {index}")
    success = True
    if has_success:
        success = bool(_column_matrix(table, SUCCESS_FEATURE, 1, path).any())
    return Episode(state=_mapped(table, mapping.state_keys, widths, path),
                   action=_mapped(table, mapping.action_keys, widths, path),
                   meta={"seed": seed, "success": success})


def _vector_feature(width: int) -> dict[str, Any]:
    return {"dtype": "float32", "shape": [width], "names": None}


def _feature_stats(values: np.ndarray) -> dict[str, list]:
    """LeRobot's per-episode statistics of one feature (its compute_episode_stats: over the
    frames, a scalar feature kept as one-element lists)."""
    keepdims = values.ndim == 1
    return {"min": np.min(values, axis=0, keepdims=keepdims).tolist(),
            "max": np.max(values, axis=0, keepdims=keepdims).tolist(),
            "mean": np.mean(values, axis=0, keepdims=keepdims).tolist(),
            "std": np.std(values, axis=0, keepdims=keepdims).tolist(),
            "count": [len(values)]}


def _step_success(episode: Episode, where: str) -> np.ndarray:
    """next.success per frame: a rollout's own per-step `success`, else (a demonstration) True at
    the last frame of a successful episode, so that "any" gives back the episode's label."""
    if "success" in episode.data:
        steps = np.asarray(episode.data["success"], np.bool_).reshape(-1)
        if bool(steps.any()) != bool(episode.meta["success"]):
            raise StoreError(f"{where}: meta success {episode.meta['success']} but per-step "
                             f"success {'somewhere' if steps.any() else 'nowhere'}")
        return steps
    steps = np.zeros(episode.length, np.bool_)
    steps[-1] = bool(episode.meta["success"])
    return steps


def export_lerobot(store: str | os.PathLike | EpisodeStore, out: str | os.PathLike,
                   task: str | None = None) -> dict[str, Any]:
    """Write the episodes of `store` as a LeRobot v2.1 dataset folder `out` (new); returns its
    info.json. Each episode keeps its order as episode_index; its meta scalars (seed, success,
    failure, unsafe, ...) go into its episodes.jsonl entry. Only state, action and success are
    written per frame (other per-step arrays, e.g. a rollout's info signals, stay behind)."""
    store = store if isinstance(store, EpisodeStore) else EpisodeStore(store)
    out = Path(out)
    task = task if task is not None else store.attrs.get("task")
    if task is None:
        raise StoreError(f"{store.path} has no 'task' attribute: name the task to export")
    if out.exists():
        raise StoreError(f"{out} exists: export into a new folder")
    if not len(store):
        raise StoreError(f"{store.path} holds no episodes")
    fps = int(store.attrs.get("control_hz", DEFAULT_FPS))
    first = store[0]
    features = {"observation.state": _vector_feature(first.state.shape[1]),
                "action": _vector_feature(first.action.shape[1]),
                **{name: {"dtype": dtype, "shape": [1], "names": None}
                   for name, dtype in INDEX_FEATURES.items()},
                DONE_FEATURE: {"dtype": "bool", "shape": [1], "names": None},
                SUCCESS_FEATURE: {"dtype": "bool", "shape": [1], "names": None}}
    info = {"codebase_version": WRITTEN_VERSION, "robot_type": None,
            "total_episodes": len(store), "total_frames": store.n_steps, "total_tasks": 1,
            "total_videos": 0, "total_chunks": (len(store) - 1) // DEFAULT_CHUNKS_SIZE + 1,
            "chunks_size": DEFAULT_CHUNKS_SIZE, "fps": fps, "splits": {"train": f"0:{len(store)}"},
            "data_path": DEFAULT_DATA_PATH, "video_path": None, "features": features}
    (out / "meta").mkdir(parents=True)
    try:
        entries, stats = [], []
        for index, episode in enumerate(store):
            columns = _episode_columns(episode, index, int(store.episode_slice(index).start), fps,
                                       f"{store.path} episode {index}")
            path = out / DEFAULT_DATA_PATH.format(episode_chunk=index // DEFAULT_CHUNKS_SIZE,
                                                  episode_index=index)
            path.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(_episode_table(columns), path)
            entries.append({"episode_index": index, "tasks": [task], "length": episode.length,
                            **episode.meta})
            stats.append({"episode_index": index, "stats": {
                name: _feature_stats(values) for name, values in columns.items()}})
        _write_jsonl(out / "meta" / "episodes.jsonl", entries)
        _write_jsonl(out / "meta" / "episodes_stats.jsonl", stats)
        _write_jsonl(out / "meta" / "tasks.jsonl", [{"task_index": 0, "task": task}])
        (out / "meta" / "info.json").write_text(json.dumps(info, indent=4) + "\n")
    except BaseException:
        shutil.rmtree(out, ignore_errors=True)
        raise
    return info


def _episode_columns(episode: Episode, index: int, first_frame: int, fps: int,
                     where: str) -> dict[str, np.ndarray]:
    """The frame columns of one episode, in info.json's feature order."""
    frames = np.arange(episode.length)
    done = np.zeros(episode.length, np.bool_)
    done[-1] = True
    return {"observation.state": np.asarray(episode.state, np.float32),
            "action": np.asarray(episode.action, np.float32),
            "timestamp": (frames / fps).astype(np.float32),
            "frame_index": frames.astype(np.int64),
            "episode_index": np.full(episode.length, index, np.int64),
            "index": (first_frame + frames).astype(np.int64),
            "task_index": np.zeros(episode.length, np.int64),
            DONE_FEATURE: done,
            SUCCESS_FEATURE: _step_success(episode, where)}


def _episode_table(columns: dict[str, np.ndarray]) -> pa.Table:
    """Vectors as fixed-size lists and the rest as plain columns: the Arrow types that
    Hugging Face `datasets` gives LeRobot's Sequence(length=n) and Value features."""
    arrays = {}
    for name, values in columns.items():
        if values.ndim == 2:
            arrays[name] = pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)),
                                                              values.shape[1])
        else:
            arrays[name] = pa.array(values)
    return pa.table(arrays)


def _write_jsonl(path: Path, rows: list[dict[str, Any]]) -> None:
    path.write_text("".join(json.dumps(row) + "\n" for row in rows))
