"""The config of SeparationNet (:mod:`policy.separation_net`), the learned stop's judgement of a
scene. Not in the paper (its stop reads Action-PNet's Q alone; docs/differences.md): the values
are ours, chosen on this machine's CPU budget, and each line says why.
"""
from __future__ import annotations

from dataclasses import dataclass

SEPARATION_SCENES = 4_000_000   # its training episodes' scene indices (policy.stop's fit: 2_000_000)
# The stop reads the mean p(s) over the last STOP_WINDOW states of the push phase, so that one
# state misread as separated does not end it (docs/policy.md, A window over the last states:
# on 300 fresh episodes of the test kinds, 3 states separated 185 where one separated 164).
# A checkpoint's separation_net entry records its own ("window"; absent: 1, the stops before).
STOP_WINDOW = 3


@dataclass(frozen=True)
class SeparationNetConfig:
    """The net, its input normalisation and its training."""

    # The state maps are resized to this side (224 = the workspace's 3.5 mm pixel: the 2 cm
    # clearance of "separated" is 5.7 pixels; at 112 px it would be 2.9).
    input_size: int = 224
    # Conv-BN-ReLU stages (3x3; the first 5x5) and their strides: output cell 8 px = 2.8 cm,
    # receptive field 17 px = 6 cm, wide enough for a 2 cm gap and both of its edges.
    channels: tuple[int, ...] = (16, 32, 64)
    strides: tuple[int, ...] = (2, 2, 2)
    depth_range_m: float = 0.25            # depth d = clip(h / range, 0, 1), as the Q nets'
    # The color-state-map beside the depth (the Q nets' inputs); False: depth alone, blind to
    # the palettes of the kinds, and to a seam between touching objects of one height.
    color: bool = True
    # The judgement: "pool", the global max and mean of the last stage's features into one
    # logit; or "contact", a logit per output cell of whether an object there is short of its
    # 2 cm of room next to another (the dense target chid.separation.contact_map paints from the
    # simulator's segmentation for training only), the scene separated when no cell is:
    # logit(separated) = -max over cells. It ranks the states of kinds it never saw better
    # than the pooled head (docs/policy.md, A threshold for unseen kinds): the shipped stop's.
    head: str = "pool"
    contact_weight: float = 1.0            # the dense loss's weight beside the scene's BCE
    # training
    epochs: int = 10
    batch_size: int = 32
    lr: float = 1e-3                       # Adam, cosine-annealed to 0 over the epochs
    weight_decay: float = 1e-4
    val_share: float = 0.15                # of the episodes, held out to pick the best epoch
    # Colour augmentation (off by default): per batch a random order of the R, G, B channels,
    # and per state a gain in [1 - color_gain, 1 + color_gain] on the colour; the kinds of the
    # test split have palettes of their own, which the net should not learn by heart.
    color_augment: bool = False
    color_gain: float = 0.3

    def __post_init__(self):
        if self.input_size < 16 or self.input_size % 8:
            raise ValueError(f"input_size must be a multiple of 8 and >= 16, got {self.input_size}")
        if not self.channels or len(self.channels) != len(self.strides) \
                or min(self.channels) < 1 or not set(self.strides) <= {1, 2}:
            raise ValueError("channels must be positive, one stride (1 or 2) per stage")
        if self.depth_range_m <= 0 or self.epochs < 1 or self.batch_size < 1 or self.lr <= 0:
            raise ValueError("depth_range_m, epochs, batch_size and lr must be positive")
        if not 0 < self.val_share < 1:
            raise ValueError("val_share must lie in (0, 1)")
        if not 0 <= self.color_gain < 1:
            raise ValueError("color_gain must lie in [0, 1)")
        if self.head not in ("pool", "contact") or self.contact_weight < 0:
            raise ValueError(f"head must be 'pool' or 'contact' and contact_weight >= 0, got "
                             f"{self.head!r}, {self.contact_weight}")
        if self.color_augment and not self.color:
            raise ValueError("color_augment needs the colour input (color=True)")
