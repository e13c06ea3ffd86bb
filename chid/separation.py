"""How separated a scene is, and the push label that follows from it.

Definitions (all distances in meters, between objects' collision geometry in the simulator):

* clearance c_i of object i: the distance to its nearest other object (0 when touching or
  overlapping; ``cap`` when it has no neighbour closer than ``cap``).
* separation score S = mean_i min(c_i, cap) / cap, in [0, 1]: 1 when every object has a
  gripper finger's room around it, 0 when every object touches another.
* label: 1 (separation) when S_after - S_before > margin and no object left the workspace;
  0 (aggregation) otherwise. A push that moves an object out of the workspace is always 0.
"""
from __future__ import annotations

import numpy as np


def nearest_clearance(distances: np.ndarray, cap: float) -> np.ndarray:
    """(n,) clearance of each object from an (n, n) matrix of pairwise distances (m).

    Off-diagonal entries are distances (negative = penetration); the diagonal is ignored.
    Results lie in [0, cap].
    """
    d = np.array(distances, float)
    np.fill_diagonal(d, np.inf)
    return np.clip(d.min(axis=1, initial=np.inf), 0.0, cap)


def separation_score(clearances: np.ndarray, cap: float) -> float:
    """S = mean(min(c_i, cap) / cap) over objects; 1.0 for an empty scene."""
    c = np.asarray(clearances, float)
    return float(np.mean(np.minimum(c, cap) / cap)) if c.size else 1.0


def push_label(s_before, s_after, out_of_workspace, margin: float):
    """1 = separation, 0 = aggregation; works elementwise on arrays (relabel without re-simulating)."""
    s_before, s_after = np.asarray(s_before, float), np.asarray(s_after, float)
    label = (s_after - s_before > margin) & ~np.asarray(out_of_workspace, bool)
    return label.astype(np.uint8)


def clearance_map(seg: np.ndarray, clearances: np.ndarray, cap: float) -> np.ndarray:
    """(2, H, W) float32 per-pixel view of a scene's separation, from a segmentation map.

    Channel 0: 1 where an object is seen (``seg`` > 0), 0 on the table. Channel 1: the clearance of
    the object seen at each pixel as min(c_i, cap) / cap in [0, 1], 0 on the table. ``seg`` holds
    0 for the table and i + 1 for object i; ``clearances`` (m) is indexed by i (NaN = no object).
    """
    seg = np.asarray(seg)
    c = np.nan_to_num(np.asarray(clearances, np.float32), nan=0.0)
    lut = np.concatenate([[0.0], np.minimum(c, cap) / cap]).astype(np.float32)
    return np.stack([(seg > 0).astype(np.float32), lut[seg]])


def contact_map(seg: np.ndarray, clearances: np.ndarray, cap: float,
                resolution: float) -> np.ndarray:
    """(H, W) bool: where the objects short of room touch or nearly touch another, from a
    segmentation map.

    For each object i with clearance c_i < ``cap`` (m; NaN or >= cap: none of its pixels), the
    pixels of i within ``cap`` of a pixel of another object in the map (``resolution``: m per
    pixel), and always at least the pixels of i nearest another one, so that the map is empty
    exactly when every object seen has its room (S = 1 over them). ``seg`` holds 0 for the
    table and i + 1 for object i; ``clearances`` is indexed by i. The top view is an
    approximation of the 3-D clearance: two objects whose footprints lie closer than ``cap``
    can still be ``cap`` apart in 3-D, and then none of their pixels are marked.
    """
    import cv2

    seg = np.asarray(seg)
    contact = np.zeros(seg.shape, bool)
    objects = seg > 0
    for i, c in enumerate(np.asarray(clearances, float)):
        if not c < cap - 1e-6:         # a micrometre: clearances are float32, capped at cap
            continue
        mine = seg == i + 1
        others = objects & ~mine
        if not mine.any() or not others.any():
            continue
        # distance (px) from each pixel to the nearest pixel of another object
        dist = cv2.distanceTransform((~others).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        contact |= mine & (dist <= max(cap / resolution, float(dist[mine].min())))
    return contact
