"""Bed bathing demonstrator: descend onto the upper arm near the shoulder, then wipe along the
top of the arm to the wrist while regulating the contact force."""

from __future__ import annotations

import numpy as np

from policystop.envs.bed_bathing import CLOTH_RADIUS, BedBathingEnv
from policystop.envs.geometry import frame_from_axes, horizontal
from policystop.experts.base import Waypoint, WaypointExpert
from policystop.experts.contact import PressRegulator

UP = np.array([0.0, 0.0, 1.0])
END = 0.95  # fraction of the shoulder-to-wrist length where a stroke turns


class BedBathingExpert(WaypointExpert):
    def __init__(self, env: BedBathingEnv, seed: int):
        super().__init__(env, seed)
        # The cloth touches the arm a little off its top, between two rows of target points,
        # so that one stroke wipes both rows; the return stroke takes the other side.
        self.contact_angle = float(self.rng.choice([-1, 1]) * self.rng.uniform(0.3, 0.42))
        self.start = float(self.rng.uniform(0.03, 0.10))  # fraction of the arm's length
        self.wipe_speed = float(self.rng.uniform(0.006, 0.008))  # m per step
        self.regulator = PressRegulator(target_force=float(self.rng.uniform(2.0, 4.0)))
        self.phase = "above"
        self.along = self.start

    def _arm_line(self, fraction: float) -> tuple[np.ndarray, np.ndarray, float]:
        """Point on the arm's axis (shoulder -> elbow -> wrist) at a fraction of its length,
        the local direction and the limb radius there."""
        env: BedBathingEnv = self.env
        shoulder, elbow, wrist = env.limb_axis_points()
        upper, lower = np.linalg.norm(elbow - shoulder), np.linalg.norm(wrist - elbow)
        distance = fraction * (upper + lower)
        dims = env.human.dims
        if distance <= upper:
            direction = (elbow - shoulder) / upper
            return shoulder + direction * distance, direction, dims.arm_radius
        direction = (wrist - elbow) / lower
        return elbow + direction * (distance - upper), direction, dims.forearm_radius

    def _surface_target(self, fraction: float, depth: float) -> tuple[np.ndarray, np.ndarray]:
        point, direction, radius = self._arm_line(fraction)
        side = np.cross(UP, horizontal(direction))
        normal = np.cos(self.contact_angle) * UP + np.sin(self.contact_angle) * side
        target = point + normal * (radius + CLOTH_RADIUS - depth)
        return target, frame_from_axes((0, 0, -1), horizontal(direction))

    def plan(self) -> Waypoint:
        env: BedBathingEnv = self.env
        force = env.last_contacts.tool if env.last_contacts else 0.0
        if self.phase == "above":
            target, orientation = self._surface_target(self.along, -0.07)
            waypoint = Waypoint(target, orientation, speed=0.01, tolerance=0.01)
            if self.reached(waypoint):
                self.phase = "descend"
            return waypoint
        if self.phase == "descend":
            target, orientation = self._surface_target(self.along, 0.01)
            waypoint = Waypoint(target, orientation, speed=0.006, tolerance=0.003)
            if force > 0.5 or self.reached(waypoint):
                self.phase = "wipe"
            return waypoint
        if self.phase in ("wipe", "wipe_back"):
            # Down the arm to the wrist, then (if not clean enough yet) back up, beside the
            # first stroke.
            depth = self.regulator.update(force)
            step = self.wipe_speed / self._arm_length()
            if self.phase == "wipe":
                self.along = min(self.along + step, END)
                if self.along >= END:
                    self.phase, self.contact_angle = "wipe_back", -self.contact_angle
            else:
                self.along = max(self.along - step, self.start)
            target, orientation = self._surface_target(self.along, depth)
            return Waypoint(target, orientation, speed=0.02, tolerance=0.002)
        target, orientation = self._surface_target(self.along, -0.08)
        return Waypoint(target, orientation, speed=0.01)

    def _arm_length(self) -> float:
        shoulder, elbow, wrist = self.env.limb_axis_points()
        return float(np.linalg.norm(elbow - shoulder) + np.linalg.norm(wrist - elbow))
