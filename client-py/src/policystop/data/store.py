"""Append-safe zarr (format v2) episode store in the diffusion-policy replay-buffer layout.

Layout (docs/dataset-format.md)::

    <name>.zarr/
      .zattrs                  store attributes (task, generator, ...) + the commit record
      data/state   [N, obs]    float32; state[t] is the observation before action[t]
      data/action  [N, act]    float32
      data/planned_action [N, H, act]  optional: the policy's plan from each step (H actions)
      data/monitor_sensors [N, S]      optional: the monitor's sensor readings with each state
      data/<key>   [N, ...]    optional extra per-step arrays (rollout info signals)
      meta/episode_ends [E]    int64, cumulative end index of each episode
      meta/length  [E]         int64, written by the writer
      meta/seed    [E]         int64, required
      meta/success [E]         bool, required
      meta/<key>   [E]         optional per-episode scalars (failure, unsafe, ...)

A plain diffusion-policy replay buffer, as the original study's tooling writes it (`data/state`,
`data/action`, `meta/episode_ends` and no per-episode labels: neither `meta/seed` nor
`meta/success`), is read too: `EpisodeStore.is_plain_replay_buffer` is then True and every episode
reads as a successful demonstration (`success` True, `seed` UNKNOWN_SEED), the fields listed in
`EpisodeStore.synthesized_meta`. A store with one of the two labels but not the other, or with
other per-episode labels but neither, is refused; so is one whose `episode_ends` do not increase
or do not match its arrays' lengths. Such a buffer holds demonstrations only: a test set must
carry its rollouts' own labels (`evaluate` refuses one), and `EpisodeWriter` does not append
labelled episodes to it.

Crash safety. zarr's DirectoryStore replaces every key (chunk or metadata file) atomically, but an
append touches several keys. The writer therefore appends in a fixed order -- per-step arrays, then
per-episode arrays, then `meta/episode_ends`, and last the root attribute
``policystop_committed_episodes`` -- which is the commit record. Whatever a killed writer left
beyond the committed count is ignored by `EpisodeStore` and trimmed by the next `EpisodeWriter`
opened on the store (or by `repair`). A new store is created in a temporary directory and renamed
into place, so an existing path always holds a readable store. A writer closed normally trims the
store to exactly the committed episodes, so plain diffusion-policy readers see the exact layout.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zarr

COMMIT_ATTR = "policystop_committed_episodes"
REQUIRED_META = ("seed", "success")
STEP_CHUNK_ROWS = 8192  # rows per chunk of a per-step array: a few hundred kB, fast appends
EPISODE_CHUNK = 4096
# The policy's planned chunk at each step, [T, H, act]: the action executed at the step, then the
# H - 1 actions it intended next (policy rollouts record it; demonstrations have none).
PLANNED_ACTION_KEY = "planned_action"
# The monitor's sensor readings taken with each state, [T, S] in the order of
# `envs.MONITOR_SENSORS` (policy rollouts of our own tasks record them; demonstrations have none).
MONITOR_SENSORS_KEY = "monitor_sensors"
DEFAULT_DTYPES = {"state": np.float32, "action": np.float32, "seed": np.int64, "success": np.bool_}
# The seed of an episode read from a plain replay buffer: its reset seed is not recorded.
UNKNOWN_SEED = -1
# Meta arrays a plain replay buffer may hold beside its episode ends (none of them a label).
REPLAY_BUFFER_META = ("episode_ends", "length")


class StoreError(ValueError):
    """A store or an episode that does not follow the layout."""


@dataclass
class Episode:
    """One episode: per-step arrays of a common length T and per-episode scalars.

    `state` [T, obs] and `action` [T, act] are required; `data` holds other per-step arrays
    ([T] or [T, ...], e.g. info signals of a rollout); `meta` holds scalars (at least `seed` and
    `success`; `length` is filled in by the writer).
    """

    state: np.ndarray
    action: np.ndarray
    data: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def length(self) -> int:
        return int(len(self.state))

    @classmethod
    def from_mapping(cls, mapping: Mapping[str, Any]) -> Episode:
        """Build from a dict: "state", "action", optional nested "data"/"meta" dicts; any other
        key goes to `meta` if it is a scalar and to `data` otherwise."""
        data = dict(mapping.get("data", {}))
        meta = dict(mapping.get("meta", {}))
        for key, value in mapping.items():
            if key in ("state", "action", "data", "meta"):
                continue
            (meta if np.ndim(value) == 0 else data)[key] = value
        return cls(state=np.asarray(mapping["state"]), action=np.asarray(mapping["action"]),
                   data=data, meta=meta)

    def step_arrays(self) -> dict[str, np.ndarray]:
        """All per-step arrays, `state` and `action` first."""
        return {"state": np.asarray(self.state), "action": np.asarray(self.action),
                **{k: np.asarray(v) for k, v in self.data.items()}}

    def validate(self) -> None:
        length = self.length
        if length == 0:
            raise StoreError("an episode needs at least one step")
        for key, array in self.step_arrays().items():
            if array.ndim == 0 or len(array) != length:
                raise StoreError(f"per-step array {key!r} has shape {array.shape}, expected "
                                 f"leading length {length}")
        if self.state.ndim != 2 or self.action.ndim != 2:
            raise StoreError("state and action must be 2-D [T, dim]")
        for key in REQUIRED_META:
            if key not in self.meta:
                raise StoreError(f"episode meta lacks required key {key!r}")
        for key, value in self.meta.items():
            if np.ndim(value) != 0:
                raise StoreError(f"meta {key!r} must be a scalar, got shape {np.shape(value)}")
        if "episode_ends" in self.meta or "length" in self.meta:
            raise StoreError("meta keys 'episode_ends' and 'length' are written by the writer")


def _committed_count(root: zarr.Group) -> int:
    if COMMIT_ATTR in root.attrs:
        return int(root.attrs[COMMIT_ATTR])
    # A store written by other code (e.g. diffusion-policy itself): episode_ends is the truth.
    return int(root["meta/episode_ends"].shape[0])


class EpisodeStore:
    """Read-only view of the committed episodes of a store.

    Checked on opening: `data/state`, `data/action` and `meta/episode_ends` exist, the episode ends
    increase strictly (every episode has a step), and every array covers the committed episodes
    (exactly, in a store without the commit record). See the module docstring for a plain
    replay buffer (`is_plain_replay_buffer`).
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        if not (self.path / ".zgroup").exists():
            raise StoreError(f"{self.path} is not a zarr store")
        self._root = zarr.open_group(str(self.path), mode="r")
        for group in ("data", "meta"):
            if group not in self._root:
                raise StoreError(f"{self.path} has no {group}/ group: not a replay-buffer store")
        if "episode_ends" not in self._root["meta"]:
            raise StoreError(f"{self.path} has no meta/episode_ends")
        n_episodes = _committed_count(self._root)
        ends = self._root["meta/episode_ends"]
        if ends.ndim != 1 or not np.issubdtype(ends.dtype, np.integer):
            raise StoreError(f"{self.path}: meta/episode_ends must be a 1-D integer array, got "
                             f"shape {ends.shape} {ends.dtype}")
        if n_episodes > ends.shape[0]:
            raise StoreError(f"{self.path} commits {n_episodes} episodes but meta/episode_ends "
                             f"has {ends.shape[0]}")
        self.episode_ends = np.asarray(ends[:n_episodes], np.int64)
        steps = np.diff(self.episode_ends, prepend=0)
        if n_episodes and steps.min() <= 0:
            bad = int(np.argmax(steps <= 0))
            raise StoreError(f"{self.path}: meta/episode_ends must increase strictly (every "
                             f"episode has a step), but episode {bad} ends at "
                             f"{int(self.episode_ends[bad])} after "
                             f"{int(self.episode_ends[bad - 1]) if bad else 0}")
        self.n_steps = int(self.episode_ends[-1]) if n_episodes else 0
        self.data_keys = sorted(self._root["data"].array_keys())
        stored_meta = sorted(self._root["meta"].array_keys())
        if n_episodes:
            for key in ("state", "action"):
                if key not in self.data_keys:
                    raise StoreError(f"{self.path} has no data/{key}")
        # beyond the commit record an interrupted writer may have left rows; without one (a store
        # written by other code) the arrays hold exactly the episodes
        exact = COMMIT_ATTR not in self._root.attrs
        for group, keys, rows in (("data", self.data_keys, self.n_steps),
                                  ("meta", stored_meta, n_episodes)):
            for key in keys:
                length = self._root[group][key].shape[0] if self._root[group][key].ndim else 0
                if length < rows or (exact and length != rows):
                    what = "the steps" if group == "data" else "the episodes"
                    raise StoreError(f"{self.path}: {group}/{key} has {length} rows, but "
                                     f"meta/episode_ends gives {rows} ({what} of {n_episodes} "
                                     "episodes)")
        missing = [k for k in REQUIRED_META if k not in stored_meta]
        if len(missing) == 1:
            (present,) = set(REQUIRED_META) - set(missing)
            raise StoreError(f"{self.path} has meta/{present} but no meta/{missing[0]}: a store "
                             "carries both, or neither (a plain diffusion-policy replay buffer, "
                             "read as successful demonstrations)")
        labels = sorted(set(stored_meta) - set(REPLAY_BUFFER_META))
        if missing and n_episodes and labels:
            raise StoreError(f"{self.path} has per-episode {labels} but neither meta/seed nor "
                             "meta/success: a plain replay buffer holds no labels, a labelled "
                             "store needs both")
        # Neither label (and episodes to read): the study's plain replay buffer.
        self.is_plain_replay_buffer = bool(missing) and n_episodes > 0
        self._synthesized: dict[str, np.ndarray] = {}
        if "length" not in stored_meta:
            self._synthesized["length"] = steps
        if self.is_plain_replay_buffer:
            self._synthesized["seed"] = np.full(n_episodes, UNKNOWN_SEED, np.int64)
            self._synthesized["success"] = np.ones(n_episodes, np.bool_)
        self.synthesized_meta = tuple(sorted(self._synthesized))
        self.meta_keys = sorted([*stored_meta, *self._synthesized])
        self._cache: dict[str, np.ndarray] = {}

    def describe(self) -> str:
        """One line for logs and reports: what the store is and how its episodes are read."""
        if self.is_plain_replay_buffer:
            return (f"{self.path}: a plain replay buffer (meta/episode_ends, no meta/seed or "
                    f"meta/success): its {len(self)} episodes are treated as successful "
                    f"demonstrations (seed {UNKNOWN_SEED}: not recorded)")
        return f"{self.path}: {len(self)} labelled episodes"

    @property
    def attrs(self) -> dict[str, Any]:
        return {k: v for k, v in self._root.attrs.asdict().items() if k != COMMIT_ATTR}

    def __len__(self) -> int:
        return len(self.episode_ends)

    def data(self, name: str) -> np.ndarray:
        """A whole per-step array [N, ...] over all committed episodes (cached in memory)."""
        key = "data/" + name
        if key not in self._cache:
            self._cache[key] = self._root[key][: self.n_steps]
        return self._cache[key]

    def meta(self, name: str) -> np.ndarray:
        """A per-episode array [E]."""
        if name in self._synthesized:
            return self._synthesized[name]
        key = "meta/" + name
        if key not in self._cache:
            self._cache[key] = self._root[key][: len(self)]
        return self._cache[key]

    def episode_slice(self, index: int) -> slice:
        start = int(self.episode_ends[index - 1]) if index > 0 else 0
        return slice(start, int(self.episode_ends[index]))

    def __getitem__(self, index: int) -> Episode:
        if not -len(self) <= index < len(self):
            raise IndexError(index)
        index %= len(self)
        steps = self.episode_slice(index)
        extra = {k: self.data(k)[steps] for k in self.data_keys if k not in ("state", "action")}
        meta = {k: self.meta(k)[index].item() for k in self.meta_keys
                if k not in ("episode_ends", "length")}
        return Episode(state=self.data("state")[steps], action=self.data("action")[steps],
                       data=extra, meta=meta)

    def __iter__(self) -> Iterator[Episode]:
        for index in range(len(self)):
            yield self[index]


def _trim(root: zarr.Group) -> int:
    """Cut every array back to the committed episodes; returns their number."""
    n_episodes = _committed_count(root)
    ends = root["meta/episode_ends"]
    n_steps = int(ends[n_episodes - 1]) if n_episodes else 0
    for name in root["data"].array_keys():
        array = root["data/" + name]
        if array.shape[0] != n_steps:
            array.resize((n_steps, *array.shape[1:]))
    for name in root["meta"].array_keys():
        array = root["meta/" + name]
        if array.shape[0] != n_episodes:
            array.resize((n_episodes,))
    root.attrs[COMMIT_ATTR] = n_episodes
    return n_episodes


def repair(path: str | os.PathLike) -> int:
    """Trim a store left by an interrupted writer to its committed episodes."""
    return _trim(zarr.open_group(str(path), mode="r+"))


class EpisodeWriter:
    """Appends episodes to a store, committing every `flush_every` episodes.

    mode "a": append to an existing store (repairing it first) or create one; "w": replace any
    existing store (the old one stays in place until the new, empty one is ready). The first
    episode written to an empty store fixes the schema (array names, dtypes, trailing shapes);
    later episodes must match it. `attrs` are merged into the root attributes.

    Not safe for several writer processes at once: collect with workers that return episodes to
    a single writing process.
    """

    def __init__(self, path: str | os.PathLike, mode: str = "a",
                 attrs: Mapping[str, Any] | None = None, flush_every: int = 16):
        if mode not in ("a", "w"):
            raise ValueError(f"mode must be 'a' or 'w', got {mode!r}")
        self.path = Path(path)
        self.flush_every = max(1, int(flush_every))
        if mode == "w" or not self.path.exists():
            self._create_empty()
        elif EpisodeStore(self.path).is_plain_replay_buffer:
            # checked before anything is written: the buffer stays as it is
            raise StoreError(f"{self.path} is a plain replay buffer (no meta/seed or "
                             "meta/success): labelled episodes cannot be appended to it")
        self._root = zarr.open_group(str(self.path), mode="r+")
        self._committed = _trim(self._root)
        if attrs:
            self._root.attrs.update(dict(attrs))
        self._buffer: list[Episode] = []
        self._closed = False

    def _create_empty(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=self.path.name + ".", suffix=".partial",
                                        dir=self.path.parent))
        root = zarr.open_group(str(staging), mode="w")
        root.create_group("data")
        meta = root.create_group("meta")
        meta.zeros("episode_ends", shape=(0,), chunks=(EPISODE_CHUNK,), dtype=np.int64)
        root.attrs[COMMIT_ATTR] = 0
        if self.path.exists():
            # Move the old store aside before the rename so the path is never half-written.
            old = Path(tempfile.mkdtemp(prefix=self.path.name + ".", suffix=".old",
                                        dir=self.path.parent))
            os.replace(self.path, old / "store")
            os.replace(staging, self.path)
            shutil.rmtree(old)
        else:
            os.replace(staging, self.path)

    @property
    def n_episodes(self) -> int:
        return self._committed + len(self._buffer)

    def update_attrs(self, attrs: Mapping[str, Any]) -> None:
        """Merge JSON-serialisable values into the store attributes (written immediately)."""
        self._root.attrs.update(dict(attrs))

    def append(self, episode: Episode | Mapping[str, Any]) -> None:
        if self._closed:
            raise StoreError("writer is closed")
        if not isinstance(episode, Episode):
            episode = Episode.from_mapping(episode)
        episode.validate()
        self._check_schema(episode)
        self._buffer.append(episode)
        if len(self._buffer) >= self.flush_every:
            self.flush()

    def _check_schema(self, episode: Episode) -> None:
        data, meta = self._root["data"], self._root["meta"]
        existing_steps = set(data.array_keys())
        existing_meta = set(meta.array_keys()) - {"episode_ends", "length"}
        reference = self._buffer[0] if self._buffer else None
        if existing_steps or reference is not None:
            names = existing_steps or set(reference.step_arrays())
            if set(episode.step_arrays()) != names:
                raise StoreError(f"per-step arrays {sorted(episode.step_arrays())} differ from "
                                 f"the store's {sorted(names)}")
            meta_names = existing_meta if existing_steps else set(reference.meta)
            if set(episode.meta) != meta_names:
                raise StoreError(f"meta keys {sorted(episode.meta)} differ from the store's "
                                 f"{sorted(meta_names)}")
        for key, array in episode.step_arrays().items():
            if key in existing_steps and data[key].shape[1:] != array.shape[1:]:
                raise StoreError(f"{key!r} rows have shape {array.shape[1:]}, the store's "
                                 f"{data[key].shape[1:]}")

    def _array(self, group: str, name: str, like: np.ndarray) -> zarr.Array:
        parent = self._root[group]
        if name in parent:
            return parent[name]
        dtype = DEFAULT_DTYPES.get(name, like.dtype)
        if group == "data":
            return parent.zeros(name, shape=(0, *like.shape[1:]),
                                chunks=(STEP_CHUNK_ROWS, *like.shape[1:]), dtype=dtype)
        return parent.zeros(name, shape=(0,), chunks=(EPISODE_CHUNK,), dtype=dtype)

    def flush(self) -> None:
        """Append the buffered episodes and commit them (see the module docstring for the order)."""
        if not self._buffer:
            return
        episodes, self._buffer = self._buffer, []
        for key in episodes[0].step_arrays():
            rows = np.concatenate([ep.step_arrays()[key] for ep in episodes])
            self._array("data", key, rows).append(rows)
        lengths = np.array([ep.length for ep in episodes], np.int64)
        self._array("meta", "length", lengths).append(lengths)
        for key in episodes[0].meta:
            values = np.array([ep.meta[key] for ep in episodes])
            self._array("meta", key, values).append(values)
        ends = self._root["meta/episode_ends"]
        last_end = int(ends[self._committed - 1]) if self._committed else 0
        ends.append(last_end + np.cumsum(lengths))
        self._committed += len(episodes)
        self._root.attrs[COMMIT_ATTR] = self._committed

    def close(self) -> None:
        if self._closed:
            return
        self.flush()
        _trim(self._root)
        self._closed = True

    def __enter__(self) -> EpisodeWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        # On an exception the buffered (uncommitted) episodes are still written: they are
        # complete episodes, only the one being produced when the error struck is lost.
        self.close()
