"""Furniture from box primitives: a wheelchair, a bed, a floor and a robot pedestal."""

from __future__ import annotations

import pybullet as pb

WHEELCHAIR_SEAT_HEIGHT = 0.45
BED_HEIGHT = 0.55
BED_SIZE = (2.0, 0.9)
GREY = (0.55, 0.55, 0.58, 1.0)
DARK = (0.2, 0.2, 0.22, 1.0)
SHEET = (0.92, 0.92, 0.95, 1.0)


def _boxes(client: int, parts: list[tuple[tuple, tuple, tuple]], position=(0, 0, 0)) -> int:
    """One static body from boxes given as (half extents, centre, colour)."""
    collision = pb.createCollisionShapeArray(
        shapeTypes=[pb.GEOM_BOX] * len(parts), halfExtents=[p[0] for p in parts],
        collisionFramePositions=[p[1] for p in parts], physicsClientId=client)
    visual = pb.createVisualShapeArray(
        shapeTypes=[pb.GEOM_BOX] * len(parts), halfExtents=[p[0] for p in parts],
        visualFramePositions=[p[1] for p in parts], rgbaColors=[p[2] for p in parts],
        physicsClientId=client)
    return pb.createMultiBody(0, collision, visual, position, physicsClientId=client)


def floor(client: int) -> int:
    return _boxes(client, [((3, 3, 0.01), (0, 0, -0.01), (0.75, 0.72, 0.68, 1.0))])


def wheelchair(client: int) -> int:
    """Seat centred at the origin at WHEELCHAIR_SEAT_HEIGHT, facing +x, backrest behind."""
    h = WHEELCHAIR_SEAT_HEIGHT
    return _boxes(client, [
        ((0.24, 0.25, 0.03), (0.08, 0, h - 0.03), GREY),          # seat
        ((0.03, 0.25, 0.32), (-0.19, 0, h + 0.32), GREY),         # backrest
        ((0.2, 0.03, 0.02), (0.02, 0.29, h + 0.22), DARK),        # left armrest
        ((0.2, 0.03, 0.02), (0.02, -0.29, h + 0.22), DARK),       # right armrest
        ((0.05, 0.25, 0.02), (0.5, 0, 0.08), DARK),               # footrest
    ])


def bed(client: int) -> int:
    """Mattress top at BED_HEIGHT, centred at the origin, long side along x."""
    length, width = BED_SIZE
    return _boxes(client, [
        ((length / 2, width / 2, 0.1), (0, 0, BED_HEIGHT - 0.1), SHEET),
        ((length / 2, width / 2, (BED_HEIGHT - 0.2) / 2), (0, 0, (BED_HEIGHT - 0.2) / 2), GREY),
    ])


def pedestal(client: int, position, height: float) -> int:
    """A column the robot base stands on (its top at `height`)."""
    x, y = position
    return _boxes(client, [((0.1, 0.1, height / 2), (x, y, height / 2), DARK)])
