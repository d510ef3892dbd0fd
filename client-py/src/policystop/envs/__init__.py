"""Caregiving simulation: four pybullet tasks with the AssistiveGym interface.

    TASKS                                     short name -> (gymnasium id, entry point)
    make_env(task, render_mode=None, terminate_on_success=True, max_steps=200) -> CaregivingEnv
    gymnasium.make("policystop/Feeding-v0")   also BedBathing-v0, ScratchItch-v1,
                                              ArmManipulation-v0 (registered on import)
    CaregivingEnv: reset(seed=...) -> (obs, info); step(a) -> (obs, reward, terminated,
        truncated, info); render() -> uint8 [H, W, 3] with render_mode="rgb_array";
        attributes task, obs_dim, human, robot, client; helpers tool_pose(), joint_positions()
    INFO_KEYS                                 the info keys of docs/dataset-format.md
    MONITOR_SENSORS                           names of info[MONITOR_SENSORS_INFO], the readings a
                                              monitor takes with each observation (reset's info
                                              and every step's)
    "assistive:feeding" (and bed_bathing, scratch_itch, arm_manipulation)   the study's own tasks:
                                              the AssistiveGym fork through AssistiveGymAdapter
                                              (installed by the user; docs/assistive-gym.md)
"""

from policystop.envs.base import INFO_KEYS, MONITOR_SENSORS, MONITOR_SENSORS_INFO, CaregivingEnv
from policystop.envs.registry import (ASSISTIVE_TASKS, MAX_EPISODE_STEPS, TASKS, known_tasks,
                                      make_env, register_all)

register_all()

__all__ = ["ASSISTIVE_TASKS", "INFO_KEYS", "MAX_EPISODE_STEPS", "MONITOR_SENSORS",
           "MONITOR_SENSORS_INFO", "TASKS", "CaregivingEnv",
           "known_tasks", "make_env", "register_all"]
