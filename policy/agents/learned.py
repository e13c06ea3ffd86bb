"""The learned agent: Action-PNet and Action-GNet of a ``policy-train`` checkpoint behind the
paper's decision rule (:class:`policy.agents.base.QMapPolicy`), with its learned stop."""
from __future__ import annotations

import math

import numpy as np

from chid.push import NUM_DIRECTIONS
from chid.workspace import Workspace
from policy.agents.base import QMapPolicy
from policy.nets.checkpoint import load_nets, load_separation, shipped_checkpoint
from policy.nets.qnet import q_maps
from policy.nets.separation_net import SeparationStop, separated_probability, windowed_mean
from policy.task.actions import GRASP, PUSH, Action, action_angle
from policy.task.env import EnvConfig, Observation
from policy.task.nms import NMSConfig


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
        if nets is None:
            if checkpoint is None:
                checkpoint = shipped_checkpoint()
            config, nets = load_nets(checkpoint)
            separation = load_separation(checkpoint) if separation is None else separation
        self.config, self.nets = config, nets
        self.use_nms = config.nms
        if stop and separation:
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
        return q_maps(self.nets[kind], obs.color, obs.depth, self.angles[kind])

    def select(self, obs: Observation, kind: str) -> Action | None:
        mask = self.action_mask(obs, kind)
        if not mask.any():
            return None
        allowed = self.direction_mask(mask, kind)
        untried = self.untried(obs, kind, allowed)
        if kind == PUSH and self.separation is not None:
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
