"""The configs of PR-Net's commands: :class:`TrainConfig` (prnet-train) with its :data:`PRESETS`,
and :class:`EvalConfig` (prnet-eval). The model's own config, :class:`prnet.model.PRNetConfig`,
lives with the model.

Defaults are the paper's (section IV-A: VGG-16 trunks, SGD lr 1e-4, momentum 0.95, weight decay
2e-5, batch 32, 60 epochs, random horizontal and vertical flips). Every field that is not in the
paper says so at its line; the studies behind the CPU presets' values are
docs/experiments/prnet-configurations.md, which holds their measured numbers.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from prnet.model import PRNetConfig

OPTIMIZERS = ("sgd", "adam")            # adam: AdamW
SCHEDULES = ("constant", "cosine")
LOADERS = ("threads", "processes")     # TrainConfig.loader


@dataclass(frozen=True)
class TrainConfig:
    """One prnet-train run: its files, the model, the optimisation and the data loading."""

    train: str                         # CHID training file
    out: str                           # run folder: last.pt, best.pt, metrics.csv, ...
    val: str | None = None             # CHID validation file; None: cut from the training file
    val_fraction: float = 0.1          # of the training scenes, when there is no val file
    model: PRNetConfig = field(default_factory=PRNetConfig)
    epochs: int = 60
    batch_size: int = 32               # the global batch: split over the processes of torchrun
    optimizer: str = "sgd"
    lr: float = 1e-4
    momentum: float = 0.95             # SGD only
    weight_decay: float = 2e-5
    schedule: str = "constant"         # the paper's fixed learning rate; or "cosine" decay to 0
    flips: bool = True
    # Not in the paper: add the time-reversed pairs (after, before), labelled 0 (the released
    # code's scheme).
    reverse_negatives: bool = False
    # Not in the paper: training batches over which BatchNorm statistics are re-estimated before
    # each validation (precise_batchnorm); 0 = keep the running averages, as the paper does.
    # The running averages lag behind the weights at the CPU presets' learning rates
    # (docs/experiments/prnet-configurations.md).
    precise_bn_batches: int = 0
    pretrained: str | None = None      # local torchvision state dict, or "imagenet"
    max_pairs: int | None = None       # train on the first N pairs only (for smoke runs)
    seed: int = 0
    workers: int = 2                   # data loading threads or processes (see loader)
    # Not in the paper: decode all depth pairs into memory once, at the input size, instead of
    # streaming them from the file every epoch (prnet.data.InMemoryBatches), so that no loader
    # competes with training for a CPU's cores.
    in_memory: bool = False
    # Not in the paper: when streaming from the file, shuffle blocks of this many consecutive
    # pairs (chid.sampler.BlockShuffleSampler); a batch of 32 then holds 32 / read_block runs of
    # consecutive pushes, often of one scene. 1 = the paper's shuffle of single pairs. The maps
    # are read chunk by chunk (chid.dataset), so blocks save little (bench/loading.py).
    read_block: int = 1
    # Not in the paper: how batches stream from the file (not with in_memory): "threads", that
    # many reader threads of the training process (chid.PairBatches, faster than DataLoader
    # workers on a few cores: bench/loading.py), or "processes", DataLoader workers. A dense
    # head's targets are computed per item and always come through DataLoader workers.
    loader: str = "threads"
    # BatchNorm over the global batch in a distributed run on GPUs (SyncBatchNorm): the paper's
    # BN layers (eqs. 5-6) normalised over its batch of 32, which 8 GPUs would otherwise cut into
    # batches of 4. torch has no SyncBatchNorm on CPUs, so gloo runs normalise per process.
    sync_batchnorm: bool = True
    # Not in the paper: weight of the dense head's loss (mean squared error against each map's
    # occupancy and clearance, chid.separation.clearance_map) added to the cross-entropy; 0 = the
    # paper's loss. Needs model.dense_head.
    dense_weight: float = 0.0

    def __post_init__(self):
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f"optimizer must be one of {OPTIMIZERS}, got {self.optimizer!r}")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {SCHEDULES}, got {self.schedule!r}")
        if self.epochs < 1 or self.batch_size < 1 or self.lr <= 0 or self.workers < 0:
            raise ValueError("need epochs >= 1, batch size >= 1, lr > 0, workers >= 0")
        if self.read_block < 1:
            raise ValueError(f"--read-block must be at least 1, got {self.read_block}")
        if self.loader not in LOADERS:
            raise ValueError(f"--loader must be one of {LOADERS}, got {self.loader!r}")
        if self.val is None and not 0 < self.val_fraction < 1:
            raise ValueError(f"--val-fraction must lie in (0, 1), got {self.val_fraction}")
        if self.dense_weight < 0 or (self.dense_weight > 0) != self.model.dense_head:
            raise ValueError("dense_weight > 0 goes with a model with a dense head, and only then")


# The CPU presets' model and optimisation, chosen to train on two CPU cores; every value differs
# from the paper (docs/experiments/prnet-configurations.md has the runs behind each):
# - the compact trunk of our own (prnet.backbones), seeing both maps stacked (early fusion, so
#   fine changes between them are compared from the first layer on), with two convolutions per
#   stage (compact_depth) and one input channel per map;
# - 128 px inputs and a smaller head and fully connected layers;
# - each pair cut to a window of 160 map pixels around its objects (PRNetConfig.crop), so that
#   the 128 px input has finer pixels than the whole map would;
# - AdamW with cosine decay: SGD at lr 1e-4 needs the paper's 60 epochs from ImageNet weights;
# - BatchNorm statistics re-estimated before each validation (precise_bn_batches);
# - the depth pairs decoded into memory once (in_memory);
# - the dense head's supervision (PRNetConfig.dense_head, dense_weight).
_CPU = dict(batch_size=32, optimizer="adam", lr=1e-3, weight_decay=1e-4, schedule="cosine",
            precise_bn_batches=50, in_memory=True, dense_weight=10.0,
            model=PRNetConfig(backbone="compact", fusion="early", input_size=128, head_channels=128,
                              fc=(256, 128), input_channels=1, dense_head=True, crop=160,
                              compact_depth=2))
# Presets: the fields each sets over TrainConfig's defaults. "paper" is the defaults. "cpu" is
# the configuration of the shipped weights, prnet/weights/prnet-cpu.pt (tests/prnet/test_config.py
# checks it against the file): 20 epochs. Longer runs score higher on the test split ("More
# epochs" in docs/experiments/prnet-configurations.md), but no policy trained on their reward
# matched the shipped policy, which is trained on this model's
# (docs/experiments/prnet-30-epoch-policies.md). "quick" is the same model for 7 epochs, a run
# of minutes on a laptop.
PRESETS = {
    "paper": {},
    "cpu": dict(epochs=20, **_CPU),
    "quick": dict(epochs=7, **_CPU),
}


def preset_config(name: str, train: str, out: str, **fields) -> TrainConfig:
    """The :class:`TrainConfig` of preset ``name`` for the files ``train`` and ``out``, with
    ``fields`` (TrainConfig fields) over the preset's; ``ValueError`` for an unknown name."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose from {tuple(PRESETS)}")
    return TrainConfig(train=train, out=out, **{**PRESETS[name], **fields})


def differences(cfg: TrainConfig, base: TrainConfig) -> dict:
    """The fields in which ``cfg`` differs from ``base``, as {name: cfg's value}; a model field
    by its PRNetConfig name (the two configs have no field name in common)."""
    out = {}
    for f in dataclasses.fields(TrainConfig):
        mine, theirs = getattr(cfg, f.name), getattr(base, f.name)
        if f.name == "model":
            out.update({m.name: getattr(mine, m.name) for m in dataclasses.fields(PRNetConfig)
                        if getattr(mine, m.name) != getattr(theirs, m.name)})
        elif mine != theirs:
            out[f.name] = mine
    return out


def nearest_preset(cfg: TrainConfig) -> tuple[str, dict]:
    """(the preset that ``cfg`` is closest to, the fields in which ``cfg`` differs from it): the
    preset with the fewest differences, the first of :data:`PRESETS` on a tie. ``cfg``'s files
    (train, out, val) are its own and never count as differences."""
    best = None
    for name in PRESETS:
        base = dataclasses.replace(preset_config(name, cfg.train, cfg.out), val=cfg.val)
        diff = differences(cfg, base)
        if best is None or len(diff) < len(best[1]):
            best = (name, diff)
    return best


@dataclass(frozen=True)
class EvalConfig:
    """What prnet-eval evaluates, and how; written to the output folder's config.json."""

    checkpoint: str
    data: str                      # a CHID file, e.g. the test split
    out: str                       # folder for the results
    batch_size: int = 64
    workers: int = 2               # data loading threads (chid.PairBatches)
    data_card: str | None = None   # path or URL of the training data's card, for MODEL_CARD.md
    # Not in the paper: score as prnet.PushReward does with these options, which prnet-eval
    # then measures: the pair's flips averaged (flip test-time augmentation), and the
    # probabilities of these further checkpoints averaged with the checkpoint's. Either one
    # scores with PushReward's folded BatchNorm; without them, the checkpoint's model as saved.
    flips: bool = False
    average: tuple[str, ...] = ()

    def __post_init__(self):
        if self.batch_size < 1 or self.workers < 0:
            raise ValueError(f"need batch size >= 1 and workers >= 0, got {self.batch_size} "
                             f"and {self.workers}")
