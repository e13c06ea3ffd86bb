"""Where pushes start and which way they go (numpy on state maps; the motion is in ``sim``).

Directions: 16 headings, index k means angle k * 22.5 deg in the robot frame, counter-clockwise
from +x towards +y (the map's +col towards +row).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from chid.config import PushConfig
from chid.workspace import Workspace

NUM_DIRECTIONS = 16


def direction_angle(index) -> np.ndarray:
    """Heading in radians of direction index 0..15."""
    return np.asarray(index) * (2 * np.pi / NUM_DIRECTIONS)


def direction_index(angle) -> np.ndarray:
    """Nearest direction index 0..15 of a heading in radians."""
    return np.round(np.asarray(angle) / (2 * np.pi / NUM_DIRECTIONS)).astype(int) % NUM_DIRECTIONS


@dataclass(frozen=True)
class PushSpec:
    target: int                   # object index the push starts beside (0-based)
    start: tuple[float, float]    # robot frame, m
    direction: int                # 0..15
    length: float                 # m


def push_band_mask(object_mask: np.ndarray, inner_px: int, outer_px: int) -> np.ndarray:
    """Pixels between ``inner_px`` and ``outer_px`` square dilations of a boolean object mask."""
    m = object_mask.astype(np.uint8)
    outer = cv2.dilate(m, np.ones((outer_px, outer_px), np.uint8))
    inner = cv2.dilate(m, np.ones((inner_px, inner_px), np.uint8))
    return (outer > 0) & (inner == 0)


def push_candidates(rng: np.random.Generator, seg: np.ndarray, ws: Workspace,
                    config: PushConfig):
    """Yield up to ``start_tries`` candidate :class:`PushSpec` for a scene's segmentation map.

    A candidate picks a target object, a start pixel in the push band around all objects next
    to that target, and a direction (aimed at the target with probability ``aim_share``).
    """
    ids = np.unique(seg[seg > 0])
    if ids.size == 0:
        return
    band = push_band_mask(seg > 0, config.band_inner_px, config.band_outer_px)
    for _ in range(config.start_tries):
        target = int(rng.choice(ids))
        own = seg == target
        near = push_band_mask(own, config.band_inner_px, config.band_outer_px) & band
        rows, cols = np.nonzero(near)
        if rows.size == 0:
            continue
        k = int(rng.integers(rows.size))
        start = ws.pixel_to_world(rows[k], cols[k])
        if rng.random() < config.aim_share:
            tr, tc = np.nonzero(own)
            j = np.argmin((tr - rows[k]) ** 2 + (tc - cols[k]) ** 2)
            toward = ws.pixel_to_world(tr[j], tc[j]) - start
            direction = (direction_index(np.arctan2(toward[1], toward[0]))
                         + int(rng.integers(-1, 2))) % NUM_DIRECTIONS
        else:
            direction = int(rng.integers(NUM_DIRECTIONS))
        yield PushSpec(target=target - 1, start=(float(start[0]), float(start[1])),
                       direction=int(direction), length=config.length)
