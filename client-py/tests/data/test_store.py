import numpy as np
import pytest
import zarr

from policystop.data import Episode, EpisodeStore, EpisodeWriter, StoreError, repair


def make_episode(seed, length, with_info=False):
    rng = np.random.default_rng(seed)
    episode = {"state": rng.normal(size=(length, 5)), "action": rng.uniform(-1, 1, (length, 7)),
               "seed": seed, "success": seed % 2 == 0}
    if with_info:
        episode["tool_force"] = rng.uniform(0, 5, length)
        episode["failure"] = seed % 2 == 1
    return episode


def test_round_trip_with_extra_arrays_and_meta(tmp_path):
    path = tmp_path / "store.zarr"
    episodes = [make_episode(s, 3 + s, with_info=True) for s in range(5)]
    with EpisodeWriter(path, attrs={"task": "feeding"}, flush_every=2) as writer:
        for episode in episodes:
            writer.append(episode)
    store = EpisodeStore(path)
    assert len(store) == 5
    assert store.episode_ends.tolist() == np.cumsum([3, 4, 5, 6, 7]).tolist()
    assert store.attrs["task"] == "feeding"
    assert store.data("state").dtype == np.float32
    assert store.meta("length").tolist() == [3, 4, 5, 6, 7]
    for original, stored in zip(episodes, store):
        np.testing.assert_allclose(stored.state, original["state"].astype(np.float32))
        np.testing.assert_allclose(stored.data["tool_force"], original["tool_force"])
        assert stored.meta == {"seed": original["seed"], "success": original["success"],
                               "failure": original["failure"]}
    # The raw layout is the diffusion-policy one, exactly (no uncommitted tail).
    root = zarr.open_group(str(path), mode="r")
    assert root["data/state"].shape == (25, 5)
    assert root["meta/episode_ends"][-1] == 25


def test_interrupted_writer_leaves_a_readable_store_that_resumes(tmp_path):
    path = tmp_path / "store.zarr"
    writer = EpisodeWriter(path, flush_every=2)
    for seed in range(5):
        writer.append(make_episode(seed, 4))
    # Simulate a crash mid-flush: data rows written beyond the commit record.
    root = zarr.open_group(str(path), mode="r+")
    root["data/state"].append(np.ones((9, 5), np.float32))
    del writer  # never closed: episode 4 was buffered only
    store = EpisodeStore(path)
    assert len(store) == 4 and store.n_steps == 16
    assert store.data("state").shape == (16, 5)
    resumed = EpisodeWriter(path)
    resumed.append(make_episode(9, 2))
    resumed.close()
    store = EpisodeStore(path)
    assert store.meta("seed").tolist() == [0, 1, 2, 3, 9]
    assert zarr.open_group(str(path))["data/state"].shape == (18, 5)
    assert repair(path) == 5


def test_schema_is_enforced(tmp_path):
    writer = EpisodeWriter(tmp_path / "s.zarr")
    writer.append(make_episode(0, 3))
    with pytest.raises(StoreError):
        writer.append(make_episode(1, 3, with_info=True))  # extra arrays not in the schema
    with pytest.raises(StoreError):
        writer.append({"state": np.zeros((3, 5)), "action": np.zeros((2, 7)), "seed": 1,
                       "success": True})  # lengths differ
    with pytest.raises(StoreError):
        writer.append({"state": np.zeros((3, 5)), "action": np.zeros((3, 7))})  # no seed
    writer.close()
    with pytest.raises(StoreError):
        reopened = EpisodeWriter(tmp_path / "s.zarr")
        reopened.append(Episode(np.zeros((3, 6)), np.zeros((3, 7)), meta={"seed": 2,
                                                                          "success": True}))


def test_mode_w_replaces_an_existing_store(tmp_path):
    path = tmp_path / "s.zarr"
    with EpisodeWriter(path) as writer:
        writer.append(make_episode(0, 3))
    with EpisodeWriter(path, mode="w") as writer:
        writer.append(make_episode(5, 2))
    store = EpisodeStore(path)
    assert store.meta("seed").tolist() == [5]
    assert not [p for p in tmp_path.iterdir() if p.name != "s.zarr"]  # no staging left
