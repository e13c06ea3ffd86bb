"""Rewards for pushing and grasping (paper section III-C) and the change detection they need.

Push reward (docs/paper-notes.md "Rewards and DQN"): -0.1 when no change is detected, -5 (and
the episode ends) when an object left the workspace, otherwise a judgement of separation (+0.5)
or aggregation (-0.5) from one of the push-reward functions registered in :data:`PUSH_REWARDS`:

* ``prnet`` (the default, as the paper): PR-Net on the state maps before and after (paper
  eq. 8), :class:`prnet.PushReward`, from a checkpoint or the weights that ship with the package
  (torch is imported only when this one is made);
* ``ground_truth``: the simulator's separation scores through :func:`chid.separation.push_label`;
* ``ring``: a proxy read from the simulator's segmentation (privileged): the occupancy by other
  objects of a ring around the pushed object; it is not [16]'s reward (that is ``local``, below);
* ``final``: the paper's Model 1 (Fig. 9, section IV-D): +0.5 only for the push that leaves the
  scene separated (S reaches 1), 0 for any other change.

Grasp reward, paper eq. (9): r_g = G - lambda * dTheta, G = 1.5 on success else 0.
Depth-state-maps are (S, S) heights in meters above the table; seg maps as :mod:`chid.maps`.
The ground-truth and ring rewards read the environment's :class:`chid.config.LabelConfig` (its
margin; its clearance cap, in pixels of the environment's workspace, is the ring's width).

The local reward of Yang et al. [16] (paper sections I, II and IV-C: "the maximum Q value of local
area around the push point before and after the pushing action") needs a Q network, so it is no
entry of :data:`PUSH_REWARDS`: :func:`local_q_reward` judges two Q stacks, and ``policy-train
--reward local`` computes them with the Action-PNet it is training
(:meth:`policy.learning.trainer.Trainer.local_push_reward`).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from chid.config import LabelConfig
from chid.separation import push_label
from chid.workspace import Workspace
from policy.task.masks import to_pixels, within
from prnet.reward_values import AGGREGATION_REWARD, SEPARATION_REWARD

PUSH_REWARD_NAMES = ("prnet", "ground_truth", "ring", "final")   # the keys of PUSH_REWARDS below
# RewardConfig.push may also name [16]'s "local", which the environment gets as a function built
# with a Q network (policy-train --reward local), never from the registry.
PUSH_REWARD_SOURCES = PUSH_REWARD_NAMES + ("local",)


@dataclass(frozen=True)
class RewardConfig:
    push: str = "prnet"               # the paper's; PUSH_REWARD_SOURCES lists the others
    no_change: float = -0.1
    push_out: float = -5.0
    grasp_success: float = 1.5        # G of eq. (9)
    angle_weight: float = 0.02        # lambda of eq. (9), per degree
    # Change detection: a step changed the scene when more than change_area / resolution^2
    # pixels changed height by change_band. The release counts 580 px at 0.0035 m/px (71 cm^2),
    # more than the footprint of 26 of chid's 30 kinds: a juice box pushed 42 px changed 446 px,
    # lifting one small object 153 px, read as "no change". Measured on 8 random and heuristic
    # episodes of 5 objects (policy.task.env, seed 1): pushes that moved nothing changed 0-23 px,
    # nudges of under 2.2 mm 13-59 px, pushes moving an object >= 3.8 cm 317-2148 px, lifts of
    # one object 153-1038 px. 8 cm^2 (65 px at 0.0035 m/px) lies above the nudges and below the
    # smallest footprint (a salt shaker at -10% size, 11 cm^2 = 100 px).
    change_area: float = 0.0008       # m^2
    change_band: tuple[float, float] = (0.02, 0.3)   # m: the released band
    # ring: the ring between the object and its dilation by ring_px() (chid's clearance cap,
    # 2 cm = 6 px); the push separates when the ring's occupancy by other objects falls by this.
    ring_margin: float = 0.05
    # local ([16]): the push separates when the largest Q within local_radius_px() of the push
    # point rose by more than this. The paper gives no threshold: any rise.
    local_q_margin: float = 0.0

    def __post_init__(self):
        if self.push not in PUSH_REWARD_SOURCES:
            raise ValueError(f"unknown push reward {self.push!r}; "
                             f"choose from {PUSH_REWARD_SOURCES}")
        if self.change_area < 0 or not 0 <= self.change_band[0] < self.change_band[1]:
            raise ValueError("need change_area >= 0 and 0 <= change band low < high")


def change_pixels(config: RewardConfig, workspace: Workspace) -> float:
    """The change threshold in pixels of ``workspace``'s maps: ``change_area`` / resolution^2."""
    return config.change_area / workspace.resolution ** 2


def scene_changed(before: np.ndarray, after: np.ndarray, config: RewardConfig = RewardConfig(),
                  workspace: Workspace = Workspace()) -> bool:
    """Change detection on two depth-state-maps (m) of ``workspace``: more than
    :func:`change_pixels` pixels whose height changed by ``change_band``."""
    diff = np.abs(np.asarray(after, float) - np.asarray(before, float))
    lo, hi = config.change_band
    return int(np.count_nonzero((diff >= lo) & (diff <= hi))) > change_pixels(config, workspace)


def angle_difference(gripper_deg: float, object_deg: float) -> float:
    """dTheta of eq. (9) in degrees, [0, 90]: headings that differ by 180 deg are the same jaw."""
    d = abs(float(gripper_deg) - float(object_deg)) % 180.0
    return min(d, 180.0 - d)


def grasp_reward(success: bool, dtheta_deg: float, config: RewardConfig = RewardConfig()) -> float:
    """Eq. (9): G - lambda * dTheta, G = ``grasp_success`` on success, else 0."""
    return (config.grasp_success if success else 0.0) - config.angle_weight * float(dtheta_deg)


# --- push reward functions: (before, after, action, pushed, config, label, workspace) -> +/-0.5 ---
# before/after are :class:`policy.task.env.Observation`; action is the executed push
# (:class:`policy.task.actions.Action`); pushed is the index of the object the push started beside (None
# when the push met no object); label and workspace are the environment's.

def ground_truth_reward(before, after, action, pushed, config: RewardConfig, label: LabelConfig,
                        workspace: Workspace) -> float:
    """The simulator's judgement: chid's label rule on the separation scores S before and after."""
    separated = push_label(before.score, after.score, after.out, label.margin)
    return SEPARATION_REWARD if separated else AGGREGATION_REWARD


def ring_px(label: LabelConfig, workspace: Workspace) -> int:
    """Width in pixels of the ring around an object in which neighbours crowd it: chid's clearance
    cap, the room a finger needs (2 cm = 6 px at the defaults)."""
    return to_pixels(label.clearance_cap, workspace)


def ring_occupancy(seg: np.ndarray, obj: int, ring_px: int) -> float:
    """Fraction of the ring of width ``ring_px`` around object ``obj`` (0-based; seg id obj + 1)
    covered by other objects; 0 for an object not on the map."""
    own = (seg == obj + 1).astype(np.uint8)
    if not own.any():
        return 0.0
    k = 2 * ring_px + 1
    ring = (cv2.dilate(own, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))) > 0) & (own == 0)
    return float(np.count_nonzero(ring & (seg > 0)) / max(1, np.count_nonzero(ring)))


def ring_reward(before, after, action, pushed, config: RewardConfig, label: LabelConfig,
                workspace: Workspace) -> float:
    """A segmentation proxy (privileged: it reads the simulator's instance segmentation): +0.5
    when the ring around the pushed object lost more than ``ring_margin`` of its occupancy by
    other objects, else -0.5."""
    if pushed is None:
        return AGGREGATION_REWARD
    ring = ring_px(label, workspace)
    drop = ring_occupancy(before.seg, pushed, ring) - ring_occupancy(after.seg, pushed, ring)
    return SEPARATION_REWARD if drop > config.ring_margin else AGGREGATION_REWARD


def final_reward(before, after, action, pushed, config: RewardConfig, label: LabelConfig,
                 workspace: Workspace) -> float:
    """The paper's Model 1: a reward only when the separation is done: +0.5 for the push that
    makes every clearance reach chid's cap (S = 1, :attr:`policy.task.env.EnvConfig.separated_score`),
    0 for any other change (no judgement of the pushes before it)."""
    done = after.score >= 1.0 - 1e-9 and before.score < 1.0 - 1e-9
    return SEPARATION_REWARD if done else 0.0


# --- the local reward of [16]: the change of the largest Q near the push point --------------------

def local_radius_px(push_length: float, workspace: Workspace) -> int:
    """The radius of [16]'s "local area around the push point" in pixels of ``workspace``: the
    push's length (m; chid's :attr:`chid.config.PushConfig.length`, 15 cm = 43 px), the farthest
    the pusher reaches from its start. The paper gives no size."""
    return to_pixels(push_length, workspace)


def local_max_q(q_maps: np.ndarray, pixel, radius_px: int) -> float:
    """The largest Q over every heading and every pixel within ``radius_px`` (Euclidean) of
    ``pixel`` (row, col). q_maps: (R, S, S) Q values of one state (:func:`policy.nets.qnet.q_maps`)."""
    q = np.asarray(q_maps)
    near = within(q.shape[1:], (int(pixel[0]), int(pixel[1])), radius_px)
    if not near.any():
        raise ValueError(f"pixel {tuple(pixel)} is not within {radius_px} px of a "
                         f"{q.shape[1]} x {q.shape[2]} map")
    return float(q[:, near].max())


def local_q_reward(q_before: np.ndarray, q_after: np.ndarray, pixel, radius_px: int,
                   config: RewardConfig = RewardConfig()) -> float:
    """[16]'s judgement of a push from ``pixel`` (row, col): +0.5 when the largest Q within
    ``radius_px`` of it (:func:`local_max_q`, over all headings) rose by more than
    ``config.local_q_margin`` from the state before the push (``q_before``, (R, S, S)) to the
    state after it (``q_after``), else -0.5. Push-outs and pushes without change are
    :func:`push_reward`'s, as for every push reward."""
    rise = local_max_q(q_after, pixel, radius_px) - local_max_q(q_before, pixel, radius_px)
    return SEPARATION_REWARD if rise > config.local_q_margin else AGGREGATION_REWARD


class PRNetPushReward:
    """PR-Net's judgement of the state maps before and after (paper eq. 8), from a checkpoint
    (None: the shipped weights)."""

    def __init__(self, checkpoint=None, device: str = "cpu"):
        from prnet.reward import PushReward     # torch: only for this push reward

        self.net = PushReward(checkpoint, device)

    def __call__(self, before, after, action, pushed, config: RewardConfig, label: LabelConfig,
                 workspace: Workspace) -> float:
        return float(self.net(before.depth, after.depth, before.color, after.color).reward[0])


PUSH_REWARDS = {"prnet": PRNetPushReward, "ground_truth": ground_truth_reward, "ring": ring_reward,
                "final": final_reward}


def make_push_reward(name: str, checkpoint=None, device: str = "cpu"):
    """The push-reward function called ``name``; ``prnet`` reads ``checkpoint`` (None: the
    weights that ship with the package)."""
    if name == "local":
        raise ValueError("the local reward of [16] reads a Q network: policy-train --reward local "
                         "builds it from the Action-PNet it trains (policy.learning.trainer.Trainer)")
    if name not in PUSH_REWARDS:
        raise ValueError(f"unknown push reward {name!r}; choose from {PUSH_REWARD_NAMES}")
    if name == "prnet":
        return PRNetPushReward(checkpoint, device)
    return PUSH_REWARDS[name]


def push_reward(fn, before, after, changed: bool, action, pushed, config: RewardConfig,
                label: LabelConfig, workspace: Workspace) -> float:
    """The full push reward of the push ``action``: -5 on a push-out, -0.1 without change, else
    ``fn``'s +/-0.5."""
    if after.out:
        return config.push_out
    if not changed:
        return config.no_change
    return fn(before, after, action, pushed, config, label, workspace)
