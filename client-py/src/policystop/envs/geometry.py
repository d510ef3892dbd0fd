"""Small rotation helpers (quaternions are xyzw, as in pybullet)."""

from __future__ import annotations

import numpy as np
import pybullet as pb


def rotation_matrix(quaternion) -> np.ndarray:
    return np.array(pb.getMatrixFromQuaternion(quaternion)).reshape(3, 3)


def quaternion_from_matrix(matrix: np.ndarray) -> np.ndarray:
    """xyzw quaternion of a proper rotation matrix (Shepperd's method, numerically stable)."""
    m = np.asarray(matrix, float)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4, (m[1, 0] - m[0, 1]) / s]
    q = np.array(q)
    return q / np.linalg.norm(q)


def frame_from_axes(x_axis, z_hint) -> np.ndarray:
    """Quaternion of the frame whose x axis is `x_axis` and whose z axis is as close to
    `z_hint` as orthogonality allows."""
    x = np.asarray(x_axis, float)
    x /= np.linalg.norm(x)
    z = np.asarray(z_hint, float) - np.dot(z_hint, x) * x
    z /= np.linalg.norm(z)
    y = np.cross(z, x)
    return quaternion_from_matrix(np.column_stack([x, y, z]))


def horizontal(vector) -> np.ndarray:
    v = np.array(vector, float)
    v[2] = 0.0
    return v / np.linalg.norm(v)
