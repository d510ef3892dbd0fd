"""Cartesian waypoint following through the env's own action interface.

An expert keeps a commanded tool pose that moves towards the current waypoint at a bounded speed
(slowing down near it), turns it into joint angles by inverse kinematics (null space pulled to
the env's home posture, so the arm configuration stays consistent between episodes) and emits the
joint-delta action a = clip((q_ik - q) / 0.25, -1, 1) plus small Gaussian action noise. The
experts read the simulator's ground truth (human pose, contact forces), which is what a scripted
demonstrator is allowed to do; the policy trained on the demonstrations sees observations only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet as pb

from policystop.envs.base import CaregivingEnv
from policystop.envs.robot import ACTION_SCALE


@dataclass
class Waypoint:
    position: np.ndarray
    orientation: np.ndarray
    speed: float  # m per control step
    tolerance: float = 0.01  # m: reached when the commanded pose is this close
    slow_radius: float = 0.05  # m: slow down over this last stretch (0: arrive at full speed)


class WaypointExpert:
    """Base class: subclasses implement `plan(env)` returning the current waypoint (or None to
    hold still); they may keep a phase (state machine) between calls."""

    action_noise = 0.02
    gain = ACTION_SCALE  # the joint error that commands a full action

    def __init__(self, env: CaregivingEnv, seed: int):
        self.env = env
        self.rng = np.random.default_rng(seed)
        self.speed_scale = float(self.rng.uniform(0.8, 1.2))
        self.commanded_position: np.ndarray | None = None
        self.commanded_orientation: np.ndarray | None = None
        # Joint angles the IK's null space is pulled to; None: the env's own (our envs' home
        # pose). The fork's demonstrators set one, since pybullet's plain IK swings the Jaco's
        # elbow into the furniture there.
        self.rest: np.ndarray | None = None

    def reset(self) -> None:
        """Call after env.reset: starts from the tool's actual pose."""
        position, orientation = self.env.tool_pose()
        self.commanded_position, self.commanded_orientation = position, orientation

    def plan(self) -> Waypoint | None:
        raise NotImplementedError

    def reached(self, waypoint: Waypoint) -> bool:
        return bool(np.linalg.norm(self.commanded_position - waypoint.position)
                    < waypoint.tolerance)

    def act(self, observation: np.ndarray | None = None) -> np.ndarray:
        if self.commanded_position is None:
            self.reset()
        waypoint = self.plan()
        if waypoint is not None:
            self._advance(waypoint)
        q = self.env.joint_positions()
        q_target = self.env.solve_ik(self.commanded_position, self.commanded_orientation,
                                     iterations=20, rest=self.rest)
        action = (q_target - q) / self.gain
        action += self.rng.normal(0.0, self.action_noise, action.shape)
        return np.clip(action, -1.0, 1.0).astype(np.float32)

    def _advance(self, waypoint: Waypoint) -> None:
        offset = waypoint.position - self.commanded_position
        distance = float(np.linalg.norm(offset))
        # Slow down over the last stretch so the arrival is smooth, never below a crawl.
        slowdown = distance / waypoint.slow_radius if waypoint.slow_radius > 0 else 1.0
        speed = waypoint.speed * self.speed_scale * min(1.0, max(slowdown, 0.3))
        if distance > speed:
            fraction = speed / distance
            self.commanded_position = self.commanded_position + offset * fraction
        else:
            fraction = 1.0
            self.commanded_position = waypoint.position.copy()
        # Rotate as fast as needed to arrive with the position (at least 0.1 per step).
        self.commanded_orientation = np.array(pb.getQuaternionSlerp(
            self.commanded_orientation, waypoint.orientation, min(1.0, max(fraction, 0.1))))
