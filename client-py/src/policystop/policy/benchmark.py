"""Costs of the policy (one call, one 200-step rollout) and outcomes of a recorded test set."""

from __future__ import annotations

import time
from collections import Counter
from pathlib import Path

import numpy as np
import torch

from policystop.data import EpisodeStore
from policystop.horizon import MAX_EPISODE_STEPS

from .diffusion import DiffusionPolicy
from .labels import exceeded_limits, failure_kind
from .rollout import make_env, run_episode
from .runner import PolicyController


def time_policy_call(policy: DiffusionPolicy, calls: int = 50, seed: int = 0) -> dict[str, float]:
    """Milliseconds of one `predict_action` on a single observation history (after warm-up).

    Besides wall time, the process CPU time per call: on a shared machine it is the better
    estimate of the cost on a dedicated core (with one torch thread).
    """
    generator = torch.Generator().manual_seed(seed)
    obs_history = torch.zeros(1, policy.config.n_obs_steps, policy.config.obs_dim)
    for _ in range(3):
        policy.predict_action(obs_history, generator)
    durations = []
    cpu_started = time.process_time()
    for _ in range(calls):
        started = time.perf_counter()
        policy.predict_action(obs_history, generator)
        durations.append(1000.0 * (time.perf_counter() - started))
    return {
        "median_ms": float(np.median(durations)),
        "p90_ms": float(np.percentile(durations, 90)),
        "cpu_ms": 1000.0 * (time.process_time() - cpu_started) / calls,
    }


def time_controller_rollout(policy: DiffusionPolicy, seed: int = 0) -> float:
    """Seconds the policy alone spends over MAX_EPISODE_STEPS controller steps (no simulation)."""
    controller = PolicyController(policy, seed)
    obs = np.zeros(policy.config.obs_dim, dtype=np.float32)
    started = time.perf_counter()
    for _ in range(MAX_EPISODE_STEPS):
        controller.act(obs)
    return time.perf_counter() - started


def time_env_rollout(policy: DiffusionPolicy, task: str, seed: int = 0) -> dict[str, float]:
    """Wall time of one simulated episode with the policy, and its per-step cost scaled to 200 steps."""
    env = make_env(task)
    started = time.perf_counter()
    episode = run_episode(env, PolicyController(policy, seed), seed)
    seconds = time.perf_counter() - started
    env.close()
    return {
        "episode_s": seconds,
        "episode_length": episode.length,
        "per_200_steps_s": seconds / episode.length * MAX_EPISODE_STEPS,
    }


def summarize_test_set(path: str | Path) -> dict:
    """Success rate, label counts and kinds of failure of a rollout store."""
    episodes = list(EpisodeStore(path))
    kinds = Counter(failure_kind(episode.data) for episode in episodes)
    failed = [episode for episode in episodes if episode.meta["failure"]]
    limits_hit = Counter(name for episode in episodes for name in exceeded_limits(episode.data))
    return {
        "episodes": len(episodes),
        "success_rate": float(np.mean([episode.meta["success"] for episode in episodes])),
        "failures": len(failed),
        "unsafe": sum(bool(episode.meta["unsafe"]) for episode in episodes),
        "unsafe_among_failures": sum(bool(episode.meta["unsafe"]) for episode in failed),
        "mean_length": float(np.mean([episode.length for episode in episodes])),
        "outcome_kinds": dict(kinds.most_common()),
        "safety_limits_exceeded": dict(limits_hit.most_common()),
    }
