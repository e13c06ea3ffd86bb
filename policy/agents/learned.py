"""The learned agent: Action-PNet and Action-GNet of a ``policy-train`` checkpoint behind the
paper's decision rule (:class:`policy.agents.base.QMapPolicy`), with its learned stop."""
from __future__ import annotations

import math

import numpy as np

from chid.push import NUM_DIRECTIONS
from chid.workspace import Workspace
from policy.agents.base import QMapPolicy
from policy.nets.checkpoint import (load_gap_stop, load_nets, load_separation, read_checkpoint,
                                   shipped_checkpoint)
from policy.nets.qnet import q_maps
from policy.nets.separation_net import SeparationStop, separated_probability, windowed_mean
from policy.task.actions import GRASP, PUSH, Action, action_angle
from policy.task.env import EnvConfig, Observation
from policy.task.gaps import GapConfig, read_gaps
from policy.task.nms import NMSConfig


class DQNPolicy(QMapPolicy):
    """Action-PNet and Action-GNet (:mod:`policy.nets.qnet`) from a ``policy-train`` checkpoint
    (none: the package's shipped weights, :func:`policy.nets.checkpoint.shipped_checkpoint`), or
    given ``nets`` ({"push": QNet, "grasp": QNet}) and their ``config``
    (:class:`policy.config.TrainConfig`; the training loop acts through this class).

    Its stop declines a push (None) once it judges the scene separated, in one of three ways:

    * ``gaps`` (a :class:`policy.task.gaps.GapConfig`, or True for its defaults; None: the
      checkpoint's, where it records one, :func:`policy.nets.checkpoint.load_gap_stop`; False:
      none): when the gaps read from the state maps give every object its clearance
      (:func:`policy.task.gaps.read_gaps`; docs/experiments/gap-stop.md), before any Q is
      computed;
    * else SeparationNet, for a checkpoint whose stop reads it (``separation``: a
      :class:`policy.nets.separation_net.SeparationStop` (net, stop_p, window), loaded from the
      checkpoint when not given; False: not even so): when the mean of the net's p(s) over the
      push phase's last ``window`` states reaches stop_p, before any Q is computed;
    * else the paper's (section III-A): when the Q of the push eq. (2) chooses is below
      ``config.preset.dqn.stop_q`` (``policy-fit-stop --stop q`` fits it).

    With ``stop=False`` never (an evaluation whose push phase the simulator ends,
    ``EvalConfig.stop = "oracle"``, and the training loop's held-out evaluations, made before
    the stop is fitted). PolicyNMS is on unless the run trained without it (``config.nms``).
    """

    name = "dqn"
    learned_stop = True

    def __init__(self, env: EnvConfig = EnvConfig(), workspace: Workspace = Workspace(),
                 nms: NMSConfig = NMSConfig(), checkpoint=None, nets=None, config=None,
                 stop: bool = True, separation=None, gaps: GapConfig | bool | None = None):
        super().__init__(env, workspace, nms)
        if nets is None:
            if checkpoint is None:
                checkpoint = shipped_checkpoint()
            state = read_checkpoint(checkpoint)                 # read once for all three
            config, nets = load_nets(checkpoint, state=state)
            if separation is None:
                separation = load_separation(checkpoint, state=state)
            gaps = load_gap_stop(checkpoint, state) if gaps is None else gaps
        self.config, self.nets = config, nets
        self.use_nms = config.nms
        self.gaps = (GapConfig() if gaps is True else gaps) if stop and gaps else None
        if stop and separation and self.gaps is None:
            self.separation = SeparationStop(*separation)
        else:
            self.separation = None
        self.stop_q = (config.preset.dqn.stop_q if stop and self.separation is None
                       and self.gaps is None else -math.inf)
        self.angles = {k: action_angle(k, np.arange(NUM_DIRECTIONS)) for k in (PUSH, GRASP)}
        self.last_q_max = float("nan")     # the largest masked Q of the last select()
        self.last_q_action = float("nan")  # the Q of the action the last select() chose
        self.last_p_separated = float("nan")   # SeparationNet's p(s) in the last push select()
        self.p_separated = []                  # ... and in each push select() of this episode
        self.last_gap = float("nan")       # the smallest gap (m) the gap stop read last

    def reset(self, rng: np.random.Generator) -> None:
        super().reset(rng)
        self.p_separated = []

    def q_maps(self, obs: Observation, kind: str) -> np.ndarray:
        return q_maps(self.nets[kind], obs.color, obs.depth, self.angles[kind])

    def select(self, obs: Observation, kind: str) -> Action | None:
        mask = self.action_mask(obs, kind)
        if not mask.any():
            return None
        allowed = self.direction_mask(mask, kind, obs.depth)
        untried = self.untried(obs, kind, allowed)
        if kind == PUSH and self.gaps is not None:
            reading = read_gaps(obs.color, obs.depth, self.gaps, self.workspace)
            self.last_gap = reading.min_gap
            if reading.separated:
                return None
        if kind == PUSH and self.separation is not None:
            net, stop_p, window = self.separation
            self.last_p_separated = float(separated_probability(net, obs.color[None],
                                                                obs.depth[None])[0])
            self.p_separated.append(self.last_p_separated)
            if windowed_mean(self.p_separated, window)[-1] >= stop_p:   # as policy-fit-stop fits it
                return None
        q = self.q_maps(obs, kind)
        self.last_q_max = float(q[np.broadcast_to(allowed, q.shape)].max())
        action = self.choose(obs, kind, q, mask, untried)
        self.last_q_action = float(q[action.direction, action.pixel[0], action.pixel[1]])
        if kind == PUSH and self.last_q_action < self.stop_q:
            return None
        return self.taken(action)
