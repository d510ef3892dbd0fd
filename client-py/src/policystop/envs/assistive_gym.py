"""Adapter from the real AssistiveGym (installed by the user; not on PyPI) to our interface.

    AssistiveGymAdapter(task, make=None, terminate_on_success=True, max_steps=200,
                        observation_indices=None)

It imports nothing until constructed without `make`, then `gym` and `assistive_gym`. It maps
AssistiveGym's old API -- `env.seed(s)`, `reset() -> obs`, `step(a) -> (obs, reward, done,
info)` -- to gymnasium's, flattens Feeding's tuple observation, duplicates Arm Manipulation's
7-D action into its 14-D one (the 7 joints listed twice), and fills every info key of
docs/dataset-format.md (0 where AssistiveGym has no such signal). `observation_indices` selects
observation columns (e.g. to drop Arm Manipulation's duplicated entries).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Sequence

import gymnasium as gym
import numpy as np

from policystop.envs.base import INFO_KEYS

ASSISTIVE_IDS = {
    "feeding": "FeedingJaco-v1",
    "bed_bathing": "BedBathingJaco-v1",
    "scratch_itch": "ScratchItchJaco-v1",
    "arm_manipulation": "ArmManipulationJaco-v1",
}
# AssistiveGym info key -> ours.
INFO_MAP = {"total_force_on_human": "force_on_human", "tool_force": "tool_force",
            "tool_force_on_human": "tool_force"}


def _default_make(env_id: str):
    old_gym = importlib.import_module("gym")
    importlib.import_module("assistive_gym")  # registers the ids with gym
    return old_gym.make("assistive_gym:" + env_id)


def flatten_observation(observation) -> np.ndarray:
    """AssistiveGym observations: an array, a tuple of arrays (Feeding), or a dict per agent."""
    if isinstance(observation, dict):
        observation = observation.get("robot", next(iter(observation.values())))
    if isinstance(observation, (tuple, list)):
        return np.concatenate([np.ravel(np.asarray(part, np.float32)) for part in observation])
    return np.ravel(np.asarray(observation, np.float32))


class AssistiveGymAdapter(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, task: str, make: Callable[[str], object] | None = None,
                 terminate_on_success: bool = True, max_steps: int = 200,
                 observation_indices: Sequence[int] | None = None):
        if task not in ASSISTIVE_IDS:
            raise ValueError(f"unknown task {task!r}")
        self.task = task
        self.env = (make or _default_make)(ASSISTIVE_IDS[task])
        self.terminate_on_success = terminate_on_success
        self.max_steps = max_steps
        self.observation_indices = (None if observation_indices is None
                                    else np.asarray(observation_indices, int))
        self.action_space = gym.spaces.Box(-1.0, 1.0, (7,), np.float32)
        self._inner_action_dim = int(np.prod(self.env.action_space.shape))
        self.steps = 0
        self._success = False
        self.observation_space = None  # known after the first reset

    def _observation(self, raw) -> np.ndarray:
        observation = flatten_observation(raw)
        if self.observation_indices is not None:
            observation = observation[self.observation_indices]
        if self.observation_space is None:
            self.observation_space = gym.spaces.Box(-np.inf, np.inf, observation.shape,
                                                    np.float32)
        return observation

    def _info(self, raw: dict) -> dict:
        info = {key: 0 for key in INFO_KEYS}
        for theirs, ours in INFO_MAP.items():
            if theirs in raw:
                info[ours] = float(raw[theirs])
        info["success"] = self._success
        info["progress"] = float(self._success)
        return info

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.env.seed(seed)
        raw = self.env.reset()
        if isinstance(raw, tuple) and len(raw) == 2 and isinstance(raw[1], dict):
            raw = raw[0]  # a newer gym's (obs, info)
        self.steps, self._success = 0, False
        return self._observation(raw), self._info({})

    def step(self, action):
        action = np.clip(np.asarray(action, np.float32), -1.0, 1.0)
        if self._inner_action_dim == 2 * action.size:
            action = np.concatenate([action, action])
        raw, reward, done, raw_info = self.env.step(action)
        self.steps += 1
        self._success = self._success or bool(raw_info.get("task_success", False))
        terminated = self._success and self.terminate_on_success
        truncated = not terminated and (self.steps >= self.max_steps or bool(done))
        return self._observation(raw), float(reward), terminated, truncated, self._info(raw_info)

    def close(self):
        self.env.close()
