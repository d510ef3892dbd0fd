"""Running a demonstrator for one seeded episode."""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field

import numpy as np

from policystop.envs.assistive_gym import AssistiveGymAdapter
from policystop.envs.base import INFO_KEYS, CaregivingEnv
from policystop.experts.base import WaypointExpert


@dataclass
class EpisodeResult:
    seed: int
    states: np.ndarray       # [T, obs], states[t] observed before actions[t]
    actions: np.ndarray      # [T, 7]
    infos: dict[str, np.ndarray] = field(default_factory=dict)  # [T] per key, after action t
    success: bool = False

    @property
    def length(self) -> int:
        return len(self.actions)


EXPERTS = {
    "feeding": "policystop.experts.feeding:FeedingExpert",
    "bed_bathing": "policystop.experts.bed_bathing:BedBathingExpert",
    "scratch_itch": "policystop.experts.scratch_itch:ScratchItchExpert",
    "arm_manipulation": "policystop.experts.arm_manipulation:ArmManipulationExpert",
}


def make_expert(env: CaregivingEnv, seed: int) -> WaypointExpert:
    """The task's demonstrator (modules are imported on demand: each loads only its own env)."""
    env = env.unwrapped
    if isinstance(env, AssistiveGymAdapter):
        from policystop.experts.assistive import ASSISTIVE_EXPERTS

        if env.task not in ASSISTIVE_EXPERTS:
            raise ValueError(f"no scripted demonstrator for the fork's {env.task!r} yet; "
                             f"there is one for {', '.join(ASSISTIVE_EXPERTS)}")
        return ASSISTIVE_EXPERTS[env.task](env, seed)
    module, name = EXPERTS[env.task].split(":")
    return getattr(importlib.import_module(module), name)(env, seed)


def expert_seed(episode_seed: int) -> int:
    """The demonstrator's own noise stream, derived from (and fixed by) the episode seed."""
    return int(np.random.SeedSequence([episode_seed, 7919]).generate_state(1)[0])


def run_episode(env: CaregivingEnv, seed: int) -> EpisodeResult:
    """One seeded episode of the task's scripted demonstrator."""
    observation, _ = env.reset(seed=seed)
    expert = make_expert(env, expert_seed(seed))
    expert.reset()
    return record_episode(env, seed, observation, expert.act)


def record_episode(env, seed: int, observation: np.ndarray, act) -> EpisodeResult:
    """Steps `act(observation) -> action` from the reset `observation` to the episode's end."""
    states, actions, infos = [], [], {key: [] for key in INFO_KEYS}
    success = False
    while True:
        action = act(observation)
        states.append(observation)
        actions.append(action)
        observation, _, terminated, truncated, info = env.step(action)
        for key in INFO_KEYS:
            infos[key].append(info[key])
        success = success or info["success"]
        if terminated or truncated:
            break
    return EpisodeResult(seed=seed, states=np.asarray(states, np.float32),
                         actions=np.asarray(actions, np.float32),
                         infos={k: np.asarray(v) for k, v in infos.items()}, success=success)
