"""PR-Net as the policy's push reward: +0.5 for separation, -0.5 for aggregation (paper eq. 8)."""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch

from prnet.checkpoint import default_device, load_model
from prnet.model import DECISION_THRESHOLD, prepare
from prnet.reward_values import AGGREGATION_REWARD, SEPARATION_REWARD


@dataclass(frozen=True)
class Reward:
    reward: np.ndarray       # (B,) +0.5 / -0.5
    probability: np.ndarray  # (B,) P(separation)


class PushReward:
    """Score pushes from their depth-state-maps with a trained PR-Net checkpoint.

    ``reward(before, after)`` takes heights above the table in meters, one pair as (H, W) arrays
    or a batch as (B, H, W) / (B, 1, H, W), numpy or torch.
    """

    def __init__(self, checkpoint: str | os.PathLike, device: str | torch.device | None = None):
        self.device = torch.device(device or default_device())
        self.model = load_model(checkpoint, self.device)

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

    @torch.inference_mode()
    def probability(self, before, after) -> np.ndarray:
        b, a = self._batch(before).to(self.device), self._batch(after).to(self.device)
        if b.shape != a.shape:
            raise ValueError(f"before {tuple(b.shape)} and after {tuple(a.shape)} differ")
        cfg = self.model.config
        logits = self.model(prepare(b, cfg), prepare(a, cfg))
        return torch.softmax(logits.float(), dim=1)[:, 1].cpu().numpy()

    def __call__(self, before, after) -> Reward:
        p = self.probability(before, after)
        return Reward(np.where(p >= DECISION_THRESHOLD, SEPARATION_REWARD, AGGREGATION_REWARD), p)
