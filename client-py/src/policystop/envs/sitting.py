"""Shared scene of the two wheelchair tasks: a person sitting in a wheelchair, the robot mounted
on the wheelchair's right armrest, as in AssistiveGym's feeding and scratch itch."""

from __future__ import annotations

from policystop.envs import furniture
from policystop.envs.base import CaregivingEnv

ROBOT_BASE = (0.12, -0.40, furniture.WHEELCHAIR_SEAT_HEIGHT + 0.24)


class SittingEnv(CaregivingEnv):
    posture = "sitting"
    camera = {"eye": (0.9, -1.1, 1.5), "target": (0.05, -0.1, 0.95)}

    def _build_static_scene(self) -> None:
        furniture.floor(self.client)
        furniture.wheelchair(self.client)

    def robot_base_pose(self):
        return ROBOT_BASE, (0, 0, 0, 1)

    def human_pose(self, params):
        return (-0.03, 0.0, furniture.WHEELCHAIR_SEAT_HEIGHT + 0.05), (0, 0, 0, 1)
