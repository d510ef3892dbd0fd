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
# The study's own tasks, the AssistiveGym fork's Jaco envs through the adapter (installed by the
# user; docs/assistive-gym.md): "assistive:<task>" -> gymnasium id. Their sizes (demonstrations,
# policy iterations) follow the same-named task of ours.
ASSISTIVE_PREFIX = "assistive:"
ASSISTIVE_ENTRY = "policystop.envs.assistive_gym:AssistiveGymAdapter"
ASSISTIVE_TASKS = {
    ASSISTIVE_PREFIX + "feeding": "policystop/AssistiveGym-FeedingJaco-v1",
    ASSISTIVE_PREFIX + "bed_bathing": "policystop/AssistiveGym-BedBathingJaco-v1",
    ASSISTIVE_PREFIX + "scratch_itch": "policystop/AssistiveGym-ScratchItchJaco-v1",
    ASSISTIVE_PREFIX + "arm_manipulation": "policystop/AssistiveGym-ArmManipulationJaco-v1",
}


def known_tasks() -> list[str]:
    """Every task name a command takes: ours, then the fork's."""
    return [*TASKS, *ASSISTIVE_TASKS]


def base_task(task: str) -> str:
    """The task a name is an instance of: "assistive:feeding" -> "feeding"."""
    return task.removeprefix(ASSISTIVE_PREFIX)


def is_assistive(task: str) -> bool:
    return task in ASSISTIVE_TASKS


def describe_source(task: str) -> str:
    """Where a task's episodes come from, for the reports."""
    if not is_assistive(task):
        return f"policystop's own pybullet task ({env_id_of(task)})"
    import os

    from policystop.envs.assistive_compat import COMPAT_ENV, FORK_PATH_ENV

    physics = ("PyPI pybullet in the compatibility mode (emulated physics, not Zackory "
               "Erickson's bullet3)" if os.environ.get(COMPAT_ENV) == "1" else "the installed pybullet")
    fork = os.environ.get(FORK_PATH_ENV) or "the installed assistive_gym"
    return (f"the AssistiveGym fork's {base_task(task)} task with the Jaco ({env_id_of(task)}, "
            f"fork at {fork}) through policystop's adapter, on {physics}")


def _entry(task: str) -> tuple[str, str, dict]:
    """(gymnasium id, entry point, constructor arguments)."""
    if task in TASKS:
        return (*TASKS[task], {})
    if task in ASSISTIVE_TASKS:
        return ASSISTIVE_TASKS[task], ASSISTIVE_ENTRY, {"task": base_task(task)}
    raise ValueError(f"unknown task {task!r}; known: {', '.join(known_tasks())}")


def env_id_of(task: str) -> str:
    """The gymnasium id of a task."""
    return _entry(task)[0]


def make_env(task: str, **kwargs):
    """The bare env (no gymnasium wrappers), e.g. make_env("feeding", render_mode="rgb_array")."""
    _, entry_point, arguments = _entry(task)
    module, name = entry_point.split(":")
    return getattr(importlib.import_module(module), name)(**arguments, **kwargs)


def register_all() -> None:
    """Register every task's id with gymnasium (idempotent; the fork is loaded only on make)."""
    for task in known_tasks():
        env_id, entry_point, arguments = _entry(task)
        if env_id not in gym.registry:
            # The env truncates at 200 steps itself; gymnasium's TimeLimit would duplicate it.
            gym.register(id=env_id, entry_point=entry_point, kwargs=arguments,
                         disable_env_checker=True)
