"""Feature trunks for PR-Net: a name -> builder registry.

Every trunk maps a (B, 3, H, W) image to a (B, C, H/32, W/32) feature map. ``vgg16`` is the
paper's; the others train on a CPU in minutes. ImageNet weights are never downloaded unless asked
for: :func:`load_pretrained` takes a local torchvision state dict, or ``"imagenet"`` for
torchvision's weights API on an online machine.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Callable

import torch
from torch import nn
from torchvision import models


def _vgg16() -> nn.Module:
    return models.vgg16(weights=None).features


def _resnet18() -> nn.Module:
    m = models.resnet18(weights=None)
    return nn.Sequential(m.conv1, m.bn1, m.relu, m.maxpool, m.layer1, m.layer2, m.layer3, m.layer4)


def _mobilenet_v3_small() -> nn.Module:
    return models.mobilenet_v3_small(weights=None).features


def norm_layer(channels: int, norm: str) -> nn.Module:
    """BatchNorm (the paper's) or GroupNorm (groups of at least 4 channels, at most 8 groups):
    GroupNorm has no running statistics, so evaluation matches training at any learning rate."""
    if norm == "batch":
        return nn.BatchNorm2d(channels)
    if norm == "group":
        return nn.GroupNorm(min(8, channels // 4), channels)
    raise ValueError(f"norm must be batch or group, got {norm!r}")


def _compact(in_channels: int = 3, norm: str = "batch", depth: int = 1) -> nn.Module:
    """Five stride-2 conv-norm-ReLU stages, 3 -> 128 channels (21 M multiply-adds at 128 px):
    a trunk of our own for laptop CPUs. With ``depth`` > 1 each stage adds depth - 1 3x3
    conv-norm-ReLU layers at stride 1 (``PRNetConfig.compact_depth``; depth 2: 61 M). One flat
    Sequential, 3 * depth modules per stage."""
    layers, c_in = [], in_channels
    for i, c_out in enumerate((16, 32, 64, 128, 128)):
        k = 5 if i == 0 else 3
        layers += [nn.Conv2d(c_in, c_out, k, stride=2, padding=k // 2, bias=False),
                   norm_layer(c_out, norm), nn.ReLU(inplace=True)]
        for _ in range(depth - 1):
            layers += [nn.Conv2d(c_out, c_out, 3, padding=1, bias=False), norm_layer(c_out, norm),
                       nn.ReLU(inplace=True)]
        c_in = c_out
    return nn.Sequential(*layers)


@dataclass(frozen=True)
class Backbone:
    name: str
    build: Callable[..., nn.Module]   # build(in_channels=3, norm="batch") where the trunk supports it
    channels: int                     # C of the output feature map
    weights: str | None               # torchvision weights enum name for ImageNet, if any
    load_into: Callable[[nn.Module, dict], None] | None = None


def _load_features(trunk: nn.Module, state: dict) -> None:
    """Load a full torchvision classifier state dict (``features.*`` keys) into a features trunk."""
    sub = {k[len("features."):]: v for k, v in state.items() if k.startswith("features.")}
    trunk.load_state_dict(sub or state)


def _load_resnet(trunk: nn.Module, state: dict) -> None:
    names = ["conv1", "bn1", "relu", "maxpool", "layer1", "layer2", "layer3", "layer4"]
    renamed = {}
    for k, v in state.items():
        head = k.split(".", 1)[0]
        if head in names:
            renamed[f"{names.index(head)}.{k.split('.', 1)[1]}"] = v
    trunk.load_state_dict(renamed)


BACKBONES: dict[str, Backbone] = {b.name: b for b in (
    Backbone("vgg16", _vgg16, 512, "VGG16_Weights", _load_features),
    Backbone("resnet18", _resnet18, 512, "ResNet18_Weights", _load_resnet),
    Backbone("mobilenet_v3_small", _mobilenet_v3_small, 576, "MobileNet_V3_Small_Weights",
             _load_features),
    Backbone("compact", _compact, 128, None),
)}


def get_backbone(name: str) -> Backbone:
    try:
        return BACKBONES[name]
    except KeyError:
        raise ValueError(f"unknown backbone {name!r}; choose from {', '.join(BACKBONES)}") from None


def load_pretrained(trunk: nn.Module, backbone: Backbone, source: str | os.PathLike) -> None:
    """Initialise ``trunk`` from ImageNet weights.

    ``source`` is the path of a local torchvision state dict (e.g. ``vgg16-397923af.pth``,
    loaded weights-only), or ``"imagenet"`` to fetch them through torchvision's weights API.
    """
    if backbone.load_into is None:
        raise ValueError(f"backbone {backbone.name!r} has no ImageNet weights")
    if str(source) == "imagenet":
        enum = getattr(models, backbone.weights)
        try:
            state = enum.DEFAULT.get_state_dict(progress=False)
        except Exception as e:  # urllib raises many kinds; all mean "could not fetch"
            raise RuntimeError(f"could not download ImageNet weights for {backbone.name} ({e}); "
                               f"this machine may be offline: download them elsewhere and pass "
                               f"--pretrained PATH") from None
    else:
        if not os.path.exists(source):
            raise FileNotFoundError(f"pretrained weights {source} do not exist")
        state = torch.load(source, map_location="cpu", weights_only=True)
    try:
        backbone.load_into(trunk, state)
    except RuntimeError as e:
        raise ValueError(f"{source} does not hold {backbone.name} weights: "
                         f"{str(e).splitlines()[0]}") from None
