import numpy as np
import pytest
import zarr

from replay_buffers import random_episodes, write_replay_buffer

from policystop.data import Episode, EpisodeStore, EpisodeWriter, StoreError, repair
from policystop.data.store import UNKNOWN_SEED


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


def test_a_plain_replay_buffer_reads_as_successful_demonstrations(tmp_path):
    path = tmp_path / "study.zarr"
    states, actions = random_episodes(0, [3, 4, 5])
    write_replay_buffer(path, states, actions)
    before = sorted(str(p.relative_to(path)) for p in path.rglob("*"))
    store = EpisodeStore(path)
    assert store.is_plain_replay_buffer
    assert len(store) == 3 and store.n_steps == 12
    assert store.synthesized_meta == ("length", "seed", "success")
    assert store.meta("success").dtype == np.bool_ and store.meta("success").tolist() == [True] * 3
    assert store.meta("seed").tolist() == [UNKNOWN_SEED] * 3 == [-1] * 3
    assert store.meta("length").tolist() == [3, 4, 5]
    episode = store[1]
    assert episode.meta == {"seed": -1, "success": True}
    np.testing.assert_allclose(episode.state, states[1].astype(np.float32))
    np.testing.assert_allclose(episode.action, actions[1].astype(np.float32))
    assert "its 3 episodes are treated as successful demonstrations" in store.describe()
    # labelled episodes are not appended to it, and the refusal writes nothing
    with pytest.raises(StoreError, match="plain replay buffer"):
        EpisodeWriter(path)
    assert sorted(str(p.relative_to(path)) for p in path.rglob("*")) == before
    assert "policystop_committed_episodes" not in zarr.open_group(str(path), mode="r").attrs


def test_a_labelled_store_is_no_replay_buffer(tmp_path):
    path = tmp_path / "labelled.zarr"
    with EpisodeWriter(path) as writer:
        writer.append(make_episode(0, 3))
    store = EpisodeStore(path)
    assert not store.is_plain_replay_buffer and store.synthesized_meta == ()
    assert store.meta("seed").tolist() == [0] and "labelled" in store.describe()
    # an empty store has no labels yet, and nothing to treat as a demonstration
    EpisodeWriter(tmp_path / "empty.zarr").close()
    empty = EpisodeStore(tmp_path / "empty.zarr")
    assert len(empty) == 0 and not empty.is_plain_replay_buffer


MALFORMED = {
    "seed without success": (dict(meta={"seed": np.arange(3)}),
                             "has meta/seed but no meta/success"),
    "success without seed": (dict(meta={"success": np.ones(3, bool)}),
                             "has meta/success but no meta/seed"),
    "labels but neither seed nor success": (dict(meta={"failure": np.zeros(3, bool)}),
                                            r"per-episode \['failure'\] but neither"),
    "an episode of no steps": (dict(episode_ends=[3, 3, 12]), "must increase strictly"),
    "decreasing ends": (dict(episode_ends=[7, 3, 12]), "must increase strictly"),
    "ends short of the data": (dict(episode_ends=[3, 7, 10]),
                               "data/action has 12 rows, but meta/episode_ends gives 10"),
    "ends beyond the data": (dict(episode_ends=[3, 7, 14]),
                             "data/action has 12 rows, but meta/episode_ends gives 14"),
    "a per-episode array of the wrong length": (
        dict(meta={"seed": np.arange(2), "success": np.ones(2, bool)}),
        "meta/seed has 2 rows, but meta/episode_ends gives 3"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_a_malformed_replay_buffer_is_refused(tmp_path, case):
    overrides, message = MALFORMED[case]
    states, actions = random_episodes(1, [3, 4, 5])
    path = write_replay_buffer(tmp_path / "bad.zarr", states, actions, **overrides)
    with pytest.raises(StoreError, match=message):
        EpisodeStore(path)


def test_a_replay_buffer_without_actions_is_refused(tmp_path):
    states, actions = random_episodes(2, [3, 4])
    path = write_replay_buffer(tmp_path / "bad.zarr", states, actions)
    root = zarr.open_group(str(path), mode="r+")
    del root["data/action"]
    with pytest.raises(StoreError, match="has no data/action"):
        EpisodeStore(path)
