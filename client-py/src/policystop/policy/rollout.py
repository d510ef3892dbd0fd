"""Roll a trained policy out in its simulated task and record labelled test episodes.

Every episode is fully determined by its seed and the checkpoint: the env is reset with the
seed and the policy's sampling generator is seeded with the same number. Episodes end at the
first success or after MAX_EPISODE_STEPS steps. Worker processes each hold one env and one
policy; results come back in seed order, so the store does not depend on the worker count.
"""

from __future__ import annotations

import hashlib
import multiprocessing
from collections.abc import Collection
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from policystop.data import MONITOR_SENSORS_KEY, PLANNED_ACTION_KEY, Episode, EpisodeWriter
from policystop.envs import INFO_KEYS, MONITOR_SENSORS_INFO
from policystop.envs.registry import env_id_of
from policystop.horizon import MAX_EPISODE_STEPS
from policystop.progress import progress_bar

from .diffusion import DiffusionPolicy, load_checkpoint
from .labels import SAFETY_LIMITS, failure_label, unsafe_label
from .runner import PolicyController


def make_env(task: str) -> gym.Env:
    return gym.make(env_id_of(task))


def _step_array(values: list) -> np.ndarray:
    array = np.asarray(values)
    return array.astype(np.float32) if array.dtype.kind == "f" else array


def run_episode(env: gym.Env, controller: PolicyController, seed: int) -> Episode:
    """One recorded episode: obs and action per step (the action as the policy gave it; the env
    clips it to [-1, 1]), every documented `info` signal under `data` (the info of the step that
    executed the action), the policy's plan from each step under `data/planned_action`
    [T, plan_steps, act_dim], the monitor's sensor readings taken with each observation under
    `data/monitor_sensors` [T, S] where the env reports them, seed and labels under `meta`."""
    return run_rendered_episode(env, controller, seed, frames_at=())[0]


def run_rendered_episode(env: gym.Env, controller: PolicyController, seed: int,
                         frames_at: Collection[int]) -> tuple[Episode, dict[int, np.ndarray]]:
    """`run_episode`, and the frames rendered before the action of each step in `frames_at`
    (the env made with render_mode="rgb_array"), as the guard renders its own."""
    obs, info = env.reset(seed=seed)
    controller.reset(seed)
    states, actions, plans, sensors = [], [], [], []
    frames: dict[int, np.ndarray] = {}
    infos: dict[str, list] = {key: [] for key in INFO_KEYS}
    for t in range(MAX_EPISODE_STEPS):
        if t in frames_at:
            frames[t] = env.render()
        action = controller.act(obs)
        states.append(np.asarray(obs, dtype=np.float32))
        actions.append(action)
        plans.append(controller.planned_actions())
        sensors.append(info.get(MONITOR_SENSORS_INFO))
        obs, _, terminated, truncated, info = env.step(action)
        for key in INFO_KEYS:
            infos[key].append(info[key])
        # End at the first success even where the env's own termination is switched off.
        if terminated or truncated or info["success"]:
            break
    signals = {key: _step_array(values) for key, values in infos.items()}
    return Episode(
        state=np.stack(states),
        action=np.stack(actions).astype(np.float32),
        data={**signals, PLANNED_ACTION_KEY: np.stack(plans).astype(np.float32),
              **sensor_data(sensors)},
        meta={
            "seed": seed,
            "success": bool(signals["success"].any()),
            "failure": failure_label(signals["success"]),
            "unsafe": unsafe_label(signals),
        },
    ), frames


def sensor_data(readings: list) -> dict[str, np.ndarray]:
    """`data/monitor_sensors` [T, S] of an episode whose env reported its monitor sensors with
    every observation (our own tasks), nothing for one whose env has none (the fork's)."""
    if any(r is None for r in readings):
        return {}
    return {MONITOR_SENSORS_KEY: np.stack(readings).astype(np.float32)}


# Per-process env and controller, built once by the pool initializer (multiprocessing's idiom).
_worker: dict = {}


def _start_worker(policy_path: str, task: str, device: str) -> None:
    torch.set_num_threads(1)  # one core per worker; the workers are the parallelism
    _worker["env"] = make_env(task)
    _worker["controller"] = PolicyController(DiffusionPolicy.from_checkpoint(policy_path, device))


def _run_seed(seed: int) -> Episode:
    return run_episode(_worker["env"], _worker["controller"], seed)


def file_sha256(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def rollout(
    policy_path: str | Path,
    out_path: str | Path,
    *,
    episodes: int,
    seed_start: int,
    workers: int = 2,
    task: str | None = None,
    device: str = "cpu",
    progress: bool = True,
) -> list[Episode]:
    """Run seeds seed_start … seed_start + episodes - 1 and write them to a new store at `out_path`.

    Episodes are committed to the store as they arrive, so an interrupted run keeps its
    finished episodes.
    """
    checkpoint = load_checkpoint(policy_path, device)
    task = task or checkpoint["config"]["task"]
    env_id = env_id_of(task)
    seeds = list(range(seed_start, seed_start + episodes))
    initargs = (str(policy_path), task, device)
    attrs = {
        "task": task,
        "env_id": env_id,
        "generator": {
            "kind": "diffusion_policy",
            "checkpoint": str(policy_path),
            "checkpoint_sha256": file_sha256(policy_path),
            "iteration": checkpoint["iteration"],
            "sampling_seed": "the episode's reset seed",
        },
        "seeds": {"start": seed_start, "count": episodes},
        "max_episode_steps": MAX_EPISODE_STEPS,
        "safety_limits": SAFETY_LIMITS,
        "info_alignment": "data/<info key>[t] is the info of the step that executed data/action[t]",
    }
    return record_seeds(seeds, _start_worker, initargs, _run_seed, out_path, attrs, workers,
                        desc=f"rollout {task}", progress=progress)


def record_seeds(seeds: list[int], start_worker, initargs: tuple, run_seed, out_path: str | Path,
                 attrs: dict, workers: int, desc: str, progress: bool = True) -> list[Episode]:
    """Runs `run_seed` for every seed in worker processes set up by `start_worker(*initargs)` and
    commits each episode to a new store as it arrives, in seed order."""
    bar = dict(total=len(seeds), desc=desc, disable=not progress, dynamic_ncols=True)
    recorded = []
    with EpisodeWriter(out_path, mode="w", attrs=attrs) as writer:
        if workers <= 1:
            start_worker(*initargs)
            for seed in progress_bar(seeds, **bar):
                recorded.append(run_seed(seed))
                writer.append(recorded[-1])
        else:
            # spawn: a fresh interpreter per worker, no forked pybullet or torch thread state.
            with multiprocessing.get_context("spawn").Pool(workers, start_worker, initargs) as pool:
                for episode in progress_bar(pool.imap(run_seed, seeds), **bar):
                    recorded.append(episode)
                    writer.append(episode)
    return recorded
