"""Feeding demonstrator: approach the front of the mouth, then creep the level spoon in."""

from __future__ import annotations

import math

from policystop.envs.feeding import FeedingEnv
from policystop.envs.geometry import frame_from_axes
from policystop.experts.base import Waypoint, WaypointExpert

MAX_FACE_FORCE = 3.0  # N: stop pushing in when the lips push back this hard


class FeedingExpert(WaypointExpert):
    def __init__(self, env: FeedingEnv, seed: int):
        super().__init__(env, seed)
        self.approach_offset = math.radians(self.rng.uniform(-8, 8))  # approach side
        self.standoff = float(self.rng.uniform(0.08, 0.12))
        self.height_offset = float(self.rng.uniform(-0.04, 0.0))
        self.phase = "approach"

    def plan(self) -> Waypoint:
        env: FeedingEnv = self.env
        mouth = env.human.mouth(env.client)
        approach = env.approach_direction(self.approach_offset)
        orientation = frame_from_axes(-approach, (0, 0, 1))
        if self.phase == "approach":
            waypoint = Waypoint(mouth + self.standoff * approach + [0, 0, self.height_offset],
                                orientation, speed=0.008, tolerance=0.01)
            if self.reached(waypoint):
                self.phase = "insert"
            return waypoint
        contacts_force = env.last_contacts.head if env.last_contacts else 0.0
        depth = -0.004 if contacts_force < MAX_FACE_FORCE else 0.01
        return Waypoint(mouth + depth * approach, orientation, speed=0.003, tolerance=0.002)
