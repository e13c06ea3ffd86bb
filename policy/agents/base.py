"""The interface every agent implements, and the paper's decision rule over Q maps.

A policy answers ``select(observation, kind)`` with an :class:`policy.task.actions.Action` of that
type ("push" or "grasp"), or None when it will not act so (e.g. it sees nothing left to separate).
The evaluation asks for pushes, then grasps (:mod:`policy.evaluation.protocol`).
:class:`QMapPolicy` is the paper's decision rule, masked Q maps with PolicyNMS (eqs. 1-2): a
learned agent only has to supply ``q_maps`` (:mod:`policy.agents.learned`). :func:`best_grasp` is
the scripted agents' grasp (:mod:`policy.agents.scripted`).
"""
from __future__ import annotations

import cv2
import numpy as np

from chid.config import PhysicsConfig
from chid.push import NUM_DIRECTIONS
from chid.workspace import Workspace
from policy.task.actions import GRASP, PUSH, Action, grasp_angle
from policy.task.env import EnvConfig, Observation
from policy.task.grasp import opening_px
from policy.task.masks import (MaskConfig, contour_centres, grasp_mask, jaw_axis, object_mask,
                               push_corridor_mask, push_edge_mask, push_mask, within)
from policy.task.nms import NMSConfig, nms_confidence, policy_nms
from policy.task.rewards import angle_difference, scene_changed


class Policy:
    """The interface the evaluation calls; a DQN implements the same two methods.

    ``env`` and ``workspace`` are the environment's config and its simulation's workspace: the
    policy's masks, push band, change detection and pixel distances come from them."""

    name = "policy"
    learned_stop = False     # True: the policy decides when to stop pushing (policy-eval --stop)

    def __init__(self, env: EnvConfig = EnvConfig(), workspace: Workspace = Workspace(),
                 nms: NMSConfig = NMSConfig()):
        self.env, self.workspace, self.nms = env, workspace, nms
        self.masks = env.masks
        self.rng = np.random.default_rng(0)
        # the last scene asked about, the asks since it last changed, the actions taken since
        self._last, self.stuck, self.tried = None, 0, []

    def reset(self, rng: np.random.Generator) -> None:
        """Start an episode; every random choice of the policy draws from ``rng``."""
        self.rng = rng
        self._last, self.stuck, self.tried = None, 0, []

    def _seen(self, obs: Observation) -> int:
        """How many times in a row the policy has been asked about a scene that its last action did
        not change (the change detection, :func:`policy.task.rewards.scene_changed`; 0 after a change): an action that changed
        nothing should not simply be repeated."""
        same = (self._last is not None
                and not scene_changed(self._last, obs.depth, self.env.rewards, self.workspace))
        self.stuck, self._last = (self.stuck + 1 if same else 0), obs.depth
        return self.stuck

    def select(self, obs: Observation, kind: str) -> Action | None:
        raise NotImplementedError

    def openings(self, objects: np.ndarray):
        """PolicyNMS's finger placement on the object mask ``objects``: a function of (pixels
        (N, 2), grasp direction indices (N,)) -> (N,) planned jaw openings in pixels, the
        environment's gripper's (:func:`policy.task.grasp.opening_px`)."""
        return lambda pixels, directions: opening_px(objects, pixels, grasp_angle(directions),
                                                     self.workspace.resolution, self.env.grasp)


class QMapPolicy(Policy):
    """Eqs. (1)-(2): argmax over the dynamic mask of Q x pi_NMS. Subclasses give the Q maps.
    ``use_nms`` False takes the masked argmax of Q alone (the paper's Model 1).

    An action that changed nothing (the change detection of :meth:`Policy._seen`) leaves the
    state as it was, so the greedy choice would repeat it until the environment's no-change
    limit ends the episode. :meth:`select` therefore leaves out, until the scene changes, the
    actions already taken on it: each one's heading within ``retry_radius_m`` of its pixel (not
    in the paper; the scripted policies move on to their next candidate the same way)."""

    use_nms = True
    retry_radius_m = 0.02     # 2 cm: a pusher's width (1.6 cm half-diagonal) around a failed start

    def q_maps(self, obs: Observation, kind: str) -> np.ndarray:
        """(16, S, S) Q values of ``kind`` for each direction, in the state map's frame."""
        raise NotImplementedError

    def action_mask(self, obs: Observation, kind: str) -> np.ndarray:
        """M(s_t, kind) of eq. (1): (S, S) bool, where an action of ``kind`` may be taken."""
        return (push_mask(obs.depth, self.masks, self.env.push, workspace=self.workspace)
                if kind == PUSH else grasp_mask(obs.depth, self.masks))

    def direction_mask(self, mask: np.ndarray, kind: str, depth: np.ndarray | None = None
                       ) -> np.ndarray:
        """The actions eq. (2) chooses from: for pushes (16, S, S), ``mask`` per direction less
        the pushes the edge guard drops (``MaskConfig.edge_guard``: "corridor", those that
        would carry a blob of ``depth``'s object mask within ``MaskConfig.corridor_margin`` of
        the map's edge, :func:`policy.task.masks.push_corridor_mask`;
        "pusher", those whose pusher would end within ``MaskConfig.push_edge_margin`` of it,
        :func:`policy.task.masks.push_edge_mask`), or ``mask`` itself when that leaves none;
        for grasps ``mask`` itself."""
        guard = self.masks.edge_guard
        if kind != PUSH or guard == "off" or (guard == "pusher" and self.masks.push_edge_margin <= 0):
            return mask
        if guard == "corridor" and depth is not None:
            reach = float(np.hypot(*PhysicsConfig().pusher_half_extents[:2]))   # as push_mask's band
            allowed = push_corridor_mask(mask, object_mask(depth, self.masks), self.env.push.length,
                                         self.masks.corridor_margin, reach, self.workspace,
                                         self.masks.corridor_chain)
        else:
            allowed = push_edge_mask(mask, self.env.push.length, self.masks.push_edge_margin,
                                     self.workspace)
        return allowed if allowed.any() else mask

    def untried(self, obs: Observation, kind: str, allowed: np.ndarray) -> np.ndarray:
        """``allowed`` ((S, S) or (16, S, S)) less the actions of ``kind`` taken since ``obs``'s
        scene last changed: (16, S, S), each such action's heading cleared within
        ``retry_radius_m`` of its pixel; ``allowed`` itself when nothing was tried or when that
        would leave no action. Call once per decision: it updates the change count."""
        if self._seen(obs) == 0:
            self.tried = []
        tried = [a for a in self.tried if a.kind == kind]
        if not tried:
            return allowed
        shape = allowed.shape[-2:]
        left = np.broadcast_to(allowed, (NUM_DIRECTIONS, *shape)).copy()
        radius = self.retry_radius_m / self.workspace.resolution
        for a in tried:
            left[a.direction] &= ~within(shape, a.pixel, radius)
        return left if left.any() else allowed

    def taken(self, action: Action) -> Action:
        """Record ``action`` as tried on the current scene (:meth:`untried`); returns it."""
        self.tried = [*self.tried, action]
        return action

    def choose(self, obs: Observation, kind: str, q: np.ndarray, mask: np.ndarray,
               allowed: np.ndarray | None = None) -> Action:
        """Eq. (2) on Q maps ``q`` (16, S, S) over a non-empty ``mask`` ((S, S)), less the
        :meth:`direction_mask` exclusions (``allowed``: that mask, if already computed)."""
        allowed = self.direction_mask(mask, kind, obs.depth) if allowed is None else allowed
        if not self.use_nms:
            full = np.broadcast_to(allowed, q.shape)
            d, r, c = np.unravel_index(int(np.where(full, q, -np.inf).argmax()), q.shape)
            return Action(kind, (int(r), int(c)), int(d))
        objects = object_mask(obs.depth, self.masks)
        choice = policy_nms(kind, q, allowed, objects, self.nms, self.openings(objects))
        return Action(kind, choice.pixel, choice.direction)

    def select(self, obs: Observation, kind: str) -> Action | None:
        mask = self.action_mask(obs, kind)
        if not mask.any():
            return None
        allowed = self.untried(obs, kind, self.direction_mask(mask, kind, obs.depth))
        return self.taken(self.choose(obs, kind, self.q_maps(obs, kind), mask, allowed))


def best_grasp(obs: Observation, masks: MaskConfig, nms: NMSConfig, rank: int = 0,
               openings=None) -> Action | None:
    """The grasp with the most room for the fingers (largest pi_NMS) over every contour centre
    (the grasp mask's points) and the 16 jaw angles, ties going to the jaw closest to the blob's
    short axis (:func:`policy.task.masks.jaw_axis`; what eq. 9's angle term rewards); ``rank`` > 0
    takes the next best ones (cyclically); None on an empty table. ``openings``: a function of
    the object mask giving :func:`policy.task.nms.policy_nms`'s ``openings`` (:meth:`Policy.openings`);
    None: the fixed released finger boxes."""
    centres = np.rint(contour_centres(obs.depth, masks)).astype(int)
    if centres.size == 0:
        return None
    objects = object_mask(obs.depth, masks)
    open_px = None
    if openings is not None:
        dirs = np.tile(np.arange(NUM_DIRECTIONS), len(centres))
        open_px = openings(objects)(np.repeat(centres, NUM_DIRECTIONS, axis=0), dirs)
        open_px = open_px.reshape(len(centres), NUM_DIRECTIONS)
    pi = nms_confidence(GRASP, objects, centres, nms, openings=open_px)            # (k, 16)
    _, blobs = cv2.connectedComponents(objects.astype(np.uint8))
    jaw = np.degrees(grasp_angle(np.arange(NUM_DIRECTIONS)))
    dtheta = np.zeros_like(pi)
    for i, (r, c) in enumerate(centres):
        short = jaw_axis(blobs == blobs[r, c]) if blobs[r, c] else None
        if short is not None:
            dtheta[i] = [angle_difference(a, short) for a in jaw]
    order = np.lexsort((dtheta.ravel(), -pi.ravel()))
    k, d = np.unravel_index(int(order[rank % order.size]), pi.shape)
    return Action(GRASP, (int(centres[k, 0]), int(centres[k, 1])), int(d))
