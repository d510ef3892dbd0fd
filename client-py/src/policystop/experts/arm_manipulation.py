"""Arm manipulation demonstrator: lower the paddle beside the outer side of the forearm, then
sweep it in an arc about the shoulder, pushing the arm in against the body."""

from __future__ import annotations

import numpy as np

from policystop.envs.arm_manipulation import PADDLE_HALF_THICKNESS, ArmManipulationEnv
from policystop.envs.geometry import frame_from_axes, horizontal
from policystop.experts.base import Waypoint, WaypointExpert

UP = np.array([0.0, 0.0, 1.0])
GOAL_ANGLE = 0.0  # rad of abduction the sweep aims for (the torso stops the arm there)


class ArmManipulationExpert(WaypointExpert):
    def __init__(self, env: ArmManipulationEnv, seed: int):
        super().__init__(env, seed)
        self.contact_fraction = float(self.rng.uniform(0.72, 0.82))  # along shoulder -> wrist
        self.sweep_rate = float(self.rng.uniform(0.010, 0.014))  # rad per step
        self.phase = "above"
        self.angle: float | None = None

    def _arm_angle(self) -> float:
        """Current abduction in the bed plane (rad, + away from the body)."""
        shoulder, _, wrist = self.env.limb_axis_points()
        along = horizontal(wrist - shoulder)
        return float(np.arctan2(along[1], -along[0]))

    def _paddle_pose(self, angle: float, standoff: float, height: float):
        env: ArmManipulationEnv = self.env
        shoulder, elbow, wrist = env.limb_axis_points()
        length = np.linalg.norm(elbow - shoulder) + np.linalg.norm(wrist - elbow)
        along = np.array([-np.cos(angle), np.sin(angle), 0.0])  # towards the feet, + outwards
        outward = np.array([np.sin(angle), np.cos(angle), 0.0])
        radius = env.human.dims.forearm_radius
        centre = shoulder + along * length * self.contact_fraction
        centre[2] = wrist[2]
        position = centre + outward * (radius + PADDLE_HALF_THICKNESS + standoff) + UP * height
        return position, frame_from_axes((0, 0, -1), -outward)

    def plan(self) -> Waypoint:
        if self.angle is None:
            self.angle = self._arm_angle()
        if self.phase == "above":
            waypoint = Waypoint(*self._paddle_pose(self.angle, 0.03, 0.10), speed=0.012,
                                tolerance=0.01)
            if self.reached(waypoint):
                self.phase = "descend"
            return waypoint
        if self.phase == "descend":
            waypoint = Waypoint(*self._paddle_pose(self.angle, 0.02, 0.008), speed=0.008,
                                tolerance=0.004)
            if self.reached(waypoint):
                self.phase = "push"
            return waypoint
        # Sweep the commanded angle towards the body, never far ahead of the arm itself.
        self.angle = max(GOAL_ANGLE, min(self.angle - self.sweep_rate, self._arm_angle() + 0.05))
        return Waypoint(*self._paddle_pose(self.angle, -0.004, 0.008), speed=0.02,
                        tolerance=0.002, slow_radius=0.0)
