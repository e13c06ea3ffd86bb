"""The two action types of the paper (section III-A), push and grasp, and their headings.

An :class:`Action` is a type, a pixel (row, col) of the state maps and one of 16 direction
indices. A push's 16 directions are chid's (:data:`chid.push.NUM_DIRECTIONS`, 22.5 deg apart
over 360 deg, :func:`chid.push.direction_angle`); a grasp's 16 jaw headings are 11.25 deg apart
over 180 deg (a jaw turned by 180 deg is the same jaw). Headings are in radians in the robot
frame, from +x towards +y.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from chid.push import NUM_DIRECTIONS, direction_angle

PUSH, GRASP = "push", "grasp"
ACTION_TYPES = (PUSH, GRASP)


def grasp_angle(index) -> np.ndarray:
    """Jaw heading in radians of grasp index 0..15: 16 orientations over 180 deg (11.25 deg)."""
    return np.asarray(index) * (np.pi / NUM_DIRECTIONS)


def action_angle(kind: str, index) -> np.ndarray:
    """Heading in radians of direction ``index`` for a push (22.5 deg steps) or grasp (11.25 deg)."""
    if kind not in ACTION_TYPES:
        raise ValueError(f"unknown action type {kind!r}; choose from {ACTION_TYPES}")
    return direction_angle(index) if kind == PUSH else grasp_angle(index)


@dataclass(frozen=True)
class Action:
    kind: str                     # "push" or "grasp"
    pixel: tuple[int, int]        # (row, col) of the state maps: push start / grasp centre
    direction: int                # push: k x 22.5 deg; grasp: jaw heading k x 11.25 deg

    def __post_init__(self):
        if self.kind not in ACTION_TYPES:
            raise ValueError(f"unknown action type {self.kind!r}; choose from {ACTION_TYPES}")
        if not 0 <= self.direction < NUM_DIRECTIONS:
            raise ValueError(f"direction must be 0..15, got {self.direction}")
