"""Scripted demonstrators for the AssistiveGym fork's tasks (through `AssistiveGymAdapter`).

The study recorded Feeding by keyboard teleoperation; this is the scripted stand-in the paper
allows. It reads the fork's ground truth (the mouth target, the head pose, the food particles),
as our own demonstrators read our envs', and acts only through the 7 joint deltas.

Feeding: hold the spoon's starting orientation (level, as the fork places it), bring the food's
centre to a point in front of the mouth along the face's normal, then creep it into the mouth
until the fork counts 6 of its 8 particles eaten (within 3 cm of the mouth).
"""

from __future__ import annotations

import numpy as np
import pybullet as pb

from policystop.envs.assistive_gym import AssistiveGymAdapter
from policystop.experts.base import Waypoint, WaypointExpert

FACE_NORMAL_IN_HEAD = np.array([0.0, -1.0, 0.0])  # the fork's mouth offset is along the head's -y


def _rotation(quaternion) -> np.ndarray:
    return np.array(pb.getMatrixFromQuaternion(quaternion)).reshape(3, 3)


class AssistiveFeedingExpert(WaypointExpert):
    def __init__(self, env: AssistiveGymAdapter, seed: int):
        super().__init__(env, seed)
        self.standoff = float(self.rng.uniform(0.08, 0.12))  # m in front of the mouth
        self.phase = "approach"
        self.food_offset = np.zeros(3)
        self.orientation = np.array([0.0, 0.0, 0.0, 1.0])

    def reset(self) -> None:
        super().reset()
        fork = self.env.env
        position, orientation = self.env.tool_pose()
        inverse = pb.invertTransform(position, orientation)
        food = np.mean([particle.get_base_pos_orient()[0] for particle in fork.foods], axis=0)
        self.food_offset = np.asarray(pb.multiplyTransforms(*inverse, food, (0, 0, 0, 1))[0])
        self.orientation = orientation
        self.phase = "approach"

    def _tool_position_for_food_at(self, point: np.ndarray) -> np.ndarray:
        return point - _rotation(self.orientation) @ self.food_offset

    def plan(self) -> Waypoint:
        fork = self.env.env
        mouth = np.asarray(fork.target_pos, np.float64)
        _, head_orientation = fork.human.get_pos_orient(fork.human.head)
        front = _rotation(head_orientation) @ FACE_NORMAL_IN_HEAD
        if self.phase == "approach":
            waypoint = Waypoint(self._tool_position_for_food_at(mouth + self.standoff * front),
                                self.orientation, speed=0.008, tolerance=0.01)
            if self.reached(waypoint):
                self.phase = "insert"
            return waypoint
        return Waypoint(self._tool_position_for_food_at(mouth), self.orientation, speed=0.004,
                        tolerance=0.002)


ASSISTIVE_EXPERTS = {"feeding": AssistiveFeedingExpert}
