"""Scratch itch: scratch an itch on the right forearm of a person in a wheelchair.

The itch is a point on the forearm's surface (upper, outer side), drawn per episode. A scratch
(as AssistiveGym) is a step at which the tool tip is within 2.5 cm of the itch, touches the arm
with less than 10 N, and has moved more than 1 cm since the previous scratch. Success: 25
scratches.

Observation (30): tool pos 3, tool quat 4, tool - itch 3, itch pos 3, joint angles 7, right
shoulder 3, elbow 3, wrist 3, tool force 1 (robot base frame).
"""

from __future__ import annotations

import math

import numpy as np
import pybullet as pb

from policystop.envs import human as hm
from policystop.envs.base import Contacts
from policystop.envs.geometry import frame_from_axes, rotation_matrix
from policystop.envs.robot import ToolSpec
from policystop.envs.sitting import SittingEnv

SCRATCH_RADIUS = 0.025
SCRATCH_MIN_MOVE = 0.01
SCRATCH_MAX_FORCE = 10.0
SCRATCHES_NEEDED = 25
TIP_RADIUS = 0.012

# Contact stiffness 500 N/m (forearm soft tissue behind a compliant tip): a scratch's force window
# (touching, under 10 N) is then about 2 cm of depth. At 1500 N/m it was about 7 mm; a policy
# trained on those demonstrations (tool height near the itch spread over 2.4 cm against the
# demonstrator's 1 cm) mostly hovered or pressed past 10 N and scratched in 5 of 200 rollouts.
SCRATCHER = ToolSpec(
    name="scratcher", tip=0.13, color="0.85 0.8 0.6 1", stiffness=500.0, damping=25.0,
    shapes=(('<capsule radius="0.007" length="0.1"/>', (-0.065, 0, 0), (0, math.pi / 2, 0)),
            (f'<sphere radius="{TIP_RADIUS}"/>', (0, 0, 0), (0, 0, 0))))


class ScratchItchEnv(SittingEnv):
    task = "scratch_itch"
    obs_dim = 30
    tool = SCRATCHER
    rest_arm_pose = np.array([0.25, 0.12, 0.0, 1.45, 0.0])
    arm_pose_noise = np.array([0.1, 0.05, 0.1, 0.15, 0.2])

    def _build_static_scene(self) -> None:
        super()._build_static_scene()
        visual = pb.createVisualShape(pb.GEOM_SPHERE, radius=0.01, rgbaColor=(0.9, 0.1, 0.1, 1),
                                      physicsClientId=self.client)
        self._itch_marker = pb.createMultiBody(0, -1, visual, (0, 0, -1),
                                               physicsClientId=self.client)

    def home_tool_pose(self):
        return np.array([0.2, -0.2, 1.0]), frame_from_axes((0, 0, -1), (1, 0, 0))

    def compute_home_joints(self) -> np.ndarray:
        position, orientation = self.home_tool_pose()
        return self.home_from_tool_pose(position, orientation,
                                        seed_q=[0.82, 1.58, 1.19, 1.31, -0.02, 4.49, -1.95])

    def sample_human(self, rng):
        return hm.sample_human(rng, self.rest_arm_pose, self.arm_pose_noise)

    def _reset_task(self, rng) -> None:
        d = self.human.dims
        along = rng.uniform(0.25, 0.8) * d.forearm
        angle = rng.uniform(-0.7, 0.2)  # around the forearm from its top; - is the outer side
        self.itch_local = np.array([d.forearm_radius * math.cos(angle),
                                    d.forearm_radius * math.sin(angle), -along])
        self.itch_normal_local = np.array([math.cos(angle), math.sin(angle), 0.0])
        self.scratches = 0
        self.last_scratch_position: np.ndarray | None = None

    def itch(self) -> tuple[np.ndarray, np.ndarray]:
        """World position of the itch and the skin's outward normal there."""
        position, orientation = self.human.link_pose(self.client, hm.R_FOREARM)
        rotation = rotation_matrix(orientation)
        return position + rotation @ self.itch_local, rotation @ self.itch_normal_local

    def forearm_axis(self) -> np.ndarray:
        """Unit vector from the elbow towards the wrist."""
        axis = self.human.wrist(self.client) - self.human.elbow(self.client)
        return axis / np.linalg.norm(axis)

    def _update_task(self, contacts: Contacts) -> None:
        touching = bool(contacts.tool_points_on_target) and contacts.tool < SCRATCH_MAX_FORCE
        tool, _ = self.tool_pose()
        itch, _ = self.itch()
        if not touching or np.linalg.norm(tool - itch) > SCRATCH_RADIUS:
            return
        if (self.last_scratch_position is None
                or np.linalg.norm(tool - self.last_scratch_position) > SCRATCH_MIN_MOVE):
            self.scratches += 1
            self.last_scratch_position = tool

    def progress(self) -> float:
        return min(self.scratches / SCRATCHES_NEEDED, 1.0)

    def is_success(self) -> bool:
        return self.scratches >= SCRATCHES_NEEDED

    def _observation(self, contacts: Contacts) -> np.ndarray:
        tool, tool_orientation = self.tool_pose()
        itch, _ = self.itch()
        human, client = self.human, self.client
        return np.concatenate([
            self.to_base(tool), self.orientation_to_base(tool_orientation),
            self._base_rotation.T @ (tool - itch), self.to_base(itch), self.joint_positions(),
            self.to_base(human.shoulder(client)), self.to_base(human.elbow(client)),
            self.to_base(human.wrist(client)), [contacts.tool],
        ]).astype(np.float32)

    def _before_render(self) -> None:
        pb.resetBasePositionAndOrientation(self._itch_marker, self.itch()[0], (0, 0, 0, 1),
                                           physicsClientId=self.client)
