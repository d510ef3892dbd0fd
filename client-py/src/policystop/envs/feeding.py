"""Feeding: bring a spoon with 8 food spheres to the mouth of a person in a wheelchair.

Success (as AssistiveGym): at least 6 of the 8 spheres have come within 3 cm of the mouth.
Food is modelled kinematically: the spheres ride in the spoon's bowl (fixed offsets, jittered per
episode) until eaten or spilled. A sphere spills when the bowl tilts more than 35 deg from upright
(two per step beyond 60 deg), when the spoon moves faster than 1 m/s, or when it hits the face
harder than 10 N; spilled food can no longer be eaten.

Observation (25): spoon pos 3, spoon quat 4, spoon - mouth 3, joint angles 7, head pos 3,
head quat 4, spoon force on the human 1 (positions and quaternions in the robot base frame).
"""

from __future__ import annotations

import math

import numpy as np
import pybullet as pb

from policystop.envs import human as hm
from policystop.envs.base import Contacts, angle_between
from policystop.envs.geometry import frame_from_axes, rotation_matrix
from policystop.envs.robot import ToolSpec
from policystop.envs.sitting import SittingEnv

N_FOOD = 8
FOOD_TO_EAT = 6
EAT_RADIUS = 0.03
SPILL_TILT = math.radians(35)
SPILL_TILT_FAST = math.radians(60)
SPILL_SPEED = 1.0
SPILL_FACE_FORCE = 10.0
FOOD_RADIUS = 0.006
APPROACH_ANGLE = math.radians(45)  # the spoon comes from the front-right, where the robot is

SPOON = ToolSpec(
    name="spoon", tip=0.13,
    shapes=(('<capsule radius="0.006" length="0.09"/>', (-0.075, 0, 0.004), (0, math.pi / 2, 0)),
            ('<box size="0.044 0.032 0.005"/>', (0, 0, -0.0025), (0, 0, 0))))
# Food offsets in the spoon frame (bowl centre, z up): a 3 x 3 grid without its centre.
FOOD_GRID = np.array([(x, y, 0.006) for x in (-0.012, 0.0, 0.012) for y in (-0.008, 0.0, 0.008)
                      if (x, y) != (0.0, 0.0)])


class FeedingEnv(SittingEnv):
    task = "feeding"
    obs_dim = 25
    tool = SPOON
    target_links = hm.HEAD_LINKS  # the spoon is meant to touch the mouth
    target_limb_links = ()
    rest_arm_pose = np.array([0.25, 0.12, 0.0, 1.45, 0.0])
    arm_pose_noise = np.array([0.1, 0.05, 0.1, 0.15, 0.2])

    def _build_static_scene(self) -> None:
        super()._build_static_scene()
        # Visual-only food markers, placed on the spoon when rendering (part of the saved scene).
        visual = pb.createVisualShape(pb.GEOM_SPHERE, radius=FOOD_RADIUS,
                                      rgbaColor=(0.9, 0.6, 0.1, 1), physicsClientId=self.client)
        self._food_markers = [pb.createMultiBody(0, -1, visual, (0, 0, -1),
                                                 physicsClientId=self.client)
                              for _ in range(N_FOOD)]

    def home_tool_pose(self):
        """Spoon held level, 35 cm out from a neutral mouth on the robot's side."""
        nominal_mouth = np.array([0.09, 0.0, 1.19])
        approach = np.array([math.cos(-APPROACH_ANGLE), math.sin(-APPROACH_ANGLE), 0.0])
        return (nominal_mouth + 0.35 * approach + np.array([0, 0, -0.15]),
                frame_from_axes(-approach, (0, 0, 1)))

    def compute_home_joints(self) -> np.ndarray:
        position, orientation = self.home_tool_pose()
        return self.home_from_tool_pose(position, orientation,
                                        seed_q=[0.82, 1.58, 1.19, 1.31, -0.02, 4.49, -1.95])

    def approach_direction(self, extra_angle: float = 0.0) -> np.ndarray:
        """Horizontal unit vector from the mouth towards where the spoon comes from: the
        person's facing direction turned APPROACH_ANGLE towards the robot's side."""
        _, head_orientation = self.head_pose()
        facing = rotation_matrix(head_orientation)[:, 0]
        angle = math.atan2(facing[1], facing[0]) - APPROACH_ANGLE - extra_angle
        return np.array([math.cos(angle), math.sin(angle), 0.0])

    def sample_human(self, rng):
        return hm.sample_human(rng, self.rest_arm_pose, self.arm_pose_noise)

    def _reset_task(self, rng) -> None:
        self.food_offsets = FOOD_GRID + rng.uniform(-0.002, 0.002, FOOD_GRID.shape)
        self.food_state = np.zeros(N_FOOD, np.int8)  # 0 in the spoon, 1 eaten, 2 spilled

    def food_positions(self) -> np.ndarray:
        position, orientation = self.tool_pose()
        return position + self.food_offsets @ rotation_matrix(orientation).T

    def _update_task(self, contacts: Contacts) -> None:
        in_spoon = np.flatnonzero(self.food_state == 0)
        if len(in_spoon) == 0:
            return
        food = self.food_positions()
        mouth = self.human.mouth(self.client)
        eaten = [i for i in in_spoon if np.linalg.norm(food[i] - mouth) < EAT_RADIUS]
        self.food_state[eaten] = 1
        _, orientation = self.tool_pose()
        tilt = angle_between(rotation_matrix(orientation)[:, 2], (0, 0, 1))
        n_spill = 0
        if tilt > SPILL_TILT:
            n_spill += 2 if tilt > SPILL_TILT_FAST else 1
        if np.linalg.norm(self.tool_velocity()) > SPILL_SPEED:
            n_spill += 1
        if contacts.head > SPILL_FACE_FORCE:
            n_spill += 1
        remaining = np.flatnonzero(self.food_state == 0)
        # The outermost spheres (largest offset from the bowl centre) fall first.
        order = remaining[np.argsort(-np.linalg.norm(self.food_offsets[remaining], axis=1),
                                     kind="stable")]
        self.food_state[order[:n_spill]] = 2

    def eaten(self) -> int:
        return int(np.sum(self.food_state == 1))

    def spilled_food(self) -> int:
        return int(np.sum(self.food_state == 2))

    def progress(self) -> float:
        return min(self.eaten() / FOOD_TO_EAT, 1.0)

    def is_success(self) -> bool:
        return self.eaten() >= FOOD_TO_EAT

    def head_pose(self):
        return self.human.link_pose(self.client, hm.HEAD)

    def _observation(self, contacts: Contacts) -> np.ndarray:
        spoon, spoon_orientation = self.tool_pose()
        head, head_orientation = self.head_pose()
        mouth = self.human.mouth(self.client)
        return np.concatenate([
            self.to_base(spoon), self.orientation_to_base(spoon_orientation),
            self._base_rotation.T @ (spoon - mouth), self.joint_positions(),
            self.to_base(head), self.orientation_to_base(head_orientation), [contacts.tool],
        ]).astype(np.float32)

    def _before_render(self) -> None:
        for marker, position, state in zip(self._food_markers, self.food_positions(),
                                           self.food_state):
            shown = position if state == 0 else (0, 0, -1)  # eaten or spilled: out of view
            pb.resetBasePositionAndOrientation(marker, shown, (0, 0, 0, 1),
                                               physicsClientId=self.client)
