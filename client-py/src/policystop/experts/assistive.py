"""Scripted demonstrators for the AssistiveGym fork's tasks (through `AssistiveGymAdapter`).

The study recorded Feeding by keyboard teleoperation; this is the scripted stand-in the paper
allows. It reads the fork's ground truth (the mouth target, the head pose, the food particles),
as our own demonstrators read our envs', and acts only through the 7 joint deltas.

Feeding: hold the spoon's starting orientation (level, as the fork places it), bring the food's
centre to a point in front of the mouth along the face's normal, then creep it into the mouth
until the fork counts 6 of its 8 particles eaten (within 3 cm of the mouth).

Scratch Itch: the fork counts a scratch on each step whose tool contact within 2.5 cm of the itch
lies more than 1 cm from the last one counted, and needs 25. The person's arm is compliant and
the scratcher's tip grips it, so a slow slide drags the arm along and the contact hardly moves on
the skin. The demonstrator brings the tip above the itch along the limb's normal, lowers it until
it touches, then swings it from one side of the itch to the other along the limb, commanded 3 cm
out at 3 cm a step and six steps a side, pressing with about 1 N. It keeps the scratcher's
starting orientation, so where the scratcher's body meets the person before its tip reaches the
itch it fails (most of its failures, docs/assistive-gym.md). The IK is pulled to a posture that
reaches the itch clear of the wheelchair and the person, chosen from the same candidates in every
episode, so that it follows from the scene the policy sees.
"""

from __future__ import annotations

import numpy as np
import pybullet as pb

from policystop.envs.assistive_gym import AssistiveGymAdapter
from policystop.envs.geometry import rotation_matrix
from policystop.experts.base import Waypoint, WaypointExpert
from policystop.experts.contact import PressRegulator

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


# The posture search's candidates for the 7 arm joints: none, then 39 drawn once (seed 0), each
# joint within 1.5 rad.
POSTURE_OFFSETS = np.vstack([np.zeros(7), np.random.default_rng(0).uniform(-1.5, 1.5, (39, 7))])


class AssistiveScratchItchExpert(WaypointExpert):
    tip_link = 1  # the scratcher's tip, one of the two links whose contacts the fork counts
    touch_force = 0.3  # N on the tool: the descent has touched
    tap_steps = 6  # steps on each side of the itch

    def __init__(self, env: AssistiveGymAdapter, seed: int):
        super().__init__(env, seed)
        self.standoff = float(self.rng.uniform(0.04, 0.06))  # m above the itch
        self.reach_out = float(self.rng.uniform(0.027, 0.033))  # m to either side of the itch
        self.regulator = PressRegulator(target_force=float(self.rng.uniform(0.8, 1.5)),
                                        depth_range=(-0.01, 0.05))
        self.phase, self.taps = "approach", 0

    def reset(self) -> None:
        super().reset()
        fork = self.env.env
        position, orientation = self.env.tool_pose()
        tip = pb.getLinkState(fork.tool.body, self.tip_link, physicsClientId=fork.id)[0]
        inverse = pb.invertTransform(position, orientation)
        self.tip_offset = np.asarray(pb.multiplyTransforms(*inverse, tip, (0, 0, 0, 1))[0])
        self.orientation = orientation
        self.phase, self.taps = "approach", 0
        self.rest = self.reaching_posture()

    def itch(self):
        """The itch, the limb's axis and its outward normal there, now: the person's arm yields
        to the tool, and the fork's target moves with it."""
        fork = self.env.env
        limb_position, limb_orientation = fork.human.get_pos_orient(fork.limb)
        axis = rotation_matrix(limb_orientation)[:, 2]  # the fork's limb capsules lie along z
        target = np.asarray(fork.target_pos, np.float64)
        radial = target - np.asarray(limb_position)
        radial -= axis * (radial @ axis)
        return target, axis, radial / np.linalg.norm(radial)

    def tool_for_tip_at(self, point: np.ndarray) -> np.ndarray:
        return point - rotation_matrix(self.orientation) @ self.tip_offset

    def reaching_posture(self) -> np.ndarray:
        """A null-space posture whose IK solution puts the tip on the itch, farthest from the
        wheelchair and the person among those that reach it (joints reset to try, then undone).
        The candidates are the same offsets from the start pose in every episode, so the posture
        is a function of the scene, which the policy sees, not of the demonstrator's seed."""
        fork, client = self.env.env, self.env.env.id
        robot = fork.robot
        start = self.env.joint_positions()
        pose = self.tool_for_tip_at(self.itch()[0])
        saved = pb.saveState(physicsClientId=client)
        best, best_cost = start, np.inf
        for offset in POSTURE_OFFSETS:  # the Jaco's 7 arm joints
            rest = start + offset
            pb.restoreState(saved, physicsClientId=client)
            q = self.env.solve_ik(pose, self.orientation, iterations=100, rest=rest)
            for joint, angle in zip(robot.right_arm_joint_indices, q):
                pb.resetJointState(robot.body, joint, angle, physicsClientId=client)
            miss = np.linalg.norm(np.asarray(self.env.tool_pose_at_hand()[0]) - pose)
            gaps = [point[8] for body in (fork.furniture.body, fork.human.body)
                    for point in pb.getClosestPoints(robot.body, body, 0.05,
                                                     physicsClientId=client)]
            cost = 10 * miss - min(gaps + [0.05])  # a mm of miss weighs as a cm of clearance
            if cost < best_cost:
                best, best_cost = rest, cost
        pb.restoreState(saved, physicsClientId=client)
        pb.removeState(saved, physicsClientId=client)
        return best

    def plan(self) -> Waypoint:
        fork = self.env.env
        target, axis, normal = self.itch()
        if self.phase == "approach":
            waypoint = Waypoint(self.tool_for_tip_at(target + normal * self.standoff),
                                self.orientation, speed=0.015, tolerance=0.01)
            if self.reached(waypoint):
                self.phase = "descend"
            return waypoint
        force = self.env.signals.contacts(fork)["tool"]
        if self.phase == "descend":
            if force > self.touch_force:  # pressed from where the tip touched
                self.phase = "tap"
                tip = np.asarray(pb.getLinkState(fork.tool.body, self.tip_link,
                                                 physicsClientId=fork.id)[0])
                self.regulator.depth = float((target - tip) @ normal)
            return Waypoint(self.tool_for_tip_at(target - normal * 0.04), self.orientation,
                            speed=0.004, tolerance=0.003)
        self.taps += 1
        depth = self.regulator.update(force)
        side = 1 if (self.taps // self.tap_steps) % 2 == 0 else -1
        point = target + side * self.reach_out * axis - normal * depth
        # at full speed to the other side: the default slowdown over the last 5 cm covers the
        # whole 6 cm swing, and the fork counts a scratch only every 1 cm of contact travel
        return Waypoint(self.tool_for_tip_at(point), self.orientation, speed=0.03,
                        tolerance=0.002, slow_radius=0.0)


ASSISTIVE_EXPERTS = {"feeding": AssistiveFeedingExpert, "scratch_itch": AssistiveScratchItchExpert}
