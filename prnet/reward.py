"""PR-Net as the policy's push reward: +0.5 for separation, -0.5 for aggregation (paper eq. 8).

:class:`PushReward` scores pairs of state maps with one PR-Net checkpoint, or with several whose
probabilities it averages, optionally averaged over the maps' flips too, on a deliberate number
of torch threads (:data:`SMALL_BATCH`). What each option costs and buys is measured in
docs/prnet.md ("Surer rewards") and docs/benchmarks.md ("PR-Net training and reward"). A
checkpoint with the dS head (``PRNetConfig.delta_weight``) also gives its predicted change of
the separation score, ``Reward.delta``, for rewards shaped by how much a push separates; the
reward itself stays the paper's.
"""
from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass
from typing import Iterator, Sequence

import numpy as np
import torch
from torch import nn
from torch.fx.experimental.optimization import fuse

from prnet.checkpoint import default_device, load_model
from prnet.model import DECISION_THRESHOLD, frame, map_channels, prepare
from prnet.reward_values import AGGREGATION_REWARD, SEPARATION_REWARD
from prnet.shipped import shipped_checkpoint

# With threads=None, PushReward scores a batch of at most this many pairs on one torch thread
# (the policy's one pair per step, or a step's 16 candidates), and a larger batch on torch's own
# setting. A small batch on two threads waits at every operator for a thread whose core another
# process holds, and a busy machine costs it far more than it costs one thread
# (docs/experiments/reward-threads.md measures both).
SMALL_BATCH = 32
# Flip test-time augmentation: the pair seen as is and flipped horizontally, vertically and
# both, the same flip for its two maps, as training flips them (prnet.data.augment, paper
# section IV-A); a flip keeps the label.
FLIPS = ((), (-1,), (-2,), (-1, -2))


@dataclass(frozen=True)
class Reward:
    reward: np.ndarray       # (B,) +0.5 / -0.5
    probability: np.ndarray  # (B,) P(separation)
    # (B,) float32, the predicted change of the separation score S_after - S_before (in [-1, 1]
    # for CHID's S, not clipped), of the checkpoints with the dS head averaged; None when none
    # has one (the shipped model, PRNetConfig.delta_weight = 0)
    delta: np.ndarray | None = None


class LogitsAndDelta(nn.Module):
    """A PR-Net with the dS head as one module whose forward is
    :meth:`prnet.model.PRNet.forward_delta`, (logits, predicted dS): what torch.fx traces, and
    so folds, for the reward."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, before: torch.Tensor, after: torch.Tensor):
        return self.model.forward_delta(before, after)


@contextlib.contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """Run the block on ``n`` torch intra-op threads (None: as set), then restore the setting."""
    before = torch.get_num_threads()
    if n is None or n == before:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


class PushReward:
    """Score pushes from their state maps with a trained PR-Net checkpoint; with none, the
    weights that ship with the package (:func:`prnet.shipped.shipped_checkpoint`).

    ``reward(before, after)`` takes depth-state-maps (heights above the table in meters), one pair
    as (H, W) arrays or a batch as (B, H, W) / (B, 1, H, W), numpy or torch. A model with the
    color input (``PRNetConfig.color``) also needs ``before_color`` and ``after_color``, the
    color-state-maps as (H, W, 3) or (B, H, W, 3) uint8 RGB; a depth-only model ignores them.

    ``checkpoint`` may also be a sequence of checkpoints: P(separation) is then the mean of
    their probabilities (each model frames and normalises the maps as it was trained to).
    ``flips=True`` averages each model's P over the pair and its three flips (:data:`FLIPS`),
    in one batch four times as large. ``threads``: the torch threads while scoring; None, one
    thread for batches of at most :data:`SMALL_BATCH` pairs and torch's setting above. The
    process's setting is restored after each call.

    The call's :class:`Reward` holds ``reward`` (+-0.5, paper eq. 8), ``probability`` and
    ``delta``: the predicted dS = S_after - S_before per pair of the checkpoints with the dS head
    (``PRNetConfig.delta_weight`` > 0), averaged over them (and over the flips with ``flips``),
    or None when no checkpoint has one.
    """

    def __init__(self, checkpoint: str | os.PathLike | Sequence[str | os.PathLike] | None = None,
                 device: str | torch.device | None = None, threads: int | None = None,
                 flips: bool = False):
        if threads is not None and threads < 1:
            raise ValueError(f"threads must be at least 1 (or None), got {threads}")
        paths = ([checkpoint] if checkpoint is None or isinstance(checkpoint, (str, os.PathLike))
                 else list(checkpoint))
        if not paths:
            raise ValueError("PushReward needs a checkpoint, a list of them, or None")
        paths = [shipped_checkpoint() if p is None else p for p in paths]
        self.checkpoints = tuple(paths)
        self.checkpoint = paths[0]
        self.device = torch.device(device or default_device())
        self.threads, self.flips = threads, flips
        self.models = [load_model(p, self.device) for p in paths]
        self.model = self.models[0]
        # For scoring only: every Conv-BN pair of the eval-mode model folded into one
        # convolution (torch.fx's fuse). The CPU presets' model scores 16 pairs about 1.4x
        # faster so; P(separation) moves by float32 rounding (on 2,000 test pairs at most
        # 4.5e-4, one decision of the 2,000 changed, and closer to the float64 model than the
        # unfolded one: docs/benchmarks.md, "PR-Net training and reward"). A model with the
        # dS head is folded as LogitsAndDelta, which gives its prediction in the same pass.
        self.nets = [fuse(LogitsAndDelta(m) if m.config.delta_head else m) for m in self.models]
        self.net = self.nets[0]

    @staticmethod
    def _batch(x) -> torch.Tensor:
        t = torch.as_tensor(np.ascontiguousarray(x, np.float32) if not torch.is_tensor(x) else x,
                            dtype=torch.float32)
        if t.ndim == 2:
            t = t[None, None]
        elif t.ndim == 3:
            t = t[:, None]
        if t.ndim != 4 or t.shape[1] != 1:
            raise ValueError(f"expected depth maps (H, W), (B, H, W) or (B, 1, H, W), got {tuple(t.shape)}")
        return t

    @staticmethod
    def _color(x, depth: torch.Tensor) -> torch.Tensor:
        """(H, W, 3) or (B, H, W, 3) uint8 RGB -> (B, 3, H, W) in [0, 1], shaped like ``depth``."""
        t = torch.as_tensor(np.ascontiguousarray(x) if not torch.is_tensor(x) else x)
        t = t[None] if t.ndim == 3 else t
        if t.ndim != 4 or t.shape[-1] != 3 or t.shape[:3] != (depth.shape[0], *depth.shape[2:]):
            raise ValueError(f"expected color maps (H, W, 3) or (B, H, W, 3) matching the depth "
                             f"maps {tuple(depth.shape)}, got {tuple(t.shape)}")
        return t.permute(0, 3, 1, 2).float() / 255.0

    def _maps(self, depth, color, with_color: bool) -> torch.Tensor:
        d = self._batch(depth)
        if not with_color:
            return d.to(self.device)
        if color is None:
            raise ValueError("this PR-Net uses the color input: pass before_color and after_color")
        return torch.cat([d, self._color(color, d)], dim=1).to(self.device)

    def threads_for(self, pairs: int) -> int | None:
        """The torch threads of a call that scores ``pairs`` pairs (None: torch's setting)."""
        if self.threads is not None:
            return self.threads
        return 1 if pairs <= SMALL_BATCH else None

    def _model_scores(self, model, net, before: torch.Tensor, after: torch.Tensor):
        """((B,) P(separation), (B,) predicted dS or None) of one model for (B, M, H, W) state
        maps, its channels taken."""
        cfg = model.config
        channels = map_channels(cfg)
        b, a = frame(before[:, :channels], after[:, :channels], cfg)
        b, a = prepare(b, cfg), prepare(a, cfg)
        if self.flips:      # the flipped copies in one batch: (4 B, C, S, S)
            b = torch.cat([b.flip(d) if d else b for d in FLIPS])
            a = torch.cat([a.flip(d) if d else a for d in FLIPS])
        logits, delta = net(b, a) if cfg.delta_head else (net(b, a), None)
        copies = len(FLIPS) if self.flips else 1
        p = torch.softmax(logits.float(), dim=1)[:, 1].view(copies, -1).mean(0)
        return p, None if delta is None else delta.float().view(copies, -1).mean(0)

    @torch.inference_mode()
    def score_maps(self, before: torch.Tensor, after: torch.Tensor):
        """((B,) P(separation), (B,) predicted dS or None) of (B, M, H, W) state maps as
        :func:`prnet.model.prepare` takes them (channel 0 the heights in meters; with a colour
        model channels 1-3 its RGB in [0, 1]): P averaged over the models, dS over those with
        the dS head (None when none has it), both over the flips with ``flips``."""
        if before.shape != after.shape:
            raise ValueError(f"before {tuple(before.shape)} and after {tuple(after.shape)} differ")
        before, after = before.to(self.device), after.to(self.device)
        with torch_threads(self.threads_for(before.shape[0])):
            scores = [self._model_scores(m, n, before, after)
                      for m, n in zip(self.models, self.nets)]
        deltas = [d for _, d in scores if d is not None]
        return (torch.stack([p for p, _ in scores]).mean(0),
                torch.stack(deltas).mean(0) if deltas else None)

    def probability_of_maps(self, before: torch.Tensor, after: torch.Tensor) -> torch.Tensor:
        """(B,) P(separation) of (B, M, H, W) state maps, as :meth:`score_maps`."""
        return self.score_maps(before, after)[0]

    def _scores(self, before, after, before_color, after_color):
        color = any(m.config.color for m in self.models)
        b = self._maps(before, before_color, color)
        a = self._maps(after, after_color, color)
        return self.score_maps(b, a)

    def probability(self, before, after, before_color=None, after_color=None) -> np.ndarray:
        return self._scores(before, after, before_color, after_color)[0].cpu().numpy()

    def __call__(self, before, after, before_color=None, after_color=None) -> Reward:
        p, delta = self._scores(before, after, before_color, after_color)
        p = p.cpu().numpy()
        return Reward(np.where(p >= DECISION_THRESHOLD, SEPARATION_REWARD, AGGREGATION_REWARD), p,
                      None if delta is None else delta.cpu().numpy())
