"""PR-Net as the policy's push reward: +0.5 for separation, -0.5 for aggregation (paper eq. 8).

:class:`PushReward` scores pairs of state maps with one PR-Net checkpoint, or with several whose
probabilities it averages, optionally averaged over the maps' flips too, on a deliberate number
of torch threads (:data:`SMALL_BATCH`). What each option costs and buys is measured in
docs/prnet.md ("Surer rewards") and docs/benchmarks.md ("PR-Net training and reward").
"""
from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass
from typing import Iterator, Sequence

import numpy as np
import torch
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
        # unfolded one: docs/benchmarks.md, "PR-Net training and reward").
        self.nets = [fuse(m) for m in self.models]
        self.net = self.nets[0]

    @staticmethod
    def _batch(x) -> torch.Tensor:
        t = torch.as_tensor(np.asarray(x, np.float32) if not torch.is_tensor(x) else x,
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
        t = torch.as_tensor(np.asarray(x) if not torch.is_tensor(x) else x)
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

    def _model_probability(self, model, net, before: torch.Tensor, after: torch.Tensor):
        """(B,) P(separation) of one model for (B, M, H, W) state maps, its channels taken."""
        cfg = model.config
        channels = map_channels(cfg)
        b, a = frame(before[:, :channels], after[:, :channels], cfg)
        b, a = prepare(b, cfg), prepare(a, cfg)
        if self.flips:      # the flipped copies in one batch: (4 B, C, S, S)
            b = torch.cat([b.flip(d) if d else b for d in FLIPS])
            a = torch.cat([a.flip(d) if d else a for d in FLIPS])
        p = torch.softmax(net(b, a).float(), dim=1)[:, 1]
        return p.view(len(FLIPS) if self.flips else 1, -1).mean(0)

    @torch.inference_mode()
    def probability_of_maps(self, before: torch.Tensor, after: torch.Tensor) -> torch.Tensor:
        """(B,) P(separation) of (B, M, H, W) state maps as :func:`prnet.model.prepare` takes
        them (channel 0 the heights in meters; with a colour model channels 1-3 its RGB in
        [0, 1]), averaged over the models and, with ``flips``, over the flips."""
        if before.shape != after.shape:
            raise ValueError(f"before {tuple(before.shape)} and after {tuple(after.shape)} differ")
        before, after = before.to(self.device), after.to(self.device)
        with torch_threads(self.threads_for(before.shape[0])):
            p = [self._model_probability(m, n, before, after)
                 for m, n in zip(self.models, self.nets)]
        return torch.stack(p).mean(0)

    def probability(self, before, after, before_color=None, after_color=None) -> np.ndarray:
        color = any(m.config.color for m in self.models)
        b = self._maps(before, before_color, color)
        a = self._maps(after, after_color, color)
        return self.probability_of_maps(b, a).cpu().numpy()

    def __call__(self, before, after, before_color=None, after_color=None) -> Reward:
        p = self.probability(before, after, before_color, after_color)
        return Reward(np.where(p >= DECISION_THRESHOLD, SEPARATION_REWARD, AGGREGATION_REWARD), p)
