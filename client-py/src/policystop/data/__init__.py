"""Episode datasets in the diffusion-policy replay-buffer zarr layout (docs/dataset-format.md).

Public API::

    Episode(state, action, data={}, meta={})       one episode of numpy arrays
    Episode.from_mapping(mapping) -> Episode       {"state", "action", "data"?, "meta"?, other keys}
    EpisodeWriter(path, mode="a", attrs=None, flush_every=16)
        .append(episode: Episode | Mapping) -> None
        .flush() -> None                           commit buffered episodes to disk
        .close() -> None                           flush, then trim the store to its committed part
        .n_episodes -> int                         committed + buffered
        .update_attrs(mapping) -> None             merge into the root .zattrs
        context manager: `with EpisodeWriter(...) as w: w.append(ep)`
    EpisodeStore(path)                             read-only view of committed episodes
        len(store), store[i] -> Episode, iter(store)
        .episode_ends, .n_steps, .attrs, .data_keys, .meta_keys
        .is_plain_replay_buffer -> bool            no meta/seed, meta/success: the study's layout,
                                                   read as successful demonstrations (seed -1)
        .synthesized_meta -> tuple[str, ...]       meta the reader filled in (length, seed, success)
        .describe() -> str                         one line for logs: what the store is
        .data(name) -> np.ndarray [N, ...]         e.g. store.data("state")
        .meta(name) -> np.ndarray [E]              e.g. store.meta("seed")
        .episode_slice(i) -> slice
    repair(path) -> int                            trim an interrupted store, returns its episode count

LeRobot v2.x datasets in and out (`policystop.data.lerobot`, needs pyarrow)::

    import_lerobot(dataset, out, mapping=LeRobotMapping(), task=None) -> EpisodeStore
    export_lerobot(store, out, task=None) -> dict  the info.json written
"""

from policystop.data.store import (MONITOR_SENSORS_KEY, PLANNED_ACTION_KEY, Episode, EpisodeStore,
                                   EpisodeWriter, StoreError, repair)

__all__ = ["MONITOR_SENSORS_KEY", "PLANNED_ACTION_KEY", "Episode", "EpisodeStore", "EpisodeWriter",
           "StoreError", "repair"]
