"""Receding-horizon execution of a diffusion policy: one action per env step."""

from __future__ import annotations

from collections import deque

import numpy as np
import torch

from .diffusion import DiffusionPolicy


class PolicyController:
    """Keeps the observation history and replans every `n_action_steps` steps.

    At the start of an episode the history is padded by repeating the first observation, as the
    training windows pad the start of an episode. Sampling noise comes from a generator seeded
    at `reset`, so an episode is deterministic given its seed.
    """

    def __init__(self, policy: DiffusionPolicy, seed: int = 0) -> None:
        self.policy = policy.eval()
        self.n_obs_steps = policy.config.n_obs_steps
        self.generator = torch.Generator()
        self.reset(seed)

    def reset(self, seed: int) -> None:
        self.generator.manual_seed(seed)
        self.obs_history: deque[np.ndarray] = deque(maxlen=self.n_obs_steps)
        self.planned_actions: deque[np.ndarray] = deque()
        self.plans_made = 0

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The action for the step that starts from observation `obs` (float32 [action_dim])."""
        obs = np.asarray(obs, dtype=np.float32)
        if not self.obs_history:
            self.obs_history.extend([obs] * self.n_obs_steps)
        else:
            self.obs_history.append(obs)
        if not self.planned_actions:
            history = torch.from_numpy(np.stack(self.obs_history))[None]
            plan = self.policy.predict_action(history, self.generator)[0].numpy()
            self.planned_actions.extend(plan)
            self.plans_made += 1
        return self.planned_actions.popleft()
