"""Parallel collection of demonstrations into a replay-buffer zarr store.

    collect(task, episodes, out, seed_start=0, workers=2, max_seeds=None, progress=True,
            expert="scripted", expert_model=None, noise_std=0.0) -> CollectReport

Seeds seed_start, seed_start + 1, ... are run by `workers` processes (each builds its env once);
results come back in seed order, so the store's content does not depend on the worker count.
Only successful episodes are kept, each with its seed.

The demonstrator is the task's scripted one (`expert="scripted"`) or a PPO expert trained by
`policystop train-expert` (`expert="ppo"`, `expert_model` its directory; its mean action, plus
Gaussian noise of `noise_std` seeded by the episode seed where that is not 0). The store's `source`
attribute names it: "scripted" or "ppo:<model sha>" (docs/dataset-format.md); a store is only
topped up by the demonstrator that began it. The single writing process commits every
few episodes (policystop.data), so an interrupted run leaves a valid store; running the same
command again resumes after the last stored seed.

A plain diffusion-policy replay buffer already at `out` (the study's demonstrations: no meta/seed
or meta/success, `EpisodeStore.is_plain_replay_buffer`) is used as it is when it holds at least
`episodes` episodes, and left untouched; with fewer it is refused, since episodes without seeds
cannot be topped up from a seed onwards.
"""

from __future__ import annotations

import multiprocessing as mp
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from policystop.data import Episode, EpisodeStore, EpisodeWriter
from policystop.data.store import UNKNOWN_SEED
from policystop.envs.registry import env_id_of, known_tasks, make_env
from policystop.horizon import MAX_EPISODE_STEPS
from policystop.progress import progress_bar

GENERATOR = "scripted-demonstrator"
PPO_GENERATOR = "ppo-expert"
EXPERTS = ("scripted", "ppo")

_worker_env = None  # one env per worker process, built by _init_worker
_worker_expert = None  # a PPO expert (None: the scripted demonstrator)


@dataclass
class CollectReport:
    task: str
    kept: int            # successful episodes in the store after this run
    attempted: int       # seeds run in this run
    seconds: float
    next_seed: int


def _init_worker(task: str, expert_model: str | None = None, noise_std: float = 0.0) -> None:
    global _worker_env, _worker_expert
    _worker_env = make_env(task)
    if expert_model is not None:
        from policystop.experts.ppo import PPOExpert

        _worker_expert = PPOExpert.load(expert_model, noise_std=noise_std)


def _run_seed(seed: int) -> tuple[int, bool, np.ndarray | None, np.ndarray | None]:
    from policystop.experts import run_episode

    if _worker_expert is not None:
        result = _worker_expert.episode(_worker_env, seed)
    else:
        result = run_episode(_worker_env, seed)
    if not result.success:
        return seed, False, None, None
    return seed, True, result.states, result.actions


def _resume_point(out: Path, task: str, seed_start: int,
                  source: str = "scripted") -> tuple[int, int]:
    """(episodes already stored, first seed to run)."""
    if not out.exists():
        return 0, seed_start
    store = EpisodeStore(out)
    if store.attrs.get("task") not in (None, task):
        raise ValueError(f"{out} holds task {store.attrs.get('task')!r}, not {task!r}")
    # stores written before the attribute existed are the scripted demonstrator's
    stored_source = store.attrs.get("source", "scripted")
    if len(store) and stored_source != source:
        raise ValueError(f"{out} holds demonstrations of {stored_source!r}, not {source!r}: "
                         "collect into another store")
    if len(store) == 0:
        return 0, seed_start
    return len(store), max(seed_start, int(store.meta("seed").max()) + 1)


def check_widths(store: EpisodeStore, task: str) -> None:
    """Raises ValueError unless the store's states and actions have `task`'s widths."""
    env = make_env(task)
    obs_dim = env.obs_dim
    env.close()
    first = store[0]
    if first.state.shape[1] != obs_dim or first.action.shape[1] != 7:
        raise ValueError(f"{store.path}: states of {first.state.shape[1]} and actions of "
                         f"{first.action.shape[1]} values, but {task} has {obs_dim} and 7")


def _use_replay_buffer(store: EpisodeStore, task: str, episodes: int) -> CollectReport:
    """The study's demonstrations in place of collected ones (see the module docstring)."""
    if len(store) < episodes:
        raise ValueError(f"{store.describe()}; {episodes} are asked for, and a replay buffer "
                         "without seeds cannot be topped up: collect into another store")
    check_widths(store, task)
    print(f"collect {task}: {store.describe()}; nothing collected", file=sys.stderr, flush=True)
    return CollectReport(task=task, kept=len(store), attempted=0, seconds=0.0,
                         next_seed=UNKNOWN_SEED)


def collect(task: str, episodes: int, out: str | Path, seed_start: int = 0, workers: int = 2,
            max_seeds: int | None = None, progress: bool = True, expert: str = "scripted",
            expert_model: str | Path | None = None, noise_std: float = 0.0) -> CollectReport:
    if task not in known_tasks():
        raise ValueError(f"unknown task {task!r}; known: {', '.join(known_tasks())}")
    if expert not in EXPERTS:
        raise ValueError(f"unknown expert {expert!r}; known: {', '.join(EXPERTS)}")
    if (expert == "ppo") != (expert_model is not None):
        raise ValueError("a PPO expert needs its model directory (expert_model), and only it")
    out = Path(out)
    if out.exists() and (existing := EpisodeStore(out)).is_plain_replay_buffer:
        return _use_replay_buffer(existing, task, episodes)
    source, extra = "scripted", {}
    if expert == "ppo":
        from policystop.experts.ppo import expert_source, resolve_model_dir, trained_task

        expert_model = str(Path(expert_model).resolve())
        if trained_task(expert_model) not in (None, task):
            raise ValueError(f"{expert_model} was trained on {trained_task(expert_model)}, "
                             f"not {task}")
        source = expert_source(expert_model, noise_std)
        extra = {"expert_model": str(resolve_model_dir(expert_model)),
                 "expert_noise_std": float(noise_std)}
    kept, seed = _resume_point(out, task, seed_start, source)
    max_seeds = max_seeds if max_seeds is not None else 3 * episodes
    env = make_env(task)
    attrs = {"task": task, "env_id": env_id_of(task),
             "generator": GENERATOR if expert == "scripted" else PPO_GENERATOR,
             "source": source, **extra,
             "obs_dim": env.obs_dim, "act_dim": 7, "control_hz": 10,
             "max_steps": MAX_EPISODE_STEPS, "seed_start": seed_start}
    env.close()
    started, attempted, kept_before = time.perf_counter(), 0, kept
    context = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context()
    with EpisodeWriter(out, attrs=attrs, flush_every=16) as writer, \
            context.Pool(workers, initializer=_init_worker,
                         initargs=(task, expert_model, noise_std)) as pool, \
            progress_bar(total=episodes, initial=min(kept, episodes), disable=not progress,
                 desc=f"collect {task}", unit="demo") as bar:
        while kept < episodes and attempted < max_seeds:
            # Small batches keep the workers busy without running far past the target.
            batch = min(4 * workers, max_seeds - attempted)
            seeds = range(seed, seed + batch)
            for episode_seed, success, states, actions in pool.imap(_run_seed, seeds):
                attempted += 1
                seed = episode_seed + 1
                if success and kept < episodes:
                    writer.append(Episode(state=states, action=actions,
                                          meta={"seed": episode_seed, "success": True}))
                    kept += 1
                    bar.update(1)
                bar.set_postfix(success_rate=f"{(kept - kept_before) / attempted:.2f}", refresh=False)
        writer.update_attrs({"next_seed": seed})
    return CollectReport(task=task, kept=kept, attempted=attempted,
                         seconds=time.perf_counter() - started, next_seed=seed)
