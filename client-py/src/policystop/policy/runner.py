"""Receding-horizon execution of a diffusion policy: one action per env step."""

from __future__ import annotations

from collections import deque

import numpy as np
import torch

from .config import PolicyConfig
from .diffusion import DiffusionPolicy


def plan_steps_of(config: PolicyConfig) -> int:
    """How many planned actions, from the current step on, every step of an episode has: the
    predicted sequence runs `horizon - n_obs_steps + 1` actions from the step that sampled it, and
    the last executed step of a chunk is `n_action_steps - 1` into it."""
    return config.horizon - config.n_obs_steps + 1 - (config.n_action_steps - 1)


class PolicyController:
    """Keeps the observation history and replans every `n_action_steps` steps.

    At the start of an episode the history is padded by repeating the first observation, as the
    training windows pad the start of an episode. Sampling noise comes from a generator seeded
    at `reset`, so an episode is deterministic given its seed.

    After `act`, `planned_actions()` is what the policy intends from this step on: the action
    just returned, then the rest of the sampled sequence (the executed part and the tail the
    receding horizon discards), `plan_steps` actions in all. A detector that scores the plan sees
    the motion the policy is about to make before it is made.
    """

    def __init__(self, policy: DiffusionPolicy, seed: int = 0) -> None:
        self.policy = policy.eval()
        self.n_obs_steps = policy.config.n_obs_steps
        self.n_action_steps = policy.config.n_action_steps
        self.plan_steps = plan_steps_of(policy.config)
        self.generator = torch.Generator()
        self.reset(seed)

    def reset(self, seed: int) -> None:
        self.generator.manual_seed(seed)
        self.obs_history: deque[np.ndarray] = deque(maxlen=self.n_obs_steps)
        self.sequence: np.ndarray | None = None  # the sampled sequence from the current chunk's start
        self.position = 0  # the current step's row of `sequence`
        self.plans_made = 0

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The action for the step that starts from observation `obs` (float32 [action_dim])."""
        obs = np.asarray(obs, dtype=np.float32)
        if not self.obs_history:
            self.obs_history.extend([obs] * self.n_obs_steps)
        else:
            self.obs_history.append(obs)
        if self.sequence is None or self.position + 1 >= self.n_action_steps:
            history = torch.from_numpy(np.stack(self.obs_history))[None]
            sampled = self.policy.sample_action_sequence(history, self.generator)[0].numpy()
            # the sequence starts at the oldest observed step; the current step is n_obs_steps - 1
            self.sequence = sampled[self.n_obs_steps - 1:]
            self.position = 0
            self.plans_made += 1
        else:
            self.position += 1
        return self.sequence[self.position].copy()

    def planned_actions(self) -> np.ndarray:
        """[plan_steps, action_dim]: the plan from the step `act` last answered, its action first."""
        if self.sequence is None:
            raise RuntimeError("planned_actions() before the first act()")
        return self.sequence[self.position:self.position + self.plan_steps].copy()
