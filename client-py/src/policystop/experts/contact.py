"""Contact-force regulation shared by the wiping and scratching demonstrators."""

from __future__ import annotations


class PressRegulator:
    """Integral regulation of how far the tool is pressed into the surface (m) to hold a normal
    force: deeper while the force is below target, back out while above."""

    def __init__(self, target_force: float, gain: float = 0.0015, max_rate: float = 0.003,
                 depth_range: tuple[float, float] = (-0.01, 0.025)):
        self.target_force = target_force
        self.gain = gain
        self.max_rate = max_rate
        self.depth_range = depth_range
        self.depth = 0.0

    def update(self, force: float) -> float:
        change = self.gain * (self.target_force - force)
        change = max(-self.max_rate, min(self.max_rate, change))
        self.depth = max(self.depth_range[0], min(self.depth_range[1], self.depth + change))
        return self.depth
