"""Scratch itch demonstrator: come down onto the itch along the skin normal, then rub back and
forth along the forearm with a regulated, gentle force.

A stroke runs from one end of the scratch to the other over a few steps and turns where the tool
arrives, so the rhythm follows from what the policy observes (the tool's offset from the itch and
its motion over the observation history). A direction flip at every step instead is an
oscillation at the action sequence's Nyquist rate, the rhythm a temporal-convolution policy
finds hardest to reproduce."""

from __future__ import annotations

import numpy as np

from policystop.envs.geometry import frame_from_axes
from policystop.envs.scratch_itch import TIP_RADIUS, ScratchItchEnv
from policystop.experts.base import Waypoint, WaypointExpert
from policystop.experts.contact import PressRegulator

STROKE_SPEED = 0.012  # m per step: a stroke takes 2-3 steps each way


class ScratchItchExpert(WaypointExpert):
    def __init__(self, env: ScratchItchEnv, seed: int):
        super().__init__(env, seed)
        self.amplitude = float(self.rng.uniform(0.013, 0.017))  # m either side of the itch
        self.hover = float(self.rng.uniform(0.05, 0.09))
        # Mid-window: a scratch needs contact under 10 N.
        self.regulator = PressRegulator(target_force=float(self.rng.uniform(4.5, 6.5)))
        self.phase = "above"
        self.direction = 1.0

    def _target(self, offset_along: float, height: float) -> tuple[np.ndarray, np.ndarray]:
        env: ScratchItchEnv = self.env
        itch, normal = env.itch()
        # Come in mostly from above: skin normal blended with vertical keeps the wrist easy.
        approach = normal + np.array([0.0, 0.0, 1.0])
        approach /= np.linalg.norm(approach)
        axis = env.forearm_axis()
        position = itch + axis * offset_along + approach * (TIP_RADIUS + height)
        return position, frame_from_axes(-approach, axis)

    def plan(self) -> Waypoint:
        env: ScratchItchEnv = self.env
        force = env.last_contacts.tool if env.last_contacts else 0.0
        if self.phase == "above":
            waypoint = Waypoint(*self._target(0.0, self.hover), speed=0.01, tolerance=0.01)
            if self.reached(waypoint):
                self.phase = "descend"
            return waypoint
        if self.phase == "descend":
            waypoint = Waypoint(*self._target(0.0, -0.01), speed=0.006, tolerance=0.003,
                                slow_radius=0.0)
            if force > 0.5 or self.reached(waypoint):
                self.phase = "scratch"
            return waypoint
        depth = self.regulator.update(force)
        waypoint = self._stroke(depth)
        if self.reached(waypoint):
            self.direction = -self.direction
            waypoint = self._stroke(depth)
        return waypoint

    def _stroke(self, depth: float) -> Waypoint:
        position, orientation = self._target(self.direction * self.amplitude, -depth)
        return Waypoint(position, orientation, speed=STROKE_SPEED, tolerance=0.002,
                        slow_radius=0.0)
