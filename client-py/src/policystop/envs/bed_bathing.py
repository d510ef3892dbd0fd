"""Bed bathing: wipe the right arm of a person lying in bed with a washcloth (a soft sphere).

Targets: points 3 cm apart on the exposed (upper) half of the upper arm and forearm surfaces.
A point is wiped when a tool contact with the arm lies within 2.5 cm of it. Success (as
AssistiveGym): at least 30 % of the points wiped.

Observation (24): tool pos 3, tool quat 4, joint angles 7, right shoulder 3, elbow 3, wrist 3,
tool force 1 (robot base frame).
"""

from __future__ import annotations

import math

import numpy as np

from policystop.envs import human as hm
from policystop.envs.base import Contacts
from policystop.envs.geometry import frame_from_axes, rotation_matrix
from policystop.envs.lying import LyingEnv
from policystop.envs.robot import ToolSpec

WIPE_RADIUS = 0.025
POINT_SPACING = 0.03
SUCCESS_FRACTION = 0.30
CLOTH_RADIUS = 0.03

WASHCLOTH = ToolSpec(
    name="washcloth", tip=0.12, color="0.3 0.6 0.9 1", stiffness=600.0, damping=30.0,
    shapes=(('<capsule radius="0.01" length="0.07"/>', (-0.075, 0, 0), (0, math.pi / 2, 0)),
            (f'<sphere radius="{CLOTH_RADIUS}"/>', (0, 0, 0), (0, 0, 0))))


def surface_points(length: float, radius: float) -> np.ndarray:
    """Points in a limb link's frame (limb along -z, its top towards +x), 3 cm apart along the
    limb and around the upper half of its circumference."""
    n_around = max(2, int(round(math.pi * radius / POINT_SPACING)) + 1)
    angles = (np.arange(n_around) - (n_around - 1) / 2) * (POINT_SPACING / radius)
    depths = np.arange(POINT_SPACING / 2, length, POINT_SPACING)
    return np.array([(radius * math.cos(a), radius * math.sin(a), -z)
                     for z in depths for a in angles])


class BedBathingEnv(LyingEnv):
    task = "bed_bathing"
    obs_dim = 24
    tool = WASHCLOTH
    rest_arm_pose = np.array([0.0, 0.35, 0.0, 0.05, 0.0])
    arm_pose_noise = np.array([0.05, 0.12, 0.15, 0.05, 0.2])

    def home_tool_pose(self):
        return np.array([0.25, 0.5, 0.85]), frame_from_axes((0, 0, -1), (1, 0, 0))

    def compute_home_joints(self) -> np.ndarray:
        position, orientation = self.home_tool_pose()
        return self.home_from_tool_pose(position, orientation,
                                        seed_q=[1.5, 2.6, 0.0, 1.3, 0.0, 3.5, 0.0])

    def sample_human(self, rng):
        return hm.sample_human(rng, self.rest_arm_pose, self.arm_pose_noise)

    def _reset_task(self, rng) -> None:
        d = self.human.dims
        self.targets_by_link = {
            hm.R_UPPER_ARM: surface_points(d.upper_arm, d.arm_radius),
            hm.R_FOREARM: surface_points(d.forearm, d.forearm_radius),
        }
        self.wiped = {link: np.zeros(len(p), bool) for link, p in self.targets_by_link.items()}
        self.n_targets = sum(len(p) for p in self.targets_by_link.values())

    def target_positions(self, link: int) -> np.ndarray:
        position, orientation = self.human.link_pose(self.client, link)
        return position + self.targets_by_link[link] @ rotation_matrix(orientation).T

    def _update_task(self, contacts: Contacts) -> None:
        if not contacts.tool_points_on_target:
            return
        touched = np.array(contacts.tool_points_on_target)
        for link in self.targets_by_link:
            points = self.target_positions(link)
            distances = np.linalg.norm(points[:, None, :] - touched[None, :, :], axis=2)
            self.wiped[link] |= distances.min(axis=1) < WIPE_RADIUS

    def wiped_fraction(self) -> float:
        return sum(int(w.sum()) for w in self.wiped.values()) / self.n_targets

    def progress(self) -> float:
        return min(self.wiped_fraction() / SUCCESS_FRACTION, 1.0)

    def is_success(self) -> bool:
        return self.wiped_fraction() >= SUCCESS_FRACTION

    def _observation(self, contacts: Contacts) -> np.ndarray:
        tool, tool_orientation = self.tool_pose()
        return np.concatenate([
            self.to_base(tool), self.orientation_to_base(tool_orientation), self.joint_positions(),
            *[self.to_base(p) for p in self.limb_axis_points()], [contacts.tool],
        ]).astype(np.float32)
