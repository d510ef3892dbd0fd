"""Scripted demonstrators (Cartesian waypoint state machines with IK), one per task.

    make_expert(env, seed) -> WaypointExpert       for any of the four policystop envs
    expert.reset(); action = expert.act(obs)      call reset() after env.reset()
    run_episode(env, seed) -> EpisodeResult       one seeded demonstration
"""

from policystop.experts.base import Waypoint, WaypointExpert
from policystop.experts.runner import EpisodeResult, make_expert, run_episode

__all__ = ["EpisodeResult", "Waypoint", "WaypointExpert", "make_expert", "run_episode"]
