"""Synthetic demonstrations and a tiny policy config shared by the policy tests."""

from __future__ import annotations

import numpy as np

from policystop.policy.config import PolicyConfig

OBS_DIM, ACTION_DIM = 6, 3


def reach_episodes(
    n_episodes: int, seed: int, obs_dim: int = OBS_DIM, action_dim: int = ACTION_DIM
) -> list[dict[str, np.ndarray]]:
    """Point-mass reaching demonstrations: obs = (position, goal - position, zero padding to
    `obs_dim`), action = clipped P-control. The action is a function of the observation, so a
    policy can learn it.
    """
    rng = np.random.default_rng(seed)
    episodes = []
    for _ in range(n_episodes):
        length = int(rng.integers(20, 40))
        position, goal = rng.uniform(-1, 1, action_dim), rng.uniform(-1, 1, action_dim)
        padding = np.zeros(obs_dim - 2 * action_dim)
        states, actions = [], []
        for _ in range(length):
            action = np.clip(3.0 * (goal - position), -1, 1)
            states.append(np.concatenate([position, goal - position, padding]))
            actions.append(action)
            position = position + 0.1 * action
        episodes.append({"state": np.asarray(states, np.float32), "action": np.asarray(actions, np.float32)})
    return episodes


def tiny_config() -> PolicyConfig:
    """A policy small enough to train a few hundred steps in seconds on one core."""
    return PolicyConfig(
        horizon=8,
        n_obs_steps=2,
        n_action_steps=4,
        down_dims=(16, 32),
        diffusion_step_embed_dim=16,
        n_groups=4,
        num_inference_steps=4,
        batch_size=64,
        learning_rate=3e-3,
        warmup_iters=10,
        num_iters=250,
        eval_every=50,
        checkpoint_every=100,
        val_fraction=0.1,
        seed=3,
        task="feeding",
    )
