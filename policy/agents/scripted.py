"""The scripted agents, the reference rows a learned policy must beat:

* ``grasp-only``: never pushes; grasps at the best masked grasp point (PolicyNMS's pi over every
  contour centre and all 16 jaw angles);
* ``random``: pushes from a random pixel of the push mask in a random direction, then grasps so;
* ``heuristic``: pushes the most crowded object away from the crowd's centre (but not towards
  the workspace's edge), then grasps so.
  It reads the simulator's instance segmentation (privileged, as a scripted reference may be).
"""
from __future__ import annotations

import numpy as np

from chid.push import NUM_DIRECTIONS, direction_angle, direction_index, push_band_mask
from chid.workspace import Workspace
from policy.agents.base import Policy, best_grasp
from policy.task.actions import GRASP, PUSH, Action
from policy.task.env import EnvConfig
from policy.task.masks import object_mask, push_mask, pusher_band_px, to_pixels
from policy.task.nms import NMSConfig
from policy.task.rewards import ring_occupancy, ring_px


class GraspOnly(Policy):
    name = "grasp-only"

    def select(self, obs, kind):
        if kind == PUSH:
            return None
        return best_grasp(obs, self.masks, self.nms, self._seen(obs), self.openings)


class RandomPusher(Policy):
    name = "random"

    def select(self, obs, kind):
        if kind == GRASP:
            return best_grasp(obs, self.masks, self.nms, self._seen(obs), self.openings)
        rows, cols = np.nonzero(push_mask(obs.depth, self.masks, self.env.push,
                                          workspace=self.workspace))
        if rows.size == 0:
            return None
        k = int(self.rng.integers(rows.size))
        return Action(PUSH, (int(rows[k]), int(cols[k])), int(self.rng.integers(NUM_DIRECTIONS)))


class SeparationHeuristic(Policy):
    """Push the object with the most neighbours within ``ring_px`` away from the crowd's centre
    (the nearest of the 16 directions that keeps it well inside the workspace), starting behind
    it in the push band; stop pushing when no object has a neighbour that close.

    When the last push changed nothing (blocked start, or a miss), the next try takes the next
    best start pixel, and after ``tries_per_target`` such tries the next most crowded object.
    """

    name = "heuristic"
    tries_per_target = 3
    # A push carries its object up to the push length (travel_px: 0.15 m = 43 px) and a rolling
    # one further: directions that would end the object's centre within edge_margin (8 cm = 23 px)
    # of the map's edge are skipped, so that pushes out of the workspace (which end an episode)
    # are rare.
    edge_margin = 0.08

    def __init__(self, env: EnvConfig = EnvConfig(), workspace: Workspace = Workspace(),
                 nms: NMSConfig = NMSConfig()):
        super().__init__(env, workspace, nms)
        self.ring_px = ring_px(env.label, workspace)     # crowding: chid's clearance cap, 6 px
        self.travel_px = to_pixels(env.push.length, workspace)
        self.edge_px = to_pixels(self.edge_margin, workspace)
        # starts where the pusher fits, the push mask's band (6-9 px, 2.1-3.2 cm, out)
        self.band_px = pusher_band_px(env.push, workspace=workspace)

    def push_heading(self, centre, away, shape) -> np.ndarray:
        """Unit (row, col) heading of the push: of the 16 push directions, the one closest to
        ``away`` (unit, from the crowd's centre) whose ``travel_px`` path keeps the object's
        ``centre`` (row, col) ``edge_px`` inside a map of ``shape``; towards the map's centre
        when none does."""
        angles = direction_angle(np.arange(NUM_DIRECTIONS))
        dirs = np.stack([np.sin(angles), np.cos(angles)], axis=1)          # (16, 2) (row, col)
        ends = np.asarray(centre) + self.travel_px * dirs
        inside = np.all((ends >= self.edge_px) & (ends <= np.asarray(shape) - 1 - self.edge_px),
                        axis=1)
        if not inside.any():
            home = (np.asarray(shape) - 1) / 2 - np.asarray(centre)
            return home / max(np.linalg.norm(home), 1e-6)
        return dirs[int(np.argmax(np.where(inside, dirs @ away, -np.inf)))]

    def select(self, obs, kind):
        if kind == GRASP:
            return best_grasp(obs, self.masks, self.nms, self._seen(obs), self.openings)
        stuck = self._seen(obs)
        crowd = np.array([ring_occupancy(obs.seg, i, self.ring_px) for i in range(obs.num_objects)])
        if crowd.size == 0 or crowd.max() <= 0:
            return None
        order = np.argsort(-crowd, kind="stable")[:int(np.count_nonzero(crowd > 0))]
        target = int(order[(stuck // self.tries_per_target) % order.size])
        own = obs.seg == target + 1
        centre = np.argwhere(own).mean(axis=0)
        others = np.argwhere((obs.seg > 0) & ~own)
        away = centre - others.mean(axis=0) if others.size else np.array([0.0, 1.0])
        if np.linalg.norm(away) < 1e-6:
            away = np.array([0.0, 1.0])
        u = self.push_heading(centre, away / np.linalg.norm(away), obs.seg.shape)
        band = (push_band_mask(own, *self.band_px)
                & push_band_mask(object_mask(obs.depth, self.masks) | own, *self.band_px))
        starts = np.argwhere(band)
        if starts.size == 0:
            return None
        rel = starts - centre
        behind = -(rel @ u) - 2.0 * np.abs(rel @ np.array([-u[1], u[0]]))
        r, c = starts[np.argsort(-behind, kind="stable")[stuck % self.tries_per_target
                                                         % len(starts)]]
        aim = centre - (r, c)                               # through the object's centre
        return Action(PUSH, (int(r), int(c)), int(direction_index(np.arctan2(aim[0], aim[1]))))
