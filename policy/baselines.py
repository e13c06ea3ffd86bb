"""Policies behind one interface, and the reference rows a learned policy must beat.

A policy answers ``select(observation, kind)`` with an :class:`policy.actions.Action` of that type
("push" or "grasp"), or None when it will not act so (e.g. it sees nothing left to separate).
The evaluation asks for pushes, then grasps (:mod:`policy.evaluate`). :class:`QMapPolicy` is the
paper's decision rule, masked Q maps with PolicyNMS (eqs. 1-2): the DQN's Action-PNet/GNet only
have to supply ``q_maps``. The scripted baselines:

* ``grasp-only``: never pushes; grasps at the best masked grasp point (PolicyNMS's pi over every
  contour centre and all 16 jaw angles);
* ``random``: pushes from a random pixel of the push mask in a random direction, then grasps so;
* ``heuristic``: pushes the most crowded object away from the crowd's centre (but not towards
  the workspace's edge), then grasps so.
  It reads the simulator's instance segmentation (privileged, as a scripted reference may be).
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from chid.push import NUM_DIRECTIONS, direction_angle, direction_index, push_band_mask
from chid.workspace import Workspace
from policy.actions import GRASP, PUSH, Action, action_angle, grasp_angle
from policy.env import EnvConfig, Observation
from policy.grasp import opening_px
from policy.masks import (MaskConfig, contour_centres, grasp_mask, jaw_axis, object_mask,
                          push_edge_mask, push_mask, pusher_band_px, to_pixels, within)
from policy.nms import NMSConfig, nms_confidence, policy_nms
from policy.rewards import angle_difference, ring_occupancy, ring_px, scene_changed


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
        not change (the change detection, :func:`policy.rewards.scene_changed`; 0 after a change): an action that changed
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
        environment's gripper's (:func:`policy.grasp.opening_px`)."""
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

    def direction_mask(self, mask: np.ndarray, kind: str) -> np.ndarray:
        """The actions eq. (2) chooses from: for pushes (16, S, S), ``mask`` per direction less
        the pushes whose pusher would end within ``MaskConfig.push_edge_margin`` of the map's
        edge (:func:`policy.masks.push_edge_mask`), or ``mask`` itself when that leaves none;
        for grasps ``mask`` itself."""
        if kind != PUSH or self.masks.push_edge_margin <= 0:
            return mask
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
        allowed = self.direction_mask(mask, kind) if allowed is None else allowed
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
        allowed = self.untried(obs, kind, self.direction_mask(mask, kind))
        return self.taken(self.choose(obs, kind, self.q_maps(obs, kind), mask, allowed))


def best_grasp(obs: Observation, masks: MaskConfig, nms: NMSConfig, rank: int = 0,
               openings=None) -> Action | None:
    """The grasp with the most room for the fingers (largest pi_NMS) over every contour centre
    (the grasp mask's points) and the 16 jaw angles, ties going to the jaw closest to the blob's
    short axis (:func:`policy.masks.jaw_axis`; what eq. 9's angle term rewards); ``rank`` > 0
    takes the next best ones (cyclically); None on an empty table. ``openings``: a function of
    the object mask giving :func:`policy.nms.policy_nms`'s ``openings`` (:meth:`Policy.openings`);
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


class DQNPolicy(QMapPolicy):
    """Action-PNet and Action-GNet (:mod:`policy.qnet`) from a ``policy-train`` checkpoint (none:
    the package's shipped weights, :mod:`policy.shipped`), or given ``nets`` ({"push": QNet, "grasp": QNet}) and their ``config``
    (:class:`policy.dqn_config.TrainConfig`; the training loop acts through this class).

    The learned stop (section III-A): a push is declined (None) when the Q of the push eq. (2)
    chooses is below ``config.preset.dqn.stop_q`` (:mod:`policy.stop` fits it); or, for a
    checkpoint whose stop reads SeparationNet (``separation``: a
    :class:`policy.separation_net.SeparationStop` (net, stop_p, window), loaded from the
    checkpoint when not given; False: the Q threshold even so), when the mean of the net's p(s)
    that the scene is separated over the push phase's last ``window`` states reaches stop_p,
    before any Q is computed. With ``stop=False`` never (an
    evaluation whose push phase the simulator ends, ``EvalConfig.stop = "oracle"``, and the
    training loop's held-out evaluations, made before the threshold is fitted). PolicyNMS is
    on unless the run trained without it (``config.nms``).
    """

    name = "dqn"
    learned_stop = True

    def __init__(self, env: EnvConfig = EnvConfig(), workspace: Workspace = Workspace(),
                 nms: NMSConfig = NMSConfig(), checkpoint=None, nets=None, config=None,
                 stop: bool = True, separation=None):
        super().__init__(env, workspace, nms)
        from policy.checkpoint import load_nets, load_separation   # torch: learned policies only

        if nets is None:
            if checkpoint is None:
                from policy.shipped import shipped_checkpoint
                checkpoint = shipped_checkpoint()
            config, nets = load_nets(checkpoint)
            separation = load_separation(checkpoint) if separation is None else separation
        self.config, self.nets = config, nets
        self.use_nms = config.nms
        if stop and separation:
            from policy.separation_net import SeparationStop
            self.separation = SeparationStop(*separation)
        else:
            self.separation = None
        self.stop_q = (config.preset.dqn.stop_q if stop and self.separation is None
                       else -math.inf)
        self.angles = {k: action_angle(k, np.arange(NUM_DIRECTIONS)) for k in (PUSH, GRASP)}
        self.last_q_max = float("nan")     # the largest masked Q of the last select()
        self.last_q_action = float("nan")  # the Q of the action the last select() chose
        self.last_p_separated = float("nan")   # SeparationNet's p(s) in the last push select()
        self.p_separated = []                  # ... and in each push select() of this episode

    def reset(self, rng: np.random.Generator) -> None:
        super().reset(rng)
        self.p_separated = []

    def q_maps(self, obs: Observation, kind: str) -> np.ndarray:
        from policy.qnet import q_maps

        return q_maps(self.nets[kind], obs.color, obs.depth, self.angles[kind])

    def select(self, obs: Observation, kind: str) -> Action | None:
        mask = self.action_mask(obs, kind)
        if not mask.any():
            return None
        allowed = self.direction_mask(mask, kind)
        untried = self.untried(obs, kind, allowed)
        if kind == PUSH and self.separation is not None:
            from policy.separation_net import separated_probability, windowed_mean

            net, stop_p, window = self.separation
            self.last_p_separated = float(separated_probability(net, obs.color[None],
                                                                obs.depth[None])[0])
            self.p_separated.append(self.last_p_separated)
            if windowed_mean(self.p_separated, window)[-1] >= stop_p:   # as policy.stop fits it
                return None
        q = self.q_maps(obs, kind)
        self.last_q_max = float(q[np.broadcast_to(allowed, q.shape)].max())
        action = self.choose(obs, kind, q, mask, untried)
        self.last_q_action = float(q[action.direction, action.pixel[0], action.pixel[1]])
        if kind == PUSH and self.last_q_action < self.stop_q:
            return None
        return self.taken(action)


POLICIES = {p.name: p for p in (GraspOnly, RandomPusher, SeparationHeuristic)}   # scripted
LEARNED_POLICIES = {p.name: p for p in (DQNPolicy,)}     # built from a checkpoint
ALL_POLICIES = {**POLICIES, **LEARNED_POLICIES}


def make_policy(name: str, **kw) -> Policy:
    """The registered policy called ``name``, scripted or learned (``dqn`` takes
    ``checkpoint=PATH``, default the shipped weights)."""
    if name not in ALL_POLICIES:
        raise ValueError(f"unknown policy {name!r}; choose from {sorted(ALL_POLICIES)}")
    return ALL_POLICIES[name](**kw)
