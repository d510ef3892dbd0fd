"""Arm manipulation: bring the limp right arm of a person lying in bed in against their body.

The person cannot move the arm: it lies on the sheet abducted 30-50 deg, stiff at the elbow and
wrist, and limp at the shoulder, whose swing in the bed plane only resists with a friction-like
torque (lower for a weak person). The robot holds a flat scooping paddle. Goal points: "stomach" on
the right flank of the belly and "waist" on the right hip. AssistiveGym's success rule,
-(|elbow - stomach| + |wrist - waist|) >= -0.7, is met at reset for most arm poses; ours requires
|elbow - stomach| + |wrist - waist| <= 0.36 m, which needs the arm within about 7 deg of the
body. (Lifting the arm onto the torso, as in AssistiveGym's two-robot version, is not modelled.)

Observation (30, AssistiveGym's 45 without its duplicates): tool pos 3, tool quat 4, joint
angles 7, right shoulder 3, elbow 3, wrist 3, stomach 3, waist 3, tool force 1 (robot base frame).
"""

from __future__ import annotations

import numpy as np
import pybullet as pb

from policystop.envs import human as hm
from policystop.envs.base import Contacts
from policystop.envs.geometry import frame_from_axes
from policystop.envs.lying import LyingEnv
from policystop.envs.robot import ToolSpec

SUCCESS_DISTANCE = 0.36
PADDLE_HALF_THICKNESS = 0.006
PADDLE = ToolSpec(
    name="paddle", tip=0.11, color="0.6 0.75 0.5 1", stiffness=3000.0, damping=80.0,
    shapes=(('<capsule radius="0.01" length="0.06"/>', (-0.075, 0, 0), (0, 1.5708, 0)),
            (f'<box size="0.05 0.10 {2 * PADDLE_HALF_THICKNESS}"/>', (0, 0, 0), (0, 0, 0))))
# Goal points in the human frame (x front, y left, z up; scaled with the body).
STOMACH = np.array([0.0, -0.10, 0.25])
WAIST = np.array([0.0, -0.11, 0.02])
# Friction-like resistance of the limp shoulder at full strength, N m.
ABDUCTION_RESISTANCE = 3.0


class ArmManipulationEnv(LyingEnv):
    task = "arm_manipulation"
    obs_dim = 30
    tool = PADDLE
    rest_arm_pose = np.array([0.0, 0.7, 0.0, 0.02, 0.0])
    arm_pose_noise = np.array([0.03, 0.18, 0.1, 0.02, 0.2])

    def home_tool_pose(self):
        return np.array([0.1, 0.62, 0.85]), frame_from_axes((0, 0, -1), (0, -1, 0))

    def compute_home_joints(self) -> np.ndarray:
        position, orientation = self.home_tool_pose()
        return self.home_from_tool_pose(position, orientation,
                                        seed_q=[1.5, 2.6, 0.0, 1.3, 0.0, 3.5, 0.0])

    def sample_human(self, rng):
        return hm.sample_human(rng, self.rest_arm_pose, self.arm_pose_noise)

    def _reset_task(self, rng) -> None:
        # The start distance is kept above the threshold (it is by the arm poses drawn), so
        # progress is well defined.
        self.goal_reached_distance = self.goal_distance()
        self._start_distance = max(self.goal_reached_distance, SUCCESS_DISTANCE + 0.05)

    def _drive_human(self) -> None:
        """Head and the arm's other joints held; shoulder abduction (the swing in the bed plane)
        is limp and only resists being moved, with a friction-like torque."""
        held = [j for j in range(7) if j != hm.SHOULDER_ABDUCTION_JOINT]
        pb.setJointMotorControlArray(self.human.body, held, pb.POSITION_CONTROL,
                                     targetPositions=list(self._human_targets[held]),
                                     forces=list(self._human_forces[held]),
                                     physicsClientId=self.client)
        pb.setJointMotorControl2(self.human.body, hm.SHOULDER_ABDUCTION_JOINT,
                                 pb.VELOCITY_CONTROL, targetVelocity=0.0,
                                 force=ABDUCTION_RESISTANCE * self.human.params.strength,
                                 physicsClientId=self.client)

    def goal_points(self) -> tuple[np.ndarray, np.ndarray]:
        scale = self.human.params.scale
        return (self.human.base_point(self.client, STOMACH * scale),
                self.human.base_point(self.client, WAIST * scale))

    def goal_distance(self) -> float:
        stomach, waist = self.goal_points()
        return float(np.linalg.norm(self.human.elbow(self.client) - stomach)
                     + np.linalg.norm(self.human.wrist(self.client) - waist))

    def _update_task(self, contacts: Contacts) -> None:
        self.goal_reached_distance = self.goal_distance()

    def progress(self) -> float:
        start = self._start_distance
        return float(np.clip((start - self.goal_reached_distance) / (start - SUCCESS_DISTANCE),
                             0.0, 1.0))

    def is_success(self) -> bool:
        return self.goal_reached_distance <= SUCCESS_DISTANCE

    def _observation(self, contacts: Contacts) -> np.ndarray:
        tool, tool_orientation = self.tool_pose()
        return np.concatenate([
            self.to_base(tool), self.orientation_to_base(tool_orientation), self.joint_positions(),
            *[self.to_base(p) for p in self.limb_axis_points()],
            *[self.to_base(p) for p in self.goal_points()], [contacts.tool],
        ]).astype(np.float32)
