"""SeparationNet: whether a scene is separated, judged from its color- and depth-state-maps; the
learned stop's second reading (not in the paper, docs/differences.md).

The paper's policy stops pushing when Action-PNet's Q "decreases to a low level" (section III-A;
:mod:`policy.learning.stop_fit`). For the nets trained here that Q overlaps between separated and unseparated
scenes (docs/policy.md, The learned stop), so the stop can read a net trained for the question
itself: p(s), the probability that every object of s has 2 cm of clearance, from the same state
maps the Q nets see (never the simulator's segmentation). The policy then declines a push when
p(s) reaches a threshold that :mod:`policy.learning.stop_fit` fits by replaying whole episodes, as it fits Q's.

Its training states are those the stop will judge: the policy's own greedy push episodes on
held-out difficult training scenes (training kinds, n in the run's range, scene indices from
:data:`policy.stop_config.SEPARATION_SCENES`: neither policy-train's scenes nor the stop
fit's), each pushed for the whole budget of 2n pushes (:func:`policy.learning.stop_episodes.stop_samples`),
labelled by the simulator's separation check. An episode's states go to training or validation
together; the epoch with the lowest validation loss is kept.

The net: conv-BN-ReLU stages over the 4 stacked channels (color, depth), then the global max and
mean of the last stage's features, then one linear logit. The max lets one close pair anywhere
decide; the 8 flips and quarter turns of the map (which keep a scene's separation) augment it.
With the contact head (``SeparationNetConfig.head = "contact"``) the last stage gives instead
a logit per cell of whether an object there is short of its 2 cm of room, trained beside the
scene's label on :func:`chid.separation.contact_map` of the simulator's segmentation (a
target, never an input), and the scene's logit is minus the largest cell's.

``policy-fit-stop --checkpoint RUN/last.pt --out RUN/stop.pt`` records those episodes, trains
the net (:mod:`policy.learning.separation_fit`), fits its threshold and embeds both in the
checkpoint it writes.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from torch import nn

from chid.config import from_dict, to_dict
from policy.stop_config import SEPARATION_SCENES, SeparationNetConfig


class SeparationNet(nn.Module):
    """(B, C, S, S) prepared maps (:func:`prepare`: C = 4, or 1 without colour) -> (B,) logits
    of "separated"; with the contact head, :meth:`contact_logits` gives the (B, s, s) cells'
    logits of "an object here is short of room", and the scene's logit is minus their max."""

    def __init__(self, config: SeparationNetConfig = SeparationNetConfig()):
        super().__init__()
        self.config = config
        layers, c_in = [], 4 if config.color else 1
        for i, (c, s) in enumerate(zip(config.channels, config.strides)):
            k = 5 if i == 0 else 3
            layers += [nn.Conv2d(c_in, c, k, stride=s, padding=k // 2, bias=False),
                       nn.BatchNorm2d(c), nn.ReLU(inplace=True)]
            c_in = c
        self.trunk = nn.Sequential(*layers)
        self.head = (nn.Conv2d(c_in, 1, 1) if config.head == "contact"
                     else nn.Linear(2 * c_in, 1))

    def contact_logits(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.trunk(x)).squeeze(1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.config.head == "contact":
            return -self.contact_logits(x).amax((1, 2))
        f = self.trunk(x)
        return self.head(torch.cat([f.amax((2, 3)), f.mean((2, 3))], 1)).squeeze(1)


def prepare(color: np.ndarray, depth: np.ndarray, config: SeparationNetConfig) -> torch.Tensor:
    """(B, S, S, 3) uint8 color-state-maps and (B, S, S) depth-state-maps (m above the table) ->
    (B, 4, s, s) float32 at ``config.input_size``: color c / 255 * 2 - 1, depth
    clip(h / depth_range_m, 0, 1) * 2 - 1 (both in [-1, 1]; the table is depth -1); without
    ``config.color``, (B, 1, s, s), the depth alone."""
    color, depth = np.asarray(color), np.asarray(depth, np.float32)
    size = config.input_size
    if color.shape[1] != size:
        import cv2
        color = np.stack([cv2.resize(c, (size, size), interpolation=cv2.INTER_AREA) for c in color])
        depth = np.stack([cv2.resize(d, (size, size), interpolation=cv2.INTER_AREA) for d in depth])
    d = torch.from_numpy(np.clip(depth / config.depth_range_m, 0, 1)).unsqueeze(1) * 2 - 1
    if not config.color:
        return d
    c = torch.from_numpy(color).permute(0, 3, 1, 2).float() / 127.5 - 1
    return torch.cat([c, d], 1)


class SeparationStop(NamedTuple):
    """The stop that reads SeparationNet: the policy declines a push once the mean of p(s) over
    the last ``window`` states of the push phase (:func:`windowed_mean`) reaches ``stop_p``."""
    net: SeparationNet
    stop_p: float
    window: int = 1


def windowed_mean(p: np.ndarray, window: int) -> np.ndarray:
    """At each state of an episode's (P,) values ``p``, the mean of that state's and the
    ``window`` - 1 before it (fewer at the start: the first state's own value)."""
    p = np.asarray(p, float)
    c = np.r_[0.0, np.cumsum(p)]
    end = np.arange(1, len(p) + 1)
    start = np.maximum(0, end - window)
    return (c[end] - c[start]) / (end - start)


@torch.no_grad()
def separated_probability(net: SeparationNet, color: np.ndarray, depth: np.ndarray,
                          batch: int = 64, views: int = 1) -> np.ndarray:
    """p(s) of each of the (B, ...) states (:func:`prepare`'s inputs), float64 (B,); with
    ``views`` = 8, the mean of p over the 8 flips and quarter turns of the maps (which keep a
    scene's separation, and which training draws from)."""
    if views not in (1, 8):
        raise ValueError(f"views must be 1 or 8, got {views}")
    net.eval()
    out = []
    for i in range(0, len(color), batch):
        x = prepare(color[i:i + batch], depth[i:i + batch], net.config)
        out.append(torch.stack([torch.sigmoid(net(_dihedral(x, k)))
                                for k in range(views)]).mean(0))
    return torch.cat(out).double().numpy() if out else np.zeros(0)


def _dihedral(x: torch.Tensor, k: int) -> torch.Tensor:
    """The k-th of the 8 flips and quarter turns of (B, C, S, S) maps."""
    x = torch.rot90(x, k % 4, (2, 3))
    return torch.flip(x, (3,)) if k >= 4 else x


def _color_augment(x: torch.Tensor, rng: np.random.Generator, gain: float) -> torch.Tensor:
    """Prepared maps (:func:`prepare`) with their R, G, B channels in a random order and each
    state's colour scaled by a random gain in [1 - gain, 1 + gain] (in [0, 1] colour units,
    clipped); depth untouched."""
    color = (x[:, list(rng.permutation(3))] + 1) / 2
    g = torch.from_numpy(rng.uniform(1 - gain, 1 + gain, size=(len(x), 1, 1, 1)).astype(np.float32))
    return torch.cat([(color * g).clamp(0, 1) * 2 - 1, x[:, 3:]], 1)


def _loss_and_hits(net, color, depth, labels, config):
    """Summed BCE and correct count of a batch (the net in eval mode)."""
    logits = net(prepare(color, depth, config))
    y = torch.from_numpy(labels.astype(np.float32))
    loss = nn.functional.binary_cross_entropy_with_logits(logits, y, reduction="sum")
    return float(loss), int(((logits > 0) == (y > 0.5)).sum())


def _contact_target(contact: np.ndarray, size: int) -> torch.Tensor:
    """(B, S, S) bool contact maps (:func:`chid.separation.contact_map`) -> (B, 1, size, size)
    float: a cell is 1 when any of its pixels is."""
    x = torch.from_numpy(np.ascontiguousarray(contact)).float().unsqueeze(1)
    return nn.functional.adaptive_max_pool2d(x, size)


def train_separation_net(color: np.ndarray, depth: np.ndarray, separated: np.ndarray,
                         episode: np.ndarray, config: SeparationNetConfig = SeparationNetConfig(),
                         seed: int = 0, progress: bool = True, contact: np.ndarray | None = None):
    """Train a :class:`SeparationNet` on states (color (N, S, S, 3) uint8, depth (N, S, S) m,
    separated (N,) bool) of the episodes ``episode`` (N,) ints, by Adam on the binary
    cross-entropy with a random flip or quarter turn per batch (and, with
    ``config.color_augment``, :func:`_color_augment`); a ``config.val_share`` of the episodes
    is held out. The contact head also learns ``contact`` ((N, S, S) bool, the dense target),
    at ``config.contact_weight``. Returns (the net at its best validation loss, in eval mode,
    and the history: one dict per epoch of train/validation loss and accuracy; the loss is the
    scene's BCE alone)."""
    from tqdm import tqdm

    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(SEPARATION_SCENES,)))
    torch.manual_seed(seed)
    episodes = np.unique(episode)
    held = rng.permutation(episodes)[:max(1, round(config.val_share * len(episodes)))]
    val = np.isin(episode, held)
    train_idx, val_idx = np.flatnonzero(~val), np.flatnonzero(val)
    if not len(train_idx) or not len(val_idx):
        raise ValueError(f"need states in both the training and validation episodes "
                         f"({len(episodes)} episodes)")
    separated = np.asarray(separated, bool)
    if (config.head == "contact") != (contact is not None):
        raise ValueError("the contact head trains on contact maps, and only it does")
    net = SeparationNet(config)
    opt = torch.optim.Adam(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    # the learning rate falls to 0 over the epochs (cosine): the last epochs' BatchNorm
    # statistics settle (at a constant rate the validation accuracy swung 0.66-0.96 by epoch)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(opt, config.epochs)
    history, best, best_loss = [], None, np.inf
    bar = tqdm(range(config.epochs), desc="SeparationNet", unit="epoch", disable=not progress)
    for epoch in bar:
        net.train()
        order = rng.permutation(train_idx)
        total = hits = 0.0
        for i in range(0, len(order), config.batch_size):
            b = np.sort(order[i:i + config.batch_size])
            k = int(rng.integers(8))
            x = _dihedral(prepare(color[b], depth[b], config), k)
            if config.color_augment:
                x = _color_augment(x, rng, config.color_gain)
            y = torch.from_numpy(separated[b].astype(np.float32))
            if contact is None:
                logits = net(x)
                loss = nn.functional.binary_cross_entropy_with_logits(logits, y)
                dense = 0.0
            else:
                cells = net.contact_logits(x)
                logits = -cells.amax((1, 2))
                loss = nn.functional.binary_cross_entropy_with_logits(logits, y)
                target = _dihedral(_contact_target(contact[b], cells.shape[-1]), k)[:, 0]
                dense = nn.functional.binary_cross_entropy_with_logits(cells, target)
            opt.zero_grad()
            (loss + config.contact_weight * dense).backward()
            opt.step()
            total += float(loss.detach()) * len(b)
            hits += int(((logits > 0) == (y > 0.5)).sum())
        schedule.step()
        net.eval()
        v_loss = v_hits = 0.0
        with torch.no_grad():
            for i in range(0, len(val_idx), 64):
                b = val_idx[i:i + 64]
                loss, h = _loss_and_hits(net, color[b], depth[b], separated[b], config)
                v_loss, v_hits = v_loss + loss, v_hits + h
        row = {"epoch": epoch + 1, "train_loss": total / len(train_idx),
               "train_accuracy": hits / len(train_idx), "val_loss": v_loss / len(val_idx),
               "val_accuracy": v_hits / len(val_idx)}
        history.append(row)
        if row["val_loss"] < best_loss:
            best_loss = row["val_loss"]
            best = {k: v.detach().clone() for k, v in net.state_dict().items()}
        bar.set_postfix(val_acc=f"{row['val_accuracy']:.3f}", val_loss=f"{row['val_loss']:.3f}")
    net.load_state_dict(best)
    return net.eval(), history


def separation_net_state(net: SeparationNet, **extra) -> dict:
    """The net's config and weights (and JSON-like ``extra``) as a plain dict, the entry a DQN
    checkpoint embeds (:mod:`policy.learning.stop_fit`); read back by :func:`separation_net_from_state`."""
    return {"config": to_dict(net.config), "weights": net.state_dict(), **extra}


def separation_net_from_state(state: dict, where: str) -> SeparationNet:
    """The net of a :func:`separation_net_state` dict, in eval mode; ValueError naming ``where``
    when it is damaged."""
    try:
        net = SeparationNet(from_dict(SeparationNetConfig, state["config"]))
        net.load_state_dict(state["weights"])
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise ValueError(f"{where}: damaged SeparationNet ({str(e).splitlines()[0]})") from None
    return net.eval()
