"""PR-Net (paper section III-C): two trunks, fusion convolutions, three fully connected layers.

``PRNet(config)(before, after)`` takes two normalised (B, C, S, S) images (C = 3, or 1 for a
compact trunk with ``input_channels=1``) and returns (B, 2)
logits, class 1 = separation. :func:`prepare` turns depth-state-maps in meters into those
images with the fixed normalisation stored in every checkpoint. A model with the auxiliary
heads (``dense_head``, ``delta_weight``) also gives their outputs through
:meth:`PRNet.forward_heads`; its logits are the same.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import torch
from torch import nn

from prnet.backbones import get_backbone, norm_layer

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# P(separation) at or above this is class 1 (separation): the predicted class of every metric
# and the sign of the push reward (paper eq. 8).
DECISION_THRESHOLD = 0.5
# PRNetConfig.crop: a map pixel higher than this above the table (m) belongs to an object (in
# CHID the pixels above 5 mm have the bounding box of the segmentation maps' objects), and the
# windows' corners lie on a grid of this many map pixels, so that the dense targets, kept at 1/4
# of the map (prnet.data.TARGET_POOL), crop on whole pixels.
OBJECT_HEIGHT_M = 0.005
WINDOW_STEP = 4


@dataclass(frozen=True)
class PRNetConfig:
    """The architecture and input normalisation; defaults are the paper's model."""

    backbone: str = "vgg16"
    shared_trunk: bool = False             # the paper: two separate trunks
    # "late" (the paper): a trunk per map, features concatenated. "early": one trunk sees both
    # maps stacked as 6 channels, so fine changes between them are compared from the first
    # layer on; much cheaper, for the compact trunk only.
    fusion: str = "late"
    # "batch" (the paper) or "group" normalisation in the compact trunk and the fusion head.
    norm: str = "batch"
    input_size: int = 224
    head_channels: int = 512               # Conv1x1 2C -> 512, Conv3x3 512 -> 512
    fc: tuple[int, int] = (2048, 512)
    dropout: float = 0.5
    # Normalisation: x = clip(h / height_range_m, 0, 1) replicated to 3 channels, then
    # (x - mean) / std per channel. Lossless meters in, no 8-bit wrap-around
    # (docs/paper-notes.md).
    # input_channels = 1 (compact trunk only) keeps one channel, standardised with mean[0] and
    # std[0]: our trunk has no ImageNet weights to match, and the two copies cost time in every
    # step (docs/experiments/prnet-configurations.md).
    input_channels: int = 3
    height_range_m: float = 0.25
    mean: tuple[float, float, float] = IMAGENET_MEAN
    std: tuple[float, float, float] = IMAGENET_STD
    # Not in the paper, whose PR-Net sees depth only (section III-C): also the color-state-map of
    # each state, 3 more channels per map standardised with color_mean and color_std after
    # scaling to [0, 1]. Colour tells touching objects of similar height apart, which depth at
    # this resolution cannot (docs/prnet.md). Compact trunk only.
    color: bool = False
    color_mean: tuple[float, float, float] = IMAGENET_MEAN
    color_std: tuple[float, float, float] = IMAGENET_STD
    # Not in the paper (CPU presets): a head on the early-fused compact trunk's stride-4 features
    # that predicts each map's object occupancy and per-object clearance per pixel
    # (chid.separation.clearance_map), trained alongside the classifier (TrainConfig.dense_weight).
    # It only shapes the training; the logits, and so the reward, do not use it.
    dense_head: bool = False
    # Not in the paper, whose label is the only target: the weight of an auxiliary head's loss,
    # the mean squared error of its prediction of the pair's change of the separation score
    # dS = S_after - S_before (chid.PushPairs(delta=True)), added to the cross-entropy. The
    # head is one linear layer beside the classifier's last, on the same features; it exists
    # only when the weight is above 0 (a field of the model's config for that reason: the two
    # cannot disagree), and prnet.PushReward then gives its prediction as ``.delta``. 0 = no
    # head, the paper's model and the shipped one's.
    delta_weight: float = 0.0
    # Not in the paper, whose PR-Net sees the whole map (CPU presets): each pair is cut to a
    # square window of `crop` x `crop` map pixels around its objects, the same window for both
    # maps (object_windows), before the resize to input_size; 0 = the whole map. At 128 px the
    # whole 224 px map has 6.1 mm pixels, in which touching objects merge and a clearance of
    # 2 cm is 3 pixels; a window of 160, the CPU presets', gives 4.4 mm (docs/prnet.md).
    crop: int = 0
    # Not in the paper (compact trunk only): convolutions per stage of the compact trunk, the
    # first at stride 2 and the others at stride 1 (prnet.backbones._compact); 1 = five layers.
    compact_depth: int = 1

    def __post_init__(self):
        get_backbone(self.backbone)
        if self.fusion not in ("late", "early"):
            raise ValueError(f"fusion must be late or early, got {self.fusion!r}")
        if self.fusion == "early" and self.backbone != "compact":
            raise ValueError("early fusion needs the compact trunk")
        if self.norm != "batch" and self.backbone != "compact":
            raise ValueError("group normalisation needs the compact trunk (torchvision trunks "
                             "come with BatchNorm)")
        if self.input_channels not in (1, 3) or (self.input_channels == 1 and
                                                  self.backbone != "compact"):
            raise ValueError("input_channels is 3, or 1 with the compact trunk")
        if self.color and self.backbone != "compact":
            raise ValueError("the color input needs the compact trunk")
        if self.dense_head and self.fusion != "early":
            raise ValueError("the dense head needs the compact trunk with early fusion")
        norm_layer(1 if self.norm == "batch" else 4, self.norm)   # validates the name
        if self.input_size % 32 or self.input_size < 96:
            raise ValueError(f"input_size must be a multiple of 32 and >= 96, got {self.input_size}")
        if self.crop and (self.crop < self.input_size or self.crop % WINDOW_STEP):
            raise ValueError(f"crop must be 0 or a multiple of {WINDOW_STEP} no smaller than "
                             f"input_size ({self.input_size}), got {self.crop}")
        if self.compact_depth < 1 or (self.compact_depth > 1 and self.backbone != "compact"):
            raise ValueError(f"compact_depth is at least 1, and above 1 only for the compact "
                             f"trunk, got {self.compact_depth}")
        if not 0 <= self.dropout < 1 or self.height_range_m <= 0:
            raise ValueError("need 0 <= dropout < 1 and height_range_m > 0")
        if not self.delta_weight >= 0:      # also NaN
            raise ValueError(f"delta_weight must be at least 0, got {self.delta_weight}")

    @property
    def delta_head(self) -> bool:
        """Whether the model has the dS head (``delta_weight`` > 0)."""
        return self.delta_weight > 0


def map_channels(config: PRNetConfig) -> int:
    """Channels of one state as :func:`prepare` takes it: depth, then RGB with ``config.color``."""
    return 4 if config.color else 1


def input_channels(config: PRNetConfig) -> int:
    """Channels of one state as the network sees it (:func:`prepare`'s output)."""
    return config.input_channels + (3 if config.color else 0)


def prepare(maps: torch.Tensor, config: PRNetConfig) -> torch.Tensor:
    """(B, M, H, W) state maps -> (B, C, S, S) normalised network input, C =
    :func:`input_channels`. Channel 0 of ``maps`` is the depth-state-map (heights above the
    table in meters); with ``config.color`` channels 1-3 are the color-state-map's RGB in [0, 1]
    (M = :func:`map_channels`)."""
    if maps.shape[1] != map_channels(config):
        raise ValueError(f"PR-Net {'with' if config.color else 'without'} the color input takes "
                         f"{map_channels(config)} map channels, got {maps.shape[1]}")
    # heights clipped to [0, height_range_m] and scaled to [0, 1]; the resize is linear, so the
    # scaling and the normalisations run on the smaller map (the full-size ops cost more than
    # the network's first layers on a CPU)
    h, c = config.height_range_m, config.input_channels
    x = area_resize(maps[:, :1].clamp(0.0, h), config.input_size) / h
    mean = x.new_tensor(config.mean[:c]).view(1, c, 1, 1)
    std = x.new_tensor(config.std[:c]).view(1, c, 1, 1)
    depth = (x.expand(-1, c, -1, -1) - mean) / std
    if not config.color:
        return depth
    rgb = (area_resize(maps[:, 1:], config.input_size)
           - x.new_tensor(config.color_mean).view(1, 3, 1, 1)) \
        / x.new_tensor(config.color_std).view(1, 3, 1, 1)
    return torch.cat([depth, rgb], dim=1)


def object_windows(before: torch.Tensor, after: torch.Tensor,
                   config: PRNetConfig) -> torch.Tensor | None:
    """(B, 2) int64 (row, col) map pixels of the top-left corners of each pair's crop window
    (``config.crop``), or None where there is nothing to cut: no crop, or square maps already
    at the window's side (cut before) or at the input size (cut and resized before, as
    :class:`prnet.data.InMemoryBatches` keeps them).

    ``before`` and ``after`` are (B, M, H, W) state maps, channel 0 the heights above the table
    in meters. The window is centred on the bounding box of the pixels above
    :data:`OBJECT_HEIGHT_M` in either map (the map's centre when there are none), its corner
    moved onto the :data:`WINDOW_STEP` grid and into the map; objects reaching beyond a window
    of ``crop`` pixels are cut at its edges. The same window for (after, before): scoring the
    reversed pair sees the same pixels."""
    h, w = before.shape[-2:]
    side = config.crop
    if not side or (h == w and h in (side, config.input_size)):
        return None
    if min(h, w) < side:
        raise ValueError(f"maps of {h} x {w} px are smaller than the crop window of {side} px")
    corners = []
    for axis, n in ((-1, h), (-2, w)):     # the rows with an object's pixel, then the columns
        # (maxima along the axis, then the threshold: 4x faster than thresholding every pixel)
        hit = torch.maximum(before[:, 0].amax(axis), after[:, 0].amax(axis)) > OBJECT_HEIGHT_M
        idx = torch.arange(n, device=hit.device)
        first = torch.where(hit, idx, n).amin(1)
        last = torch.where(hit, idx, -1).amax(1)
        centre = torch.where(hit.any(1), (first + last + 1) / 2, n / 2)
        corner = (centre - side / 2).clamp(0, n - side)
        corners.append(torch.div(corner, WINDOW_STEP, rounding_mode="floor").long() * WINDOW_STEP)
    return torch.stack(corners, dim=1)


def crop_windows(x: torch.Tensor, corners: torch.Tensor, side: int) -> torch.Tensor:
    """(B, C, H, W) -> (B, C, side, side): item i's window with top-left corner ``corners[i]``
    (row, col)."""
    return torch.stack([m[:, r:r + side, c:c + side] for m, (r, c) in zip(x, corners.tolist())])


def frame(before: torch.Tensor, after: torch.Tensor,
          config: PRNetConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """A batch of (B, M, H, W) state-map pairs cut to their crop windows (:func:`object_windows`),
    or unchanged where the maps are taken whole; :func:`prepare` then resizes each map."""
    corners = object_windows(before, after, config)
    if corners is None:
        return before, after
    return crop_windows(before, corners, config.crop), crop_windows(after, corners, config.crop)


def area_resize(x: torch.Tensor, size: int) -> torch.Tensor:
    """(..., H, W) maps -> (..., size, size), each output pixel the mean of its window of input
    pixels: ``F.interpolate(x, mode="area")`` (adaptive average pooling, whose window i spans
    input pixels floor(i H / size) to ceil((i + 1) H / size)) to float rounding. With g =
    gcd(H, size), the windows fall in g groups of H / g inputs each (224 -> 128 px: 32 groups of
    7 inputs for 4 outputs), so each axis is one small matrix product per group: on a CPU about
    2x faster than two full products and 5x faster than ``F.interpolate``
    (docs/benchmarks.md). ``x`` unchanged at that size already."""
    h, w = x.shape[-2:]
    if h == size and w == size:
        return x
    rows, cols = (_area_weights(n, size, x.device) for n in (h, w))   # (size/g, n/g) each
    with torch.autocast(x.device.type, enabled=False):    # float32, as F.interpolate under AMP
        y = x.float()
        y = y.reshape(*y.shape[:-1], -1, cols.shape[1]) @ cols.T          # (..., H, g, size/g)
        y = torch.einsum("qp,...gpw->...gqw", rows,
                         y.reshape(*y.shape[:-3], -1, rows.shape[1], size))
        return y.reshape(*x.shape[:-2], size, size).to(x.dtype)


@functools.lru_cache(maxsize=16)
def _area_weights(n: int, size: int, device: torch.device) -> torch.Tensor:
    """(size / g, n / g) float32 on ``device``, g = gcd(n, size): the weights of one of the g
    groups of n / g inputs and size / g outputs, row i averaging the group's inputs
    floor(i n / size) to ceil((i + 1) n / size) (no window crosses a group)."""
    g = math.gcd(n, size)
    n, size = n // g, size // g
    with torch.inference_mode(False):      # a plain tensor, whatever mode the first call ran in
        i, j = torch.arange(size), torch.arange(n)
        start, end = (i * n) // size, -((-(i + 1) * n) // size)
        window = ((j[None] >= start[:, None]) & (j[None] < end[:, None])).float()
        return (window / window.sum(1, keepdim=True)).to(device)


def stacked(*maps: torch.Tensor) -> torch.Tensor:
    """(B, C_i, S, S) maps -> their channels stacked, (B, sum C_i, S, S), in channels-last
    memory order: oneDNN's CPU convolutions run a few input channels about 1.5x faster so
    (the compact trunk's 128 px forward for 16 pairs: 23 -> 15 ms; a training step 12% faster;
    bench/prnet_rate.py), and the values are the same."""
    return torch.cat(maps, dim=1).contiguous(memory_format=torch.channels_last)


DENSE_CHANNELS = 4     # occupancy and clearance, before then after (chid.separation.clearance_map)


class PRNet(nn.Module):
    def __init__(self, config: PRNetConfig = PRNetConfig()):
        super().__init__()
        self.config = config
        backbone = get_backbone(config.backbone)
        early = config.fusion == "early"
        kw = {} if config.norm == "batch" else {"norm": config.norm}
        if config.compact_depth > 1:
            kw["depth"] = config.compact_depth
        # the compact trunk's modules before the dense head: its first two stages
        self.dense_tap = 2 * 3 * config.compact_depth
        c_in = input_channels(config)
        channels = (2 * c_in,) if early else (c_in,) if c_in != 3 else ()
        self.trunk_before = backbone.build(*channels, **kw)
        self.trunk_after = (self.trunk_before if config.shared_trunk or early
                            else backbone.build(*channels, **kw))
        c, h = backbone.channels * (1 if early else 2), config.head_channels
        self.fuse = nn.Sequential(
            nn.Conv2d(c, h, 1), norm_layer(h, config.norm), nn.ReLU(inplace=True),
            nn.Conv2d(h, h, 3), norm_layer(h, config.norm), nn.ReLU(inplace=True))
        side = config.input_size // 32 - 2      # the 3x3 convolution has no padding
        fc1, fc2 = config.fc
        self.classifier = nn.Sequential(
            nn.Flatten(),
            nn.Linear(h * side * side, fc1), nn.ReLU(inplace=True), nn.Dropout(config.dropout),
            nn.Linear(fc1, fc2), nn.ReLU(inplace=True), nn.Dropout(config.dropout),
            nn.Linear(fc2, 2))
        if config.dense_head:
            tap = [m for m in self.trunk_before[:self.dense_tap] if isinstance(m, nn.Conv2d)][-1]
            self.dense = nn.Sequential(nn.Conv2d(tap.out_channels, 16, 3, padding=1),
                                       nn.ReLU(inplace=True), nn.Conv2d(16, DENSE_CHANNELS, 1))
        if config.delta_head:       # on the features of the classifier's last layer
            self.delta = nn.Linear(fc2, 1)

    def trunks(self) -> list[nn.Module]:
        one = self.trunk_after is self.trunk_before
        return [self.trunk_before] if one else [self.trunk_before, self.trunk_after]

    def forward(self, before: torch.Tensor, after: torch.Tensor) -> torch.Tensor:
        return self.classifier(self.fuse(self._fused(before, after)))

    def _fused(self, before: torch.Tensor, after: torch.Tensor) -> torch.Tensor:
        """The trunks' features of a pair, fused as the config says (the input of ``fuse``)."""
        if self.config.fusion == "early":
            return self.trunk_before(stacked(before, after))
        return torch.cat([self.trunk_before(before), self.trunk_after(after)], dim=1)

    def _logits_and_delta(self, fused: torch.Tensor):
        """(logits (B, 2), predicted dS (B,)) from the fused features: the classifier's layers
        one by one (each a registered module, so that torch.fx traces it), the dS head on the
        input of its last."""
        x = self.fuse(fused)
        *hidden, last = self.classifier
        for layer in hidden:
            x = layer(x)
        return last(x), self.delta(x).squeeze(1)

    def forward_dense(self, before: torch.Tensor, after: torch.Tensor):
        """(logits (B, 2), dense (B, 4, S/4, S/4)): the dense head's occupancy and clearance
        predictions for before (channels 0, 1) and after (2, 3)."""
        if not self.config.dense_head:
            raise ValueError("this PR-Net has no dense head (PRNetConfig.dense_head)")
        logits, dense, _ = self.forward_heads(before, after)
        return logits, dense

    def forward_delta(self, before: torch.Tensor, after: torch.Tensor):
        """(logits (B, 2), predicted dS (B,)): the dS head's prediction of S_after - S_before
        (``PRNetConfig.delta_weight``) beside the logits, in one pass. What
        :class:`prnet.reward.PushReward` scores a model with the head with."""
        if not self.config.delta_head:
            raise ValueError("this PR-Net has no dS head (PRNetConfig.delta_weight is 0)")
        return self._logits_and_delta(self._fused(before, after))

    def forward_heads(self, before: torch.Tensor, after: torch.Tensor):
        """(logits (B, 2), the dense head's maps or None, the dS head's (B,) prediction or
        None): every head the model has, in one pass (training's forward); the logits are
        those of :meth:`forward`."""
        dense = None
        if self.config.dense_head:
            features = self.trunk_before[:self.dense_tap](stacked(before, after))
            dense = self.dense(features)
            fused = self.trunk_before[self.dense_tap:](features)
        else:
            fused = self._fused(before, after)
        if self.config.delta_head:
            logits, delta = self._logits_and_delta(fused)
            return logits, dense, delta
        return self.classifier(self.fuse(fused)), dense, None
