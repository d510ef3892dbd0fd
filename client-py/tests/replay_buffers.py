"""Replay buffers as the original study's tooling writes them: diffusion_policy's `ReplayBuffer`
layout in plain zarr (format v2), `data/state` and `data/action` float32 and `meta/episode_ends`
int64, with no other per-episode metadata and no policystop commit record."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import zarr


def write_replay_buffer(path: Path, states: list[np.ndarray], actions: list[np.ndarray],
                        episode_ends: np.ndarray | None = None,
                        meta: dict[str, np.ndarray] | None = None) -> Path:
    """As `ReplayBuffer.create_empty_zarr` + `add_episode` leave it; `episode_ends` and `meta`
    override or add arrays (to write the malformed variants)."""
    root = zarr.open_group(str(path), mode="w")
    data, group = root.require_group("data"), root.require_group("meta")
    for name, rows in (("state", states), ("action", actions)):
        array = np.concatenate(rows).astype(np.float32)
        data.array(name, array, chunks=(min(len(array), 1000), array.shape[1]), compressor=None)
    ends = (np.cumsum([len(s) for s in states]) if episode_ends is None
            else np.asarray(episode_ends))
    group.array("episode_ends", ends.astype(np.int64), compressor=None)
    for name, values in (meta or {}).items():
        group.array(name, np.asarray(values))
    return path


def random_episodes(seed: int, lengths: list[int], obs_dim: int = 5, act_dim: int = 7
                    ) -> tuple[list[np.ndarray], list[np.ndarray]]:
    rng = np.random.default_rng(seed)
    return ([rng.normal(size=(n, obs_dim)) for n in lengths],
            [rng.uniform(-1, 1, (n, act_dim)) for n in lengths])
