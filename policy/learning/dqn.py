"""Deep Q-learning for Action-PNet and Action-GNet (paper section IV-A: DQN [33] with
prioritized experience replay [42], a target network synced every 200 steps, epsilon-greedy
exploration annealed from 0.4 to 0.1, gamma = 0.5, SGD).

Read top to bottom, as cleanrl's ``dqn.py``: seeding in one place, the exploration schedule, the
TD target (the target net's max, or Double DQN's value with ``DQNConfig.double``), the loss
on the executed pixel, one gradient step, the target sync. A training loop
does, per environment step t::

    rng = seed_everything(config.seed)                    # once
    act epsilon-greedily with epsilon(t, config) on eq. (2)'s masked, suppressed Q
    replay.add(...)
    batch = replay.sample(config.batch_size, rng, t)
    out = update(online, target, optimizer, to_tensors(batch, device), config, angles)
    replay.update_priorities(batch["index"], out["td_error"].cpu().numpy())
    sync_target(online, target, updates_done, config)

The paper's Non-RL pushing baseline (section IV-C) trains the same net supervised instead:
:func:`supervised_update` replaces :func:`update` for Action-PNet, a binary cross-entropy on the
executed pixel whose target says whether the push reward judged the push separating.

Shapes: B samples, R headings, (S, S) stored maps; an action is (rotation index k, row, col).
"""
from __future__ import annotations

import copy

import numpy as np
import torch
import torch.nn.functional as F

from policy.config import DQNConfig
from policy.nets.qnet import QNet


def seed_everything(seed: int) -> np.random.Generator:
    """Seed torch (every device) and return the numpy Generator for exploration and replay
    draws: the one place a DQN run is seeded."""
    torch.manual_seed(seed)
    return np.random.default_rng(seed)


def epsilon(step: int, config: DQNConfig) -> float:
    """The epsilon-greedy exploration rate at ``step``: linear from epsilon_start (0.4) to
    epsilon_end (0.1) over epsilon_steps, then constant."""
    frac = min(max(step, 0) / config.epsilon_steps, 1.0)
    return config.epsilon_start + frac * (config.epsilon_end - config.epsilon_start)


def td_target(reward: torch.Tensor, done: torch.Tensor, next_q_max: torch.Tensor,
              gamma: float) -> torch.Tensor:
    """The Bellman target of DQN [33]: y = r + gamma (1 - done) max_a' Q_target(s', a'); (B,)."""
    return reward + gamma * (1.0 - done.float()) * next_q_max


@torch.no_grad()
def next_q_max(target: QNet, next_color: torch.Tensor, next_depth: torch.Tensor, angles,
               next_mask: torch.Tensor | None = None) -> torch.Tensor:
    """(B,) max over headings and pixels of the target net's Q(s', .); with ``next_mask``
    ((B, S, S) bool, e.g. eq. (1)'s action mask M(s', kind)) only over its pixels, and 0 where a
    mask is empty."""
    q = target(next_color, next_depth, angles)                               # (B, R, S, S)
    if next_mask is None:
        return q.flatten(1).amax(dim=1)
    q = q.masked_fill(~next_mask[:, None], float("-inf")).flatten(1).amax(dim=1)
    return torch.where(torch.isfinite(q), q, torch.zeros_like(q))


def dqn_loss(q_maps: torch.Tensor, actions: torch.Tensor, targets: torch.Tensor,
             weights: torch.Tensor, huber_delta: float = 1.0):
    """Importance-weighted Huber loss on the executed pixel only.

    q_maps: (B, R, S, S) online Q; actions: (B, 3) long (k, row, col); targets, weights: (B,).
    Returns (scalar loss, (B,) TD errors y - Q(s, a), detached, for the replay priorities).
    Every other pixel and heading gets no gradient: only the executed action was observed.
    """
    q = q_maps[torch.arange(len(actions), device=q_maps.device),
               actions[:, 0], actions[:, 1], actions[:, 2]]
    per_sample = F.huber_loss(q, targets, reduction="none", delta=huber_delta)
    return (weights * per_sample).mean(), (targets - q).detach()


def executed_q(online: QNet, batch: dict, angles: torch.Tensor) -> torch.Tensor:
    """(B, 1, S, S) online Q of each sample's executed heading only. The loss reads one heading
    per sample, so only that rotation goes through the online net (as VPG does): R times less
    work than the full stack, the same gradient."""
    k = batch["action"][:, 0]
    return online(batch["color"], batch["depth"], angles[k][:, None])


@torch.no_grad()
def next_q_double(online: QNet, target: QNet, next_color: torch.Tensor, next_depth: torch.Tensor,
                  angles: torch.Tensor, next_mask: torch.Tensor | None = None) -> torch.Tensor:
    """(B,) Double DQN's value of s' [van Hasselt et al. 2016]: the target net's Q at the online
    net's masked argmax, Q_target(s', argmax_a' Q_online(s', a')), 0 where a mask is empty.

    The max of one net's noisy Q over some 10^5 pixels and headings is biased upwards, and the
    bias compounds through the bootstrap; choosing with one net and valuing with the other
    removes the bias of the choice. The online net's choice runs in eval mode (BatchNorm's
    running statistics, which it leaves unchanged) over all R headings; the target net then
    runs on the chosen heading of each sample only, so a target costs one rotation more than
    :func:`next_q_max`. With online = target it equals :func:`next_q_max`."""
    training = online.training
    q = online.eval()(next_color, next_depth, angles)                     # (B, R, S, S)
    online.train(training)
    if next_mask is not None:
        q = q.masked_fill(~next_mask[:, None], float("-inf"))
    flat = q.flatten(1)
    best = flat.argmax(dim=1)
    side = q.shape[-1]
    k, row, col = best // (side * side), (best // side) % side, best % side
    rows = torch.arange(len(best), device=q.device)
    value = target(next_color, next_depth, angles[k][:, None])[rows, 0, row, col]
    return torch.where(torch.isfinite(flat[rows, best]), value, torch.zeros_like(value))


def batch_target(online: QNet, target: QNet, batch: dict, config: DQNConfig,
                 angles: torch.Tensor) -> torch.Tensor:
    """(B,) TD targets y of a batch, the next state's value over its ``next_mask`` if present:
    the target net's max (DQN [33]) or, with ``config.double``, Double DQN's
    (:func:`next_q_double`)."""
    # A terminal transition's target is its reward: only the others' next states go through
    # the nets.
    live = ~batch["done"].bool()
    value = torch.zeros_like(batch["reward"])
    if live.any():
        mask = batch.get("next_mask")
        args = (batch["next_color"][live], batch["next_depth"][live], angles,
                None if mask is None else mask[live])
        value[live] = (next_q_double(online, target, *args) if config.double
                       else next_q_max(target, *args))
    return td_target(batch["reward"], batch["done"], value, config.gamma)


def update(online: QNet, target: QNet, optimizer: torch.optim.Optimizer, batch: dict,
           config: DQNConfig, angles) -> dict:
    """One gradient step on a replay batch (:func:`to_tensors` of
    :meth:`policy.learning.replay.PrioritizedReplay.sample`, optionally with a ``next_mask``).

    ``angles``: the (R,) headings of the net's action kind in rad (push: ``direction_angle``,
    grasp: the jaw headings). Returns ``loss`` (float) and ``td_error`` ((B,) tensor).
    """
    angles = torch.as_tensor(angles, dtype=torch.float32, device=batch["depth"].device)
    y = batch_target(online, target, batch, config, angles)
    q = executed_q(online, batch, angles)                                     # (B, 1, S, S)
    a = batch["action"]
    executed = torch.stack([torch.zeros_like(a[:, 0]), a[:, 1], a[:, 2]], 1)
    loss, td_error = dqn_loss(q, executed, y, batch["weight"], config.huber_delta)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    return {"loss": loss.item(), "td_error": td_error}


def separation_target(reward: torch.Tensor) -> torch.Tensor:
    """(B,) float 1 where a push's reward is positive (the push reward's +0.5: separating), else
    0 (aggregation -0.5, no change -0.1, push-out -5, and the final reward's 0)."""
    return (reward > 0).float()


def supervised_update(online: QNet, optimizer: torch.optim.Optimizer, batch: dict,
                      angles) -> dict:
    """One gradient step of the Non-RL pushing baseline on a replay batch: Action-PNet's output
    at the executed pixel and heading is a logit, trained by importance-weighted binary
    cross-entropy towards :func:`separation_target` (no target net, no gamma: the label of
    this push alone). Returns ``loss`` (float) and ``td_error``, the (B,) target minus the
    predicted probability, which the replay's priorities read as they read a TD error."""
    angles = torch.as_tensor(angles, dtype=torch.float32, device=batch["depth"].device)
    q = executed_q(online, batch, angles)                                     # (B, 1, S, S)
    a = batch["action"]
    logit = q[torch.arange(len(a), device=q.device), 0, a[:, 1], a[:, 2]]
    target = separation_target(batch["reward"])
    per_sample = F.binary_cross_entropy_with_logits(logit, target, reduction="none")
    loss = (batch["weight"] * per_sample).mean()
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    return {"loss": loss.item(), "td_error": (target - torch.sigmoid(logit)).detach()}


def sync_target(online: QNet, target: QNet, step: int, config: DQNConfig) -> bool:
    """Copy the online weights into the target net once every ``config.target_update`` gradient
    steps; ``step`` counts the updates done so far (1 after the first). True when it copied."""
    if step <= 0 or step % config.target_update:
        return False
    target.load_state_dict(online.state_dict())
    return True


def make_target(online: QNet) -> QNet:
    """The target network: a frozen copy of ``online`` in eval mode (BatchNorm's running
    statistics), never given to an optimizer."""
    target = copy.deepcopy(online).eval()
    target.requires_grad_(False)
    return target


def make_optimizer(net: QNet, config: DQNConfig) -> torch.optim.Optimizer:
    """The paper's SGD (fixed learning rate 1e-4, momentum 0.95, weight decay 2e-5), or Adam at
    ``config.lr`` with the same weight decay (``config.optimizer``)."""
    if config.optimizer == "adam":
        return torch.optim.Adam(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    return torch.optim.SGD(net.parameters(), lr=config.lr, momentum=config.momentum,
                           weight_decay=config.weight_decay)


def to_tensors(sample: dict, device: torch.device | str) -> dict:
    """A replay sample (numpy) as tensors on ``device``: actions long, done bool, maps as
    stored (color uint8, depth float m), the rest float32; ``index`` stays with the sample."""
    out = {}
    for name, value in sample.items():
        if name == "index":
            continue
        tensor = torch.as_tensor(value, device=device)
        out[name] = tensor.long() if name == "action" else tensor
    return out
