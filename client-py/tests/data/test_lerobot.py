"""LeRobot v2.x datasets in and out of the episode store: our export, a dataset written here by
hand with pyarrow (so the reader is not checked against its own writer only), the mapping, the
refusals, and the CLI round trip."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import policystop
from policystop.data import Episode, EpisodeStore, EpisodeWriter, StoreError
from policystop.data.lerobot import LeRobotMapping, export_lerobot, import_lerobot

OBS, ACT = 25, 7
LENGTHS = (5, 8, 3)
SEEDS = (11, 4, 30)


def write_rollouts(path, step_success=True):
    """Three rollouts: the middle one failed; with `step_success`, each carries its per-step
    `success` as a rollout does (the first success at some step), else only the labels."""
    rng = np.random.default_rng(0)
    with EpisodeWriter(path, mode="w", attrs={"task": "feeding", "control_hz": 10}) as writer:
        for length, seed, ok in zip(LENGTHS, SEEDS, (True, False, True)):
            data = {}
            if step_success:
                steps = np.zeros(length, np.bool_)
                steps[-1] = ok
                data["success"] = steps
                data["force_on_human"] = rng.random(length)
            writer.append(Episode(state=rng.normal(size=(length, OBS)).astype(np.float32),
                                  action=rng.normal(size=(length, ACT)).astype(np.float32),
                                  data=data,
                                  meta={"seed": seed, "success": ok, "failure": not ok,
                                        "unsafe": seed == 4}))
    return EpisodeStore(path)


def write_by_hand(root, episodes, state_keys=(("observation.state", OBS),), success=None,
                  version="v2.0", info_changes=None, lengths=None):
    """A LeRobot dataset as LeRobot's own v2.0 writer lays it out, made with pyarrow alone:
    vectors as variable-length float64 lists, several state features if asked for.
    `episodes` is a list of (state [T, sum widths], action [T, ACT]); `success` per episode a
    [T] bool array (a next.success feature) or None; `lengths` overrides episodes.jsonl's."""
    features = {key: {"dtype": "float64", "shape": [width], "names": None}
                for key, width in state_keys}
    features["action"] = {"dtype": "float64", "shape": [ACT], "names": None}
    for name in ("frame_index", "episode_index", "index", "task_index"):
        features[name] = {"dtype": "int64", "shape": [1], "names": None}
    features["timestamp"] = {"dtype": "float32", "shape": [1], "names": None}
    if success is not None:
        features["next.success"] = {"dtype": "bool", "shape": [1], "names": None}
    info = {"codebase_version": version, "robot_type": "arm", "total_episodes": len(episodes),
            "total_frames": sum(len(s) for s, _ in episodes), "total_tasks": 1, "total_videos": 0,
            "total_chunks": 1, "chunks_size": 2, "fps": 30, "splits": {"train": "0:3"},
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "video_path": None, "features": features, **(info_changes or {})}
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps(info))
    (root / "meta" / "tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": "Feed"}) + "\n")
    lengths = lengths or [len(s) for s, _ in episodes]
    (root / "meta" / "episodes.jsonl").write_text("".join(
        json.dumps({"episode_index": i, "tasks": ["Feed"], "length": n}) + "\n"
        for i, n in enumerate(lengths)))
    first = 0
    for i, (state, action) in enumerate(episodes):
        t = len(state)
        columns, start = {}, 0
        for key, width in state_keys:
            columns[key] = pa.array(state[:, start:start + width].astype(np.float64).tolist())
            start += width
        columns["action"] = pa.array(action.astype(np.float64).tolist())
        columns.update(timestamp=pa.array((np.arange(t) / 30).astype(np.float32)),
                       frame_index=pa.array(np.arange(t)), episode_index=pa.array(np.full(t, i)),
                       index=pa.array(first + np.arange(t)), task_index=pa.array(np.zeros(t, int)))
        if success is not None:
            columns["next.success"] = pa.array(success[i])
        # chunks of 2 episodes: episode 2 lies in chunk-001
        path = root / f"data/chunk-{i // 2:03d}/episode_{i:06d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(columns), path)
        first += t


def hand_episodes(width=OBS):
    rng = np.random.default_rng(1)
    return [(rng.normal(size=(n, width)), rng.normal(size=(n, ACT))) for n in LENGTHS]


def test_export_writes_the_lerobot_v21_layout(tmp_path):
    store = write_rollouts(tmp_path / "rollouts.zarr")
    info = export_lerobot(store, tmp_path / "lerobot")
    root = tmp_path / "lerobot"
    assert json.loads((root / "meta/info.json").read_text()) == info
    assert info["codebase_version"] == "v2.1" and info["fps"] == 10
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (3, 16, 1)
    assert info["splits"] == {"train": "0:3"} and info["video_path"] is None
    assert info["features"]["observation.state"] == {"dtype": "float32", "shape": [OBS],
                                                     "names": None}
    assert info["features"]["action"]["shape"] == [ACT]
    assert {k: v["dtype"] for k, v in info["features"].items() if v["shape"] == [1]} == {
        "timestamp": "float32", "frame_index": "int64", "episode_index": "int64",
        "index": "int64", "task_index": "int64", "next.done": "bool", "next.success": "bool"}
    assert [json.loads(line) for line in (root / "meta/tasks.jsonl").read_text().splitlines()] \
        == [{"task_index": 0, "task": "feeding"}]
    entries = [json.loads(line) for line in (root / "meta/episodes.jsonl").read_text().splitlines()]
    assert entries[1] == {"episode_index": 1, "tasks": ["feeding"], "length": 8, "seed": 4,
                          "success": False, "failure": True, "unsafe": True}

    table = pq.read_table(root / "data/chunk-000/episode_000001.parquet")
    assert table.column_names == list(info["features"])
    assert table.schema.field("observation.state").type == pa.list_(pa.float32(), OBS)
    assert table.column("index").to_pylist() == list(range(5, 13))
    assert table.column("episode_index").to_pylist() == [1] * 8
    np.testing.assert_allclose(table.column("timestamp").to_numpy(), np.arange(8) / 10, atol=1e-6)
    assert table.column("next.done").to_pylist() == [False] * 7 + [True]
    assert table.column("next.success").to_pylist() == [False] * 8
    np.testing.assert_array_equal(
        np.stack(table.column("action").to_numpy(zero_copy_only=False)), store[1].action)

    stats = [json.loads(line) for line in (root / "meta/episodes_stats.jsonl").read_text()
             .splitlines()]
    state_stats = stats[0]["stats"]["observation.state"]
    np.testing.assert_allclose(state_stats["mean"], store[0].state.mean(axis=0), rtol=1e-6)
    assert state_stats["count"] == [5] and stats[0]["stats"]["frame_index"]["max"] == [4]


@pytest.mark.parametrize("step_success", [True, False], ids=["rollouts", "labels only"])
def test_round_trip_store_lerobot_store(tmp_path, step_success):
    store = write_rollouts(tmp_path / "rollouts.zarr", step_success)
    export_lerobot(store, tmp_path / "lerobot")
    back = import_lerobot(tmp_path / "lerobot", tmp_path / "back.zarr", task="feeding")
    assert len(back) == 3
    for original, read in zip(store, back):
        np.testing.assert_allclose(read.state, original.state, atol=1e-7, rtol=0)
        np.testing.assert_allclose(read.action, original.action, atol=1e-7, rtol=0)
        assert read.state.dtype == np.float32
    assert back.meta("seed").tolist() == list(SEEDS)
    assert back.meta("success").tolist() == [True, False, True]
    assert back.attrs["source"] == "lerobot" and back.attrs["task"] == "feeding"
    assert back.attrs["control_hz"] == 10
    assert back.attrs["lerobot"]["dataset"] == str((tmp_path / "lerobot").resolve())
    assert back.attrs["lerobot"]["mapping"] == {"state": ["observation.state"],
                                                "action": ["action"]}
    assert back.attrs["lerobot"]["seed"] == "the LeRobot episodes.jsonl seed"


def test_reads_a_hand_written_dataset_with_two_state_keys(tmp_path):
    episodes = hand_episodes()
    success = [np.array([False, True, False, False, False]), np.zeros(8, bool), np.zeros(3, bool)]
    write_by_hand(tmp_path / "ds", episodes, success=success,
                  state_keys=(("observation.state", 20), ("observation.gripper", 5)))
    mapping = LeRobotMapping(state_keys=("observation.state", "observation.gripper"))
    store = import_lerobot(tmp_path / "ds", tmp_path / "demos.zarr", mapping)
    for (state, action), read in zip(episodes, store):
        np.testing.assert_allclose(read.state, state.astype(np.float32), atol=1e-7, rtol=0)
        np.testing.assert_allclose(read.action, action.astype(np.float32), atol=1e-7, rtol=0)
    # no seed in episodes.jsonl: the episode_index; next.success anywhere in an episode counts
    assert store.meta("seed").tolist() == [0, 1, 2]
    assert store.meta("success").tolist() == [True, False, False]
    assert store.attrs["obs_dim"] == 25 and store.attrs["control_hz"] == 30
    assert store.attrs["lerobot"]["tasks"] == ["Feed"] and "task" not in store.attrs
    assert store.attrs["lerobot"]["codebase_version"] == "v2.0"


def test_without_next_success_every_episode_is_a_success(tmp_path):
    write_by_hand(tmp_path / "ds", hand_episodes())
    store = import_lerobot(tmp_path / "ds", tmp_path / "demos.zarr")
    assert store.meta("success").tolist() == [True] * 3
    assert "no next.success" in store.attrs["lerobot"]["success"]


def declare_24_state_values(root):
    info = json.loads((root / "meta/info.json").read_text())
    info["features"]["observation.state"]["shape"] = [24]
    (root / "meta/info.json").write_text(json.dumps(info))


def reorder_frames(root):
    path = root / "data/chunk-000/episode_000001.parquet"
    table = pq.read_table(path)
    pq.write_table(table.take([0, 2, 1, 3, 4, 5, 6, 7]), path)


BAD_INPUTS = {
    "missing key": (dict(), LeRobotMapping(state_keys=("observation.state", "observation.joints")),
                    None, "feature 'observation.joints' is not in meta/info.json"),
    "wrong width": (dict(), LeRobotMapping(), declare_24_state_values,
                    "row 0 has 25 values, meta/info.json declares 24"),
    "frame order": (dict(), LeRobotMapping(), reorder_frames,
                    "rows out of frame order: row 1 has frame_index 2"),
    "length": (dict(lengths=[5, 9, 3]), LeRobotMapping(), None,
               "has 8 rows, meta/episodes.jsonl gives episode 1 length 9"),
    "version": (dict(info_changes={"codebase_version": "v3.0"}), LeRobotMapping(), None,
                "codebase_version 'v3.0'"),
}


@pytest.mark.parametrize("case", BAD_INPUTS)
def test_bad_datasets_are_refused_and_leave_no_store(tmp_path, case):
    changes, mapping, damage, message = BAD_INPUTS[case]
    write_by_hand(tmp_path / "ds", hand_episodes(), **changes)
    if damage:
        damage(tmp_path / "ds")
    with pytest.raises(StoreError, match=message.replace("(", r"\(")):
        import_lerobot(tmp_path / "ds", tmp_path / "demos.zarr", mapping)
    assert not (tmp_path / "demos.zarr").exists()


def test_existing_targets_are_refused(tmp_path):
    store = write_rollouts(tmp_path / "rollouts.zarr")
    export_lerobot(store, tmp_path / "lerobot")
    with pytest.raises(StoreError, match="exists: export into a new folder"):
        export_lerobot(store, tmp_path / "lerobot")
    with pytest.raises(StoreError, match="exists: import into a new store"):
        import_lerobot(tmp_path / "lerobot", tmp_path / "rollouts.zarr")
    assert len(EpisodeStore(tmp_path / "rollouts.zarr")) == 3


def test_export_refuses_a_success_label_that_contradicts_the_steps(tmp_path):
    with EpisodeWriter(tmp_path / "bad.zarr", mode="w", attrs={"task": "feeding"}) as writer:
        writer.append(Episode(state=np.zeros((2, OBS), np.float32),
                              action=np.zeros((2, ACT), np.float32),
                              data={"success": np.array([False, False])},
                              meta={"seed": 0, "success": True}))
    with pytest.raises(StoreError, match="meta success True but per-step success nowhere"):
        export_lerobot(tmp_path / "bad.zarr", tmp_path / "lerobot")
    assert not (tmp_path / "lerobot").exists()


def test_cli_round_trip(tmp_path):
    write_rollouts(tmp_path / "rollouts.zarr")
    source = str(Path(policystop.__file__).resolve().parents[1])
    env = {**os.environ, "PYTHONPATH": source}

    def cli(*argv):
        return subprocess.run([sys.executable, "-m", "policystop.cli", *argv], env=env,
                              capture_output=True, text=True, timeout=120)

    exported = cli("export-lerobot", "--store", str(tmp_path / "rollouts.zarr"),
                   "--out", str(tmp_path / "lerobot"))
    assert exported.returncode == 0, exported.stderr
    assert "3 episodes, 16 frames" in exported.stdout
    imported = cli("import-lerobot", "--dataset", str(tmp_path / "lerobot"),
                   "--out", str(tmp_path / "back.zarr"), "--task", "feeding",
                   "--state-keys", "observation.state", "--action-keys", "action")
    assert imported.returncode == 0, imported.stderr
    back = EpisodeStore(tmp_path / "back.zarr")
    assert back.meta("seed").tolist() == list(SEEDS) and back.attrs["task"] == "feeding"
    refused = cli("import-lerobot", "--dataset", str(tmp_path / "lerobot"),
                  "--out", str(tmp_path / "other.zarr"), "--state-keys", "observation.gripper")
    assert refused.returncode == 1
    assert "feature 'observation.gripper' is not in meta/info.json" in refused.stderr
