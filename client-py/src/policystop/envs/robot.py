"""A 7-DoF arm with Kinova Jaco j2s7s300 kinematics, generated as URDF text.

Joint origins, axes, limits and link masses are the public Kinova specification (the same numbers
as kinova-ros' j2s7s300 description). Collision shapes are capsules along each link; the task's
tool is a fixed link at the hand, so it moves with the arm and its contacts are the arm's own.
Motor limits: peak torques of the KA-75+ (joints 1-4, 30.5 N m) and KA-58 (joints 5-7, 6.8 N m)
actuators and their rated speeds (36 and 48 deg/s).
"""

from __future__ import annotations

import math
import os
import tempfile
from dataclasses import dataclass

import numpy as np
import pybullet as pb

PI = math.pi
N_JOINTS = 7
MAX_TORQUE = np.array([30.5, 30.5, 30.5, 30.5, 6.8, 6.8, 6.8])
MAX_SPEED = np.radians([36, 36, 36, 36, 48, 48, 48])
# Limited joints (2, 4, 6); the others are continuous. (lower, upper) in rad.
JOINT_LIMITS = {1: (0.820304748437, 5.46288055874), 3: (0.523598775598, 5.75958653158),
                5: (1.1344640138, 5.14872129338)}
ACTION_SCALE = 0.25  # rad per step for a = +-1

# name, parent, origin xyz, origin rpy, link mass, capsule (axis, length, radius, centre offset)
_JOINTS = [
    ("joint_1", "base", (0, 0, 0.15675), (0, PI, 0), 0.7477, ("z", 0.10, 0.045, (0, 0, -0.06))),
    ("joint_2", "link_1", (0, 0.0016, -0.11875), (-PI / 2, 0, PI), 0.8447,
     ("y", 0.205, 0.045, (0, -0.1025, 0))),
    ("joint_3", "link_2", (0, -0.205, 0), (-PI / 2, 0, 0), 0.8447,
     ("z", 0.205, 0.04, (0, 0, -0.1025))),
    ("joint_4", "link_3", (0, 0, -0.205), (PI / 2, 0, PI), 0.6763,
     ("y", 0.2073, 0.04, (0, 0.1036, -0.0057))),
    ("joint_5", "link_4", (0, 0.2073, -0.0114), (-PI / 2, 0, PI), 0.463,
     ("z", 0.10375, 0.035, (0, 0, -0.052))),
    ("joint_6", "link_5", (0, 0, -0.10375), (PI / 2, 0, PI), 0.463,
     ("y", 0.10375, 0.035, (0, 0.052, 0))),
    ("joint_7", "link_6", (0, 0.10375, 0), (-PI / 2, 0, PI), 0.99,
     ("z", 0.10, 0.04, (0, 0, -0.07))),
]
HAND_LENGTH = 0.16  # joint 7 to the Kinova end-effector frame


@dataclass(frozen=True)
class ToolSpec:
    """The task's tool, rigidly attached at the end-effector.

    The tool frame has x along the handle, pointing away from the hand, and z along link 7's x
    axis. `tip` is where the tool frame sits along the handle from the end-effector; `shapes` are
    URDF <collision>/<visual> geometry snippets placed in the tool frame.
    """

    name: str
    tip: float
    shapes: tuple[tuple[str, tuple[float, float, float], tuple[float, float, float]], ...]
    color: str = "0.8 0.8 0.85 1"
    # Contact compliance (N/m, N s/m) of a soft tool such as a washcloth; None = rigid.
    stiffness: float | None = None
    damping: float | None = None


def _capsule_rpy(axis: str) -> tuple[float, float, float]:
    return {"x": (0, PI / 2, 0), "y": (PI / 2, 0, 0), "z": (0, 0, 0)}[axis]


def _fmt(values) -> str:
    return " ".join(f"{v:.6g}" for v in values)


def _link(name: str, mass: float, geometry: list[tuple[str, tuple, tuple]], color: str) -> str:
    parts = [f'<link name="{name}"><inertial><mass value="{mass}"/>'
             f'<inertia ixx="0.002" ixy="0" ixz="0" iyy="0.002" iyz="0" izz="0.002"/></inertial>']
    for shape, xyz, rpy in geometry:
        origin = f'<origin xyz="{_fmt(xyz)}" rpy="{_fmt(rpy)}"/>'
        parts.append(f"<collision>{origin}<geometry>{shape}</geometry></collision>")
        parts.append(f'<visual>{origin}<geometry>{shape}</geometry>'
                     f'<material name="m_{name}"><color rgba="{color}"/></material></visual>')
    parts.append("</link>")
    return "".join(parts)


def jaco_urdf(tool: ToolSpec) -> str:
    """URDF text: base, links 1-7 (joints 1-7), and the tool as a fixed link named `tool`."""
    dark = "0.25 0.25 0.28 1"
    parts = ['<?xml version="1.0"?><robot name="jaco_j2s7s300">',
             _link("base", 0.46784, [('<cylinder radius="0.045" length="0.15"/>',
                                      (0, 0, 0.075), (0, 0, 0))], dark)]
    for index, (joint, parent, xyz, rpy, mass, (axis, length, radius, centre)) in enumerate(_JOINTS):
        child = f"link_{index + 1}"
        capsule = f'<capsule radius="{radius}" length="{length}"/>'
        parts.append(_link(child, mass, [(capsule, centre, _capsule_rpy(axis))], dark))
        if index in JOINT_LIMITS:
            lower, upper = JOINT_LIMITS[index]
            kind, limit = "revolute", f'lower="{lower}" upper="{upper}"'
        else:
            kind, limit = "continuous", ""
        parts.append(
            f'<joint name="{joint}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
            f'<origin xyz="{_fmt(xyz)}" rpy="{_fmt(rpy)}"/><axis xyz="0 0 1"/>'
            f'<limit {limit} effort="{MAX_TORQUE[index]}" velocity="{MAX_SPEED[index]:.4f}"/>'
            f'<dynamics damping="0.05" friction="0.0"/></joint>')
    # Link 7's frame: the hand extends along -z; the tool frame x axis is -z7 (out of the hand).
    parts.append(_link("tool", 0.1, list(tool.shapes), tool.color))
    parts.append(f'<joint name="tool_mount" type="fixed"><parent link="link_7"/>'
                 f'<child link="tool"/><origin xyz="0 0 {-(HAND_LENGTH + tool.tip):.6g}" '
                 f'rpy="0 {PI / 2:.9f} 0"/></joint>')
    parts.append("</robot>")
    return "".join(parts)


def load_jaco(client: int, tool: ToolSpec, position, orientation) -> int:
    """Writes the URDF to a temporary file (pybullet loads files only) and loads it fixed-base."""
    handle, path = tempfile.mkstemp(suffix=".urdf", prefix="jaco_")
    try:
        with os.fdopen(handle, "w") as f:
            f.write(jaco_urdf(tool))
        body = pb.loadURDF(path, position, orientation, useFixedBase=True,
                           flags=pb.URDF_USE_INERTIA_FROM_FILE, physicsClientId=client)
    finally:
        os.remove(path)
    if tool.stiffness is not None:
        pb.changeDynamics(body, N_JOINTS, contactStiffness=tool.stiffness,
                          contactDamping=tool.damping, physicsClientId=client)
    return body


TOOL_LINK = N_JOINTS  # joints 0..6 are the arm, link 7 is the fixed tool


def joint_bounds() -> tuple[np.ndarray, np.ndarray]:
    """Lower/upper bounds per joint; continuous joints get +-2 pi (used by IK's null space)."""
    lower = np.full(N_JOINTS, -2 * PI)
    upper = np.full(N_JOINTS, 2 * PI)
    for index, (lo, hi) in JOINT_LIMITS.items():
        lower[index], upper[index] = lo, hi
    return lower, upper
