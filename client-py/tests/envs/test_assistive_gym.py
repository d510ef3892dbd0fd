"""The AssistiveGym adapter against a small fake of AssistiveGym's old gym API."""

import sys

import numpy as np
import pytest

from policystop.envs import INFO_KEYS
from policystop.envs.assistive_gym import AssistiveGymAdapter


class FakeBox:
    def __init__(self, n):
        self.shape = (n,)


class FakeAssistiveEnv:
    """Old API: seed(), reset() -> obs, step() -> (obs, reward, done, info)."""

    def __init__(self, env_id):
        self.env_id = env_id
        self.action_space = FakeBox(14 if env_id.startswith("ArmManipulation") else 7)
        self.seeded = None
        self.actions = []
        self.t = 0

    def seed(self, seed):
        self.seeded = seed
        self.rng = np.random.default_rng(seed)

    def _obs(self):
        values = self.rng.normal(size=4)
        if self.env_id.startswith("Feeding"):
            return (values[:2], values[2:])  # Feeding's tuple observation
        return values

    def reset(self):
        self.t = 0
        return self._obs()

    def step(self, action):
        self.actions.append(np.asarray(action))
        self.t += 1
        info = {"task_success": int(self.t >= 3), "total_force_on_human": 1.5,
                "tool_force": 0.5}
        return self._obs(), 1.0, self.t >= 5, info


def test_feeding_tuple_observation_seed_and_info():
    adapter = AssistiveGymAdapter("feeding", make=FakeAssistiveEnv)
    observation, info = adapter.reset(seed=4)
    assert adapter.env.seeded == 4 and observation.shape == (4,)
    assert set(info) == set(INFO_KEYS)
    for step in range(3):
        observation, reward, terminated, truncated, info = adapter.step(np.zeros(7))
    assert terminated and not truncated and info["success"]
    assert info["force_on_human"] == 1.5 and info["tool_force"] == 0.5
    # Same seed, same observations.
    again, _ = adapter.reset(seed=4)
    first, _ = AssistiveGymAdapter("feeding", make=FakeAssistiveEnv).reset(seed=4)
    np.testing.assert_array_equal(again, first)


def test_arm_manipulation_action_duplication_and_truncation():
    adapter = AssistiveGymAdapter("arm_manipulation", make=FakeAssistiveEnv,
                                  terminate_on_success=False, max_steps=4,
                                  observation_indices=[0, 2])
    observation, _ = adapter.reset(seed=0)
    assert observation.shape == (2,)
    action = np.arange(7) / 10
    for _ in range(4):
        _, _, terminated, truncated, info = adapter.step(action)
    assert not terminated and truncated and info["success"]
    np.testing.assert_allclose(adapter.env.actions[0], np.concatenate([action, action]))


def test_imports_nothing_until_used():
    import policystop.envs.assistive_gym  # noqa: F401

    assert "assistive_gym" not in sys.modules
    with pytest.raises(ModuleNotFoundError):
        AssistiveGymAdapter("feeding")  # the real one is not installed here
