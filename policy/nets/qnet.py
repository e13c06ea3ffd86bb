"""Action-PNet and Action-GNet (paper section III-A, Fig. 2): pixel-wise Q over R rotations.

One :class:`QNet` is either net; which one is given by the headings it is called with: the push
directions ``chid.push.direction_angle(k)`` (22.5 deg steps over 360 deg) or the grasp jaw
headings (11.25 deg steps over 180 deg). For each heading theta_k the state maps are rotated so
that theta_k points along the fixed axis +x (the map's columns), the fully convolutional net runs
on all rotated copies as one batch, and each Q map is rotated back and upsampled (bilinear) to the
map's pixels: ``Q[b, k, row, col]`` is the value of acting at pixel (row, col) with heading k.

Frames: state maps are (H, W) with rows along +y and columns along +x
(:class:`chid.workspace.Workspace`); a heading theta is measured from +x towards +y, so the
direction (cos theta, sin theta) is (d col, d row). Inputs are the color- and depth-state-maps
only, never the simulator's segmentation.
"""
from __future__ import annotations

import functools
import os
import re

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torchvision import models

from chid.geometry import TABLE_COLOR
from policy.config import NORM_GROUPS, QNetConfig
from prnet.model import stacked

# --- rotations ----------------------------------------------------------------------------------


@functools.lru_cache(maxsize=128)
def _one_rotation_grid(angle: float, size: int, inverse: bool, device: str) -> torch.Tensor:
    """(1, size, size, 2) sampling grid for ``grid_sample`` rotating by ``angle`` (rad) about the
    image centre, computed once per (angle, size, direction, device): a net turns the same 16
    headings on every call.

    Forward (``inverse=False``): output pixel q samples the input at R(theta) q, so a feature at
    heading theta from a pixel ends up along +x (to its right) in the output. Inverse: R(-theta).
    Normalised coordinates are isotropic because the images are square.
    """
    a = torch.tensor([angle], dtype=torch.float32)
    c, s = torch.cos(a), torch.sin(a)
    s = -s if inverse else s
    theta = torch.stack([torch.stack([c, -s, torch.zeros_like(c)], -1),
                         torch.stack([s, c, torch.zeros_like(c)], -1)], -2)      # (1, 2, 3)
    return F.affine_grid(theta, [1, 1, size, size], align_corners=False).to(device)


def _rotation_grid(angles: torch.Tensor, size: int, inverse: bool) -> torch.Tensor:
    """(N, size, size, 2) sampling grids of the N ``angles`` (:func:`_one_rotation_grid`)."""
    device = str(angles.device)
    grids = [_one_rotation_grid(a, size, inverse, device) for a in angles.float().tolist()]
    return torch.cat(grids).to(angles.dtype)


def rotate_to_axis(maps: torch.Tensor, angles: torch.Tensor) -> torch.Tensor:
    """(N, C, P, P) maps -> the same rotated so heading ``angles[n]`` (rad) points along +x.

    Pixels that come from outside the map are 0 (bilinear sampling)."""
    grid = _rotation_grid(angles.to(maps), maps.shape[-1], inverse=False)
    return F.grid_sample(maps, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def rotate_from_axis(maps: torch.Tensor, angles: torch.Tensor) -> torch.Tensor:
    """The inverse of :func:`rotate_to_axis`: rotated-frame (N, C, P, P) maps -> map frame."""
    grid = _rotation_grid(angles.to(maps), maps.shape[-1], inverse=True)
    return F.grid_sample(maps, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def _pad_to(x: torch.Tensor, side: int) -> torch.Tensor:
    """Zero-pad (N, C, H, H) symmetrically to (N, C, side, side) (the left/top side takes the
    smaller half)."""
    lo = (side - x.shape[-1]) // 2
    hi = side - x.shape[-1] - lo
    return F.pad(x, (lo, hi, lo, hi))


def _crop_to(x: torch.Tensor, side: int) -> torch.Tensor:
    lo = (x.shape[-1] - side) // 2
    return x[..., lo:lo + side, lo:lo + side]


def cells_to_pixels(q: torch.Tensor, stride: int, offset: int, side: int) -> torch.Tensor:
    """(N, C, h, h) trunk cells -> (N, C, side, side) pixels, bilinear, with cell j centred on
    pixel ``stride * j + offset`` (its receptive field's centre, :func:`cell_offset`); pixels
    beyond the first and last cell centres take the nearest cell's value."""
    h = q.shape[-1]
    inner = stride * (h - 1) + 1
    q = F.interpolate(q, size=(inner, inner), mode="bilinear", align_corners=True)
    lo, hi = offset, side - inner - offset
    return F.pad(q, (lo, hi, lo, hi), mode="replicate")


# --- trunks and head ----------------------------------------------------------------------------

def _densenet121() -> nn.Module:
    """torchvision's DenseNet-121 feature extractor: (N, 3, H, W) -> (N, 1024, H/32, W/32)."""
    return models.densenet121(weights=None).features


def compact_dilations(strides: tuple[int, ...]) -> tuple[int, ...]:
    """The compact trunk's dilation per stage: 1 for the first stage and each stride-2 one; the
    k-th stride-1 stage after the first is dilated 2^k, so each adds twice the field of the one
    before (a context module of dilated convolutions, Yu & Koltun 2016)."""
    out, d = [], 1
    for i, stride in enumerate(strides):
        if stride == 1 and i > 0:
            d *= 2
        out.append(d if stride == 1 and i > 0 else 1)
    return tuple(out)


def _norm(channels: int, norm: str) -> nn.Module:
    """QNetConfig.norm's layer over ``channels``: BatchNorm, or GroupNorm of NORM_GROUPS."""
    return nn.BatchNorm2d(channels) if norm == "batch" else nn.GroupNorm(NORM_GROUPS, channels)


def _compact(in_channels: int, widths: tuple[int, ...], strides: tuple[int, ...],
             norm: str = "batch") -> nn.Module:
    """Conv-norm-ReLU stages, 5x5 then 3x3, of the given strides and :func:`compact_dilations`:
    (N, C, H, W) -> (N, widths[-1], H/s, W/s) with s the strides' product. Every stage pads by
    its half width, so cell j of the output is centred on input pixel s * j."""
    layers, c_in = [], in_channels
    for i, (c_out, stride, dilation) in enumerate(zip(widths, strides, compact_dilations(strides))):
        k = 5 if i == 0 else 3
        layers += [nn.Conv2d(c_in, c_out, k, stride=stride, padding=dilation * (k // 2),
                             dilation=dilation, bias=False),
                   _norm(c_out, norm), nn.ReLU(inplace=True)]
        c_in = c_out
    return nn.Sequential(*layers)


def _head(channels: int, hidden: int, norm: str = "batch") -> nn.Module:
    """Two identical norm-ReLU-Conv1x1 blocks, channels -> hidden -> 1 (section III-A: BN)."""
    return nn.Sequential(
        _norm(channels, norm), nn.ReLU(inplace=True), nn.Conv2d(channels, hidden, 1),
        _norm(hidden, norm), nn.ReLU(inplace=True), nn.Conv2d(hidden, 1, 1))


def cell_offset(config: QNetConfig) -> int:
    """Input pixel of the centre of trunk cell 0 (cell j is centred on ``stride * j + offset``):
    0 for the compact trunk (every stage pads by its half width); 14 for DenseNet-121, whose
    7x7/2 conv and 3x3/2 pool centre cell j on 4j and whose three 2x2 average pools each move
    the centre by half their input's stride (2 + 4 + 8)."""
    return 14 if config.trunk == "densenet121" else 0


class FCN(nn.Module):
    """The fully convolutional part: normalised color (N, 3, P, P) and depth (N, Cd, P, P) ->
    (N, 1, P/stride, P/stride) Q in the rotated frame."""

    def __init__(self, config: QNetConfig):
        super().__init__()
        self.config = config
        if config.trunk == "densenet121":
            self.color_trunk, self.depth_trunk = _densenet121(), _densenet121()
            channels = 2 * 1024
        else:
            self.trunk = _compact(3 + config.depth_channels, config.compact_channels,
                                  config.compact_strides, config.norm)
            channels = config.compact_channels[-1]
        self.head = _head(channels, config.head_channels, config.norm)

    def forward(self, color: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        if self.config.trunk == "densenet121":
            features = torch.cat([self.color_trunk(color), self.depth_trunk(depth)], dim=1)
        else:
            features = self.trunk(stacked(color, depth))       # channels-last: faster on a CPU
        return self.head(features)


# --- input normalisation ------------------------------------------------------------------------

def normalise(color: torch.Tensor, depth: torch.Tensor, config: QNetConfig):
    """Color (N, 3, P, P) in [0, 1] and depth (N, 1, P, P) in m above the table -> the net's
    inputs: per-channel standardised color and clipped, scaled, standardised depth with
    ``config.depth_channels`` channels (the rule is documented at :class:`QNetConfig`)."""
    mean = color.new_tensor(config.color_mean).view(1, 3, 1, 1)
    std = color.new_tensor(config.color_std).view(1, 3, 1, 1)
    c = config.depth_channels
    d = (depth / config.depth_range_m).clamp(0.0, 1.0).expand(-1, c, -1, -1)
    d_mean = depth.new_tensor(config.depth_mean[:c]).view(1, c, 1, 1)
    d_std = depth.new_tensor(config.depth_std[:c]).view(1, c, 1, 1)
    return (color - mean) / std, (d - d_mean) / d_std


# --- the net ------------------------------------------------------------------------------------

class QNet(nn.Module):
    """Action-PNet or Action-GNet: ``forward(color, depth, angles)`` -> (B, R, H, W) Q maps."""

    def __init__(self, config: QNetConfig):
        super().__init__()
        self.config = config
        self.fcn = FCN(config)

    def forward(self, color: torch.Tensor, depth: torch.Tensor, angles) -> torch.Tensor:
        """Pixel-wise Q of every (state, heading).

        color: (B, H, W, 3) color-state-maps, 0..255 (uint8 or float), H = W.
        depth: (B, H, W) depth-state-maps, float, m above the table.
        angles: (R,) headings in rad shared by the batch, or (B, R) per state (the update
            passes only each sample's executed heading).
        Returns (B, R, H, W) float Q in the map frame.
        """
        config = self.config
        b, h, w = depth.shape
        if h != w or color.shape != (b, h, w, 3):
            raise ValueError(f"need square (B, H, W, 3) color and (B, H, W) depth maps, got "
                             f"{tuple(color.shape)} and {tuple(depth.shape)}")
        angles = torch.as_tensor(angles, dtype=torch.float32, device=depth.device)
        angles = angles.expand(b, -1) if angles.ndim == 1 else angles
        r = angles.shape[1]
        s, p = config.input_size, config.padded_size
        color = color.permute(0, 3, 1, 2).float() / 255.0
        depth = depth[:, None].float()
        # Padding and rotation fill with zeros; with table_frame, colour is carried relative to
        # the table's, so that what lies beyond the map reads as the table (depth 0, TABLE_COLOR).
        table = color.new_tensor(TABLE_COLOR).view(1, 3, 1, 1) if config.table_frame else None
        maps = torch.cat([color if table is None else color - table, depth], dim=1)  # (B, 4, H, H)
        if h != s:
            maps = F.interpolate(maps, size=(s, s), mode="area" if h > s else "bilinear",
                                 align_corners=None if h > s else False)
        # Every rotation of every state is one image of one batch: (B * R, 4, P, P).
        maps = _pad_to(maps, p).repeat_interleave(r, dim=0)
        rotated = rotate_to_axis(maps, angles.reshape(-1))
        rotated_color = rotated[:, :3] if table is None else rotated[:, :3] + table
        q = self.fcn(*normalise(rotated_color, rotated[:, 3:], config))          # (B*R, 1, h', w')
        if config.table_frame:
            q = cells_to_pixels(q, config.stride, cell_offset(config), p)
        else:
            q = F.interpolate(q, size=(p, p), mode="bilinear", align_corners=False)
        q = _crop_to(rotate_from_axis(q, angles.reshape(-1)), s)                 # (B*R, 1, S, S)
        if h != s:
            q = F.interpolate(q, size=(h, h), mode="bilinear", align_corners=False)
        return q.view(b, r, h, h)


@torch.no_grad()
def q_maps(net: QNet, color: np.ndarray, depth: np.ndarray, angles) -> np.ndarray:
    """(R, S, S) float32 Q of one observation (``color`` (S, S, 3) uint8, ``depth`` (S, S) m) in
    the map frame, as :meth:`policy.agents.base.QMapPolicy.q_maps` returns them; ``net`` runs in
    its current mode on its own device."""
    device = next(net.parameters(), torch.empty(0)).device
    c = torch.as_tensor(np.ascontiguousarray(color), device=device)[None]
    d = torch.as_tensor(np.ascontiguousarray(depth, dtype=np.float32), device=device)[None]
    return net(c, d, angles)[0].cpu().numpy()


def parameter_count(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())


# --- ImageNet weights ---------------------------------------------------------------------------

# torchvision's own DenseNet checkpoints name some keys "norm.1" for "norm1" (its densenet.py
# renames them the same way when it loads them).
_OLD_DENSENET_KEY = re.compile(
    r"^(.*denselayer\d+\.(?:norm|relu|conv))\.((?:[12])\.(?:weight|bias|running_mean|running_var))$")


def load_pretrained(net: QNet, path: str | os.PathLike) -> None:
    """Initialise both DenseNet-121 trunks of ``net`` from a local torchvision ImageNet state dict
    (e.g. ``densenet121-a639ec97.pth``), loaded weights-only. Never downloads.

    Raises ``FileNotFoundError`` for a missing file and ``ValueError`` for a net without DenseNet
    trunks or a file that does not hold DenseNet-121 weights.
    """
    if net.config.trunk != "densenet121":
        raise ValueError(f"the {net.config.trunk!r} trunk has no ImageNet weights; "
                         f"pretrained weights need trunk='densenet121'")
    if not os.path.exists(path):
        raise FileNotFoundError(f"pretrained weights {path} do not exist")
    state = torch.load(path, map_location="cpu", weights_only=True)
    features = {}
    for key, value in state.items():
        if key.startswith("features."):
            match = _OLD_DENSENET_KEY.match(key)
            features[(match.group(1) + match.group(2)) if match else key] = value
    features = {k[len("features."):]: v for k, v in features.items()}
    for trunk in (net.fcn.color_trunk, net.fcn.depth_trunk):
        try:
            trunk.load_state_dict(features)
        except RuntimeError as e:
            raise ValueError(f"{path} does not hold DenseNet-121 weights: "
                             f"{str(e).splitlines()[0]}") from None

