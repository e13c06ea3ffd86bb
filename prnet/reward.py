"""PR-Net as the policy's push reward: +0.5 for separation, -0.5 for aggregation (paper eq. 8)."""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch
from torch.fx.experimental.optimization import fuse

from prnet.checkpoint import default_device, load_model
from prnet.model import DECISION_THRESHOLD, frame, prepare
from prnet.reward_values import AGGREGATION_REWARD, SEPARATION_REWARD
from prnet.shipped import shipped_checkpoint


@dataclass(frozen=True)
class Reward:
    reward: np.ndarray       # (B,) +0.5 / -0.5
    probability: np.ndarray  # (B,) P(separation)


class PushReward:
    """Score pushes from their state maps with a trained PR-Net checkpoint; with none, the
    weights that ship with the package (:func:`prnet.shipped.shipped_checkpoint`).

    ``reward(before, after)`` takes depth-state-maps (heights above the table in meters), one pair
    as (H, W) arrays or a batch as (B, H, W) / (B, 1, H, W), numpy or torch. A model with the
    color input (``PRNetConfig.color``) also needs ``before_color`` and ``after_color``, the
    color-state-maps as (H, W, 3) or (B, H, W, 3) uint8 RGB; a depth-only model ignores them.
    """

    def __init__(self, checkpoint: str | os.PathLike | None = None,
                 device: str | torch.device | None = None):
        self.checkpoint = checkpoint if checkpoint is not None else shipped_checkpoint()
        self.device = torch.device(device or default_device())
        self.model = load_model(self.checkpoint, self.device)
        # For scoring only: every Conv-BN pair of the eval-mode model folded into one
        # convolution (torch.fx's fuse). The CPU presets' model scores 16 pairs about 1.4x
        # faster so; P(separation) moves by float32 rounding (on 2,000 test pairs at most
        # 4.5e-4, one decision of the 2,000 changed, and closer to the float64 model than the
        # unfolded one: docs/benchmarks.md, "PR-Net training and reward").
        self.net = fuse(self.model)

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

    def _maps(self, depth, color) -> torch.Tensor:
        d = self._batch(depth)
        if not self.model.config.color:
            return d.to(self.device)
        if color is None:
            raise ValueError("this PR-Net uses the color input: pass before_color and after_color")
        return torch.cat([d, self._color(color, d)], dim=1).to(self.device)

    @torch.inference_mode()
    def probability(self, before, after, before_color=None, after_color=None) -> np.ndarray:
        b, a = self._maps(before, before_color), self._maps(after, after_color)
        if b.shape != a.shape:
            raise ValueError(f"before {tuple(b.shape)} and after {tuple(a.shape)} differ")
        cfg = self.model.config
        b, a = frame(b, a, cfg)
        logits = self.net(prepare(b, cfg), prepare(a, cfg))
        return torch.softmax(logits.float(), dim=1)[:, 1].cpu().numpy()

    def __call__(self, before, after, before_color=None, after_color=None) -> Reward:
        p = self.probability(before, after, before_color, after_color)
        return Reward(np.where(p >= DECISION_THRESHOLD, SEPARATION_REWARD, AGGREGATION_REWARD), p)
