"""Task names, gymnasium ids and constructors."""

from __future__ import annotations

import importlib

import gymnasium as gym

from policystop.horizon import MAX_EPISODE_STEPS

# short name -> (gymnasium id, "module:Class"). An id's version goes up whenever the task's
# dynamics or its demonstrator change, so that data recorded on the old version is told apart
# (the benchmark's collect stage records it). ScratchItch-v1: stroke rhythm, compliant contact.
TASKS = {
    "feeding": ("policystop/Feeding-v0", "policystop.envs.feeding:FeedingEnv"),
    "bed_bathing": ("policystop/BedBathing-v0", "policystop.envs.bed_bathing:BedBathingEnv"),
    "scratch_itch": ("policystop/ScratchItch-v1", "policystop.envs.scratch_itch:ScratchItchEnv"),
    "arm_manipulation": ("policystop/ArmManipulation-v0",
                         "policystop.envs.arm_manipulation:ArmManipulationEnv"),
}


def _entry(task: str) -> tuple[str, str]:
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; known: {', '.join(TASKS)}")
    return TASKS[task]


def env_id_of(task: str) -> str:
    """The gymnasium id of a task."""
    return _entry(task)[0]


def env_class(task: str):
    module, name = _entry(task)[1].split(":")
    return getattr(importlib.import_module(module), name)


def make_env(task: str, **kwargs):
    """The bare env (no gymnasium wrappers), e.g. make_env("feeding", render_mode="rgb_array")."""
    return env_class(task)(**kwargs)


def register_all() -> None:
    """Register the four ids with gymnasium (idempotent)."""
    for env_id, entry_point in TASKS.values():
        if env_id not in gym.registry:
            # The env truncates at 200 steps itself; gymnasium's TimeLimit would duplicate it.
            gym.register(id=env_id, entry_point=entry_point, disable_env_checker=True)
