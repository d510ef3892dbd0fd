"""Shared scene of the two bed tasks: a person lying on their back, the robot beside the bed on
their right side (on a pedestal), as in AssistiveGym's bed bathing and arm manipulation."""

from __future__ import annotations

import numpy as np

from policystop.envs import furniture
from policystop.envs import human as hm
from policystop.envs.base import CaregivingEnv

PELVIS_X = -0.1
ROBOT_BASE = (0.05, 0.78, 0.72)


class LyingEnv(CaregivingEnv):
    posture = "lying"
    camera = {"eye": (1.2, 1.6, 1.7), "target": (0.0, 0.25, 0.6)}

    def _build_static_scene(self) -> None:
        furniture.floor(self.client)
        furniture.bed(self.client)
        furniture.pedestal(self.client, ROBOT_BASE[:2], ROBOT_BASE[2])

    def robot_base_pose(self):
        return ROBOT_BASE, (0, 0, 0, 1)

    def human_pose(self, params: hm.HumanParams):
        back_to_centre = hm.Dimensions().torso_radius * params.scale
        return (PELVIS_X, 0.0, furniture.BED_HEIGHT + back_to_centre), hm.LYING

    def limb_axis_points(self) -> np.ndarray:
        """Shoulder, elbow and wrist joint centres (world), shape [3, 3]."""
        human, client = self.human, self.client
        return np.array([human.shoulder(client), human.elbow(client), human.wrist(client)])
