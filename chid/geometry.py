"""Shared pure geometry: convex hull face planes, quaternions, and the table's colour.

Numpy in, numpy out; quaternions are (x, y, z, w) as PyBullet orders them.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull

TABLE_COLOR = (0.45, 0.43, 0.40)     # RGB in [0, 1], in the state maps and in camera pictures


def hull_planes(vertices) -> np.ndarray:
    """(F, 4) face planes of the convex hull of (V, 3) points: unit outward n and offset o,
    with n.p + o <= 0 inside. Coplanar triangles are merged."""
    return np.unique(np.round(ConvexHull(np.asarray(vertices, float)).equations, 6), axis=0)


def quaternion_matrix(q) -> np.ndarray:
    """3x3 rotation of a unit quaternion (x, y, z, w)."""
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def quat_yaw(yaw: float) -> list[float]:
    """The quaternion (x, y, z, w) of a rotation by ``yaw`` rad about +z."""
    return [0.0, 0.0, float(np.sin(yaw / 2)), float(np.cos(yaw / 2))]
