"""The configs of the learned policy's stop: SeparationNet, the learned stop's judgement of a
scene, and the stop fit (``policy-fit-stop``), whose defaults fit the shipped policy's stop.

Not in the paper (its stop reads Action-PNet's Q alone; docs/differences.md): the values are
ours, and a comment says what a field means and names the entry of docs/experiments/ that
measured it. Serialise with :func:`chid.config.to_dict` / :func:`chid.config.from_dict`.
"""
from __future__ import annotations

from dataclasses import dataclass, field


# The first scene index of the stop fit's greedy push episodes (policy.learning.stop_fit):
# neither policy-train's episodes (0 on) nor its held-out evaluation (1_000_000 on,
# policy.learning.trainer.HELD_OUT).
STOP_SCENES = 2_000_000
# SeparationNet (policy.nets.separation_net), the learned stop's judgement of a scene. Not in the
# paper (its stop reads Action-PNet's Q alone; docs/differences.md): the values are ours.
SEPARATION_SCENES = 4_000_000   # the first scene index of its training episodes
# The stop reads the mean p(s) over the last STOP_WINDOW states of the push phase, so that one
# state misread as separated does not end it; 3 separates more test scenes than 1
# (docs/experiments/separation-stop.md, "A window over the last states").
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
    # than the pooled head (docs/experiments/separation-stop.md, "A threshold for unseen
    # kinds"): the shipped stop's (StopFitConfig's default).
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


STOP_STATISTICS = ("separation", "q")


@dataclass(frozen=True)
class StopFitConfig:
    """``policy-fit-stop``: how the learned stop is fitted to a trained checkpoint
    (:mod:`policy.learning.stop_fit`). The paper gives no stop level (section III-A); the
    defaults make the shipped policy's stop (data_cards/dqn-cpu.md).

    Five ways to fit, one function each in :mod:`policy.learning.stop_fit` (:attr:`mode`): the
    paper's stop on Q ("q"); SeparationNet's threshold fitted again for a net a checkpoint
    already holds ("refit"); and a new SeparationNet trained on every training kind
    ("all-kinds"), without every K-th kind and its threshold fitted on those ("held-kinds",
    the default), or so in turn for each of the K groups ("folds"). The fields a mode does not
    read are ignored there: the net's training fields in "q" and "refit", ``window`` in "q".
    """

    # What the stop reads: "separation", SeparationNet's p(separated) of the state maps
    # (policy.nets.separation_net; not in the paper, docs/differences.md), or "q", the Q of the
    # push that eq. (2) chooses (the paper's switch). SeparationNet stops the policy in a
    # separated state more often (docs/experiments/separation-stop.md, "SeparationNet, a stop
    # that reads the scene").
    stop: str = "separation"
    scenes: int = 120                      # greedy push episodes the threshold is fitted to
    seed: int | None = None                # None: the checkpoint's run seed
    # Keep the checkpoint's SeparationNet and fit its threshold again, on the held-out kinds its
    # fit recorded (say, for another window); no net is trained.
    refit: bool = False
    # The stop reads the mean p over the push phase's last `window` states (STOP_WINDOW).
    window: int = STOP_WINDOW
    # SeparationNet's training: the states of the policy's greedy push episodes on this many
    # held-out training scenes (from SEPARATION_SCENES on), labelled by the simulator.
    separation_scenes: int = 400
    # The net: the contact head ranks the states of kinds it never saw better than the pooled
    # one (docs/experiments/separation-stop.md, "A threshold for unseen kinds").
    net: SeparationNetConfig = field(default_factory=lambda: SeparationNetConfig(head="contact"))
    # K > 0: every K-th training kind (5 of 15 at 3) is kept from the net's training scenes and
    # the threshold fitted on scenes of those kinds alone: the threshold for kinds the net never
    # saw, as the test split's are (the same entry). 0: net and threshold on every kind.
    held_kinds: int = 3
    # With held_kinds K >= 2: each of the K groups of kinds is held out in turn, the threshold
    # fitted on all their episodes, and the net written trained on every kind.
    folds: bool = False
    # R randomised primitive kinds (chid.catalogue.random_catalogue, seeded by the fit's seed)
    # join the net's training scenes, so that it learns the gap between objects on more shapes
    # and colours (docs/experiments/separation-stop.md, "Randomised kinds"); the threshold is
    # fitted on the training kinds alone.
    random_kinds: int = 30

    def __post_init__(self):
        if self.stop not in STOP_STATISTICS:
            raise ValueError(f"unknown stop {self.stop!r}; choose from {STOP_STATISTICS}")
        if self.scenes < 1:
            raise ValueError(f"scenes must be at least 1, got {self.scenes}")
        if self.separation_scenes < 2:
            raise ValueError(f"separation_scenes must be at least 2, got {self.separation_scenes}")
        if self.window < 1:
            raise ValueError(f"the stop's window must be at least 1 state, got {self.window}")
        if self.held_kinds < 0 or self.random_kinds < 0:
            raise ValueError(f"held_kinds and random_kinds must be non-negative, got "
                             f"{self.held_kinds} and {self.random_kinds}")
        if self.folds and self.held_kinds < 2:
            raise ValueError(f"folds over the kinds need held_kinds >= 2, got {self.held_kinds}")
        if self.refit and self.stop != "separation":
            raise ValueError("a refit fits SeparationNet's threshold again: it needs stop "
                             "'separation'")

    @property
    def mode(self) -> str:
        """How the fit runs: "q", "refit", "all-kinds", "held-kinds" or "folds" (the class
        docstring)."""
        if self.stop == "q":
            return "q"
        if self.refit:
            return "refit"
        if not self.held_kinds:
            return "all-kinds"
        return "folds" if self.folds else "held-kinds"

    @property
    def nets_trained(self) -> int:
        """SeparationNets the fit trains: one per group of kinds held out, and in folds one more
        on every kind; none in "q" and "refit"."""
        return {"q": 0, "refit": 0, "folds": self.held_kinds + 1}.get(self.mode, 1)
