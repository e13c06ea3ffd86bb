"""prnet-train: PR-Net as a standalone classifier on CHID pairs.

Flat functions in order: ``load_data``, ``train_one_epoch``, ``evaluate``, ``main``,
``get_args_parser``; the datasets, in-memory batches and augmentation they use are
:mod:`prnet.data`. Defaults are the paper's (VGG-16 trunks, SGD lr 1e-4, momentum 0.95,
weight decay 2e-5, batch 32, 60 epochs, random horizontal and vertical flips); ``--quick`` is a
configuration that trains on a laptop CPU in minutes.

Under ``torchrun`` (``torchrun --nproc_per_node N -m prnet.train ...``) it trains with
DistributedDataParallel, one process per GPU (NCCL) or CPU process (gloo); the process group is
made from the environment torchrun sets, and a single process trains exactly as without it.
``--batch-size`` stays the global batch (the paper's 32), split evenly over the processes; each
process reads its part of every epoch through a distributed sampler; only rank 0 evaluates and
writes. See :func:`main` and docs/prnet.md.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import random
import shlex
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, DistributedSampler, Subset

from chid.config import field_default, from_dict, to_dict
from chid.files import atomic_path, write_csv, write_json
from chid.sampler import BlockShuffleSampler
from prnet.backbones import BACKBONES, get_backbone, load_pretrained
from prnet.checkpoint import CheckpointError, default_device, read_checkpoint, save_checkpoint
from prnet.data import (InMemoryBatches, PairDataset, ThreadedBatches, augment, clearance_cap,
                        frame_with_target, scene_split)
from prnet.model import DECISION_THRESHOLD, PRNet, PRNetConfig, frame, prepare

OPTIMIZERS = ("sgd", "adam")            # adam: AdamW
SCHEDULES = ("constant", "cosine")
LOADERS = ("threads", "processes")     # TrainConfig.loader


@dataclass(frozen=True)
class TrainConfig:
    train: str
    out: str
    val: str | None = None
    val_fraction: float = 0.1          # of the training scenes, when no --val file is given
    model: PRNetConfig = field(default_factory=PRNetConfig)
    epochs: int = 60
    batch_size: int = 32               # the global batch: split over the processes of torchrun
    optimizer: str = "sgd"
    lr: float = 1e-4
    momentum: float = 0.95
    weight_decay: float = 2e-5
    schedule: str = "constant"         # the paper's fixed learning rate; or "cosine" decay to 0
    flips: bool = True
    reverse_negatives: bool = False    # add (after, before) pairs labelled 0 (released scheme)
    # Training batches over which BatchNorm statistics are re-estimated before each validation
    # (precise_batchnorm); 0 = keep the running averages, as the paper's training does.
    precise_bn_batches: int = 0
    pretrained: str | None = None      # local torchvision state dict, or "imagenet"
    max_pairs: int | None = None       # train on the first N pairs only (for smoke runs)
    seed: int = 0
    workers: int = 2
    # Decode all depth pairs into memory once, at the input size, instead of streaming them
    # from the file every epoch (see InMemoryBatches); for the CPU presets.
    in_memory: bool = False
    # Not in the paper: when streaming from the file, shuffle blocks of this many consecutive pairs
    # (chid.sampler.BlockShuffleSampler); a batch of 32 then holds 32 / read_block runs of
    # consecutive pushes, often of one scene. 1 = the paper's shuffle of single pairs. Since the
    # maps are read chunk by chunk (chid.dataset), blocks save little (bench/loading.py).
    read_block: int = 1
    # Not in the paper: how batches stream from the file (not with in_memory): "threads", that
    # many reader threads of the training process (chid.PairBatches: 4,149-4,869 uint16 depth
    # pairs/s with 2 threads on 2 CPU cores against 1,845-2,224 for 2 DataLoader workers,
    # bench/loading.py), or "processes", DataLoader workers. A dense head's targets are
    # computed per item and always come through DataLoader workers.
    loader: str = "threads"
    # BatchNorm over the global batch in a distributed run on GPUs (SyncBatchNorm): the paper's
    # BN layers (eqs. 5-6) normalised over its batch of 32, which 8 GPUs would otherwise cut into
    # batches of 4. torch has no SyncBatchNorm on CPUs, so gloo runs normalise per process.
    sync_batchnorm: bool = True
    # Weight of the dense head's loss (mean squared error against each map's occupancy and
    # clearance, chid.separation.clearance_map) added to the cross-entropy; 0 = the paper's loss.
    # Needs model.dense_head.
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


# Presets. "paper" is the defaults above. The CPU presets deviate from the paper, every value,
# to train on two CPU cores: a compact trunk of our own that sees both maps stacked (early
# fusion, so fine changes between them are compared from the first layer on), 128 px inputs
# and a smaller head, AdamW with cosine decay (SGD at lr 1e-4 needs the paper's 60 epochs from
# ImageNet weights), BatchNorm statistics re-estimated before each validation (the running
# averages lag at these learning rates: validation swung between 44% and 83% mid-run without),
# the depth pairs decoded into memory once, and the dense head (PRNetConfig.dense_head) with one
# input channel per map: on 12,000 pairs the dense supervision gave +2.5 points of validation
# accuracy after 5 epochs, and the single channel pays for the head's 10% of a step. Each pair
# is cut to a window of 160 map pixels around its objects (PRNetConfig.crop), so the 128 px
# input has 4.4 mm pixels instead of the whole map's 6.1 mm: quick 83.9% on the test split
# against 82.9% for the whole map, where a window of 128 (3.5 mm, but cutting objects in 39% of
# the pairs) gave 83.0%; the cpu preset 84.8% against 84.6%, within the noise, but better
# calibrated (docs/prnet.md). The compact trunk has two convolutions per stage
# (PRNetConfig.compact_depth = 2; 923,574 parameters against 579,542): the cpu preset, then 20
# epochs, reaches 86.3% on the test split and a time-reversal agreement of 96.3% against 84.8%
# and 94.5% with one, for a 1.3x longer step. "quick" is 7 epochs (about 15 minutes on 2 cores);
# "cpu" the same model trained for 30 (55 minutes alone on 2 cores): at 20 epochs validation was
# still rising, and two 30-epoch runs gain 0.7 and 0.9 points on the test split (87.0% and 87.2%
# against 86.3%, docs/prnet.md "More epochs"). (A 192 px whole-map model with a wider head, 10
# epochs, was no better than 128 px: docs/prnet.md.)
_CPU = dict(batch_size=32, optimizer="adam", lr=1e-3, weight_decay=1e-4, schedule="cosine",
            precise_bn_batches=50, in_memory=True, dense_weight=10.0,
            model=PRNetConfig(backbone="compact", fusion="early", input_size=128, head_channels=128,
                              fc=(256, 128), input_channels=1, dense_head=True, crop=160,
                              compact_depth=2))
PRESETS = {
    "paper": {},
    "cpu": dict(epochs=30, **_CPU),
    "quick": dict(epochs=7, **_CPU),
}


@dataclass(frozen=True)
class Processes:
    """Where this process stands in a torchrun job; the defaults are a single process."""
    rank: int = 0
    local_rank: int = 0
    world_size: int = 1
    backend: str | None = None          # "nccl" on GPUs, "gloo" on CPUs; None: no process group

    @property
    def main(self) -> bool:
        """Rank 0: the process that evaluates and writes."""
        return self.rank == 0


SINGLE = Processes()


def processes_from_env() -> Processes:
    """The job torchrun describes in WORLD_SIZE, RANK and LOCAL_RANK (an initialised process
    group wins); one process without them. A job of one process is a single process."""
    if dist.is_available() and dist.is_initialized():
        return Processes(dist.get_rank(), int(os.environ.get("LOCAL_RANK", 0)),
                         dist.get_world_size(), dist.get_backend())
    world = int(os.environ.get("WORLD_SIZE", 1))
    if world < 2:
        return SINGLE
    return Processes(int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", 0)), world,
                     "nccl" if torch.cuda.is_available() else "gloo")


def per_process_batch(cfg: "TrainConfig", procs: Processes) -> int:
    """The batch of one process: the global ``cfg.batch_size`` over the processes."""
    if cfg.batch_size % procs.world_size:
        raise ValueError(f"--batch-size {cfg.batch_size} is the global batch and must divide "
                         f"evenly over the {procs.world_size} processes")
    return cfg.batch_size // procs.world_size


def seed_everything(seed: int) -> torch.Generator:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    return torch.Generator().manual_seed(seed)


def load_data(cfg: TrainConfig, generator: torch.Generator, progress: bool = False,
              procs: Processes = SINGLE):
    """(train batches, val batches, description) from the CHID files of ``cfg``: batches
    streaming from the file (:class:`ThreadedBatches` or DataLoaders, ``cfg.loader``), or
    :class:`InMemoryBatches` with ``cfg.in_memory``. Both yield
    (before, after, label, reversed, target) batches; targets only for training, and only with a
    dense head. In a distributed run (``procs``) the training batches are this process's part
    of each epoch (:func:`per_process_batch` pairs each; set the epoch with :func:`set_epoch`),
    and only rank 0 gets validation batches (the others get None)."""
    import chid

    dense, color = cfg.dense_weight > 0, cfg.model.color
    train_pairs = chid.PushPairs(cfg.train, seg=dense, clearance=dense, color=color)
    cap = clearance_cap(train_pairs.path) if dense else None
    if cfg.max_pairs:
        train_pairs = Subset(train_pairs, range(min(cfg.max_pairs, len(train_pairs))))
        frame = train_pairs.dataset.frame.iloc[list(train_pairs.indices)]
    else:
        frame = train_pairs.frame
    if cfg.val:
        val_pairs = chid.PushPairs(cfg.val, color=color)
        train_idx = np.arange(len(frame))
    else:
        train_idx, val_idx = scene_split(frame, cfg.val_fraction, cfg.seed)
        # a reader of its own: validation needs no segmentation maps or clearances
        val_pairs = Subset(chid.PushPairs(cfg.train, color=color), val_idx)
    train_subset = Subset(train_pairs, train_idx)
    what = f"{len(train_subset) * (2 if cfg.reverse_negatives else 1)} train / {len(val_pairs)} val pairs"
    batch, split = per_process_batch(cfg, procs), procs.world_size > 1
    if cfg.in_memory:
        kw = dict(batch_size=batch, workers=cfg.workers, progress=progress, color=color)
        train = InMemoryBatches(train_subset, cfg.model, shuffle=True, drop_last=True,
                                reverse_negatives=cfg.reverse_negatives, generator=generator,
                                desc="loading train pairs", clearance_cap=cap, seed=cfg.seed,
                                num_replicas=procs.world_size, rank=procs.rank, **kw)
        val = InMemoryBatches(val_pairs, cfg.model, shuffle=False, drop_last=False,
                              reverse_negatives=False, generator=None, desc="loading val pairs",
                              **kw) if procs.main else None
        return train, val, what + " in memory"
    train_set = PairDataset(train_subset, cfg.reverse_negatives, cap, color)
    threads = cfg.loader == "threads" and cap is None
    if threads or cfg.read_block > 1:
        sampler = BlockShuffleSampler(train_set, cfg.read_block, seed=cfg.seed,
                                      num_replicas=procs.world_size, rank=procs.rank)
    elif split:
        sampler = DistributedSampler(train_set, procs.world_size, procs.rank, seed=cfg.seed)
    else:
        sampler = None     # DataLoader's shuffle with the seeded generator, as before
    share = len(train_set) if sampler is None else len(sampler)
    if threads:
        train_loader = ThreadedBatches(train_subset, batch, cfg.workers, sampler=sampler,
                                       drop_last=share > batch,
                                       reverse_negatives=cfg.reverse_negatives, color=color)
        val_loader = ThreadedBatches(val_pairs, batch, cfg.workers,
                                     color=color) if procs.main else None
        return train_loader, val_loader, what
    val_set = PairDataset(val_pairs, color=color)
    kw = dict(batch_size=batch, num_workers=cfg.workers,
              persistent_workers=cfg.workers > 0, pin_memory=torch.cuda.is_available())
    train_loader = DataLoader(train_set, shuffle=sampler is None, sampler=sampler,
                              drop_last=share > batch, generator=generator, **kw)
    val_loader = DataLoader(val_set, shuffle=False, **kw) if procs.main else None
    return train_loader, val_loader, what


def set_epoch(batches, epoch: int) -> None:
    """Tell a distributed or block sampler which epoch's order to serve (no-op for the rest)."""
    target = batches if isinstance(batches, InMemoryBatches) else getattr(batches, "sampler", None)
    if hasattr(target, "set_epoch"):
        target.set_epoch(epoch)


class TrainForward(nn.Module):
    """PR-Net's training forward, logits or (logits, dense maps), as one module's forward: DDP
    reduces the gradients of what runs through the forward of the module it wraps, and
    ``forward_dense`` is not ``PRNet.forward``."""

    def __init__(self, model: PRNet):
        super().__init__()
        self.model = model

    def forward(self, before, after, dense: bool = False):
        return self.model.forward_dense(before, after) if dense else self.model(before, after)


def unwrap(model) -> PRNet:
    """The PRNet inside a DDP-wrapped :class:`TrainForward` (or the PRNet itself)."""
    return model.module.model if isinstance(model, DistributedDataParallel) else model


def forward(model, before: torch.Tensor, after: torch.Tensor, device, dense: bool = False):
    """Logits of a batch of (B, M, H, W) state-map pairs (:func:`prnet.model.prepare`); with
    ``dense``, (logits, the dense head's maps). ``model``: a PRNet, or a DDP-wrapped
    :class:`TrainForward`."""
    cfg = unwrap(model).config
    b, a = frame(before.to(device, non_blocking=True), after.to(device, non_blocking=True), cfg)
    b, a = prepare(b, cfg), prepare(a, cfg)
    if isinstance(model, DistributedDataParallel):
        return model(b, a, dense)
    return model.forward_dense(b, a) if dense else model(b, a)


def all_sum(values: list[float], device) -> list[float]:
    """``values`` summed over the processes of a distributed run (unchanged in a single one)."""
    if not (dist.is_available() and dist.is_initialized()):
        return values
    t = torch.tensor(values, dtype=torch.float64, device=device)
    dist.all_reduce(t)
    return t.tolist()


def batch_loss(model, before, after, label, target, device, dense_weight: float = 0.0):
    """(logits, loss) of an augmented training batch: the cross-entropy, plus ``dense_weight``
    times the dense head's mean squared error against ``target`` (cut to the pair's crop window
    like its maps, then pooled to the head's size)."""
    if dense_weight > 0:     # cut once here: forward's frame leaves maps at the window's side
        before, after, target = frame_with_target(before, after, target, unwrap(model).config)
        logits, dense = forward(model, before, after, device, dense=True)
        target = F.adaptive_avg_pool2d(target.to(device), dense.shape[-2:])
        return logits, F.cross_entropy(logits, label) + dense_weight * F.mse_loss(dense.float(), target)
    logits = forward(model, before, after, device)
    return logits, F.cross_entropy(logits, label)


def train_one_epoch(model, loader, optimizer, scheduler, scaler, device, epoch: int,
                    progress: bool, flips: bool, generator: torch.Generator,
                    dense_weight: float = 0.0) -> dict:
    from tqdm import tqdm

    model.train()
    total = correct = 0
    loss_sum = wait = 0.0
    t_start = t_end = time.perf_counter()
    bar = tqdm(loader, desc=f"epoch {epoch}", unit="batch", disable=not progress, leave=False)
    for before, after, label, reversed_, target in bar:
        t_data = time.perf_counter()
        wait += t_data - t_end
        before, after, label, target = augment(before, after, label, reversed_, target, flips,
                                               generator)
        label = label.to(device)
        with torch.autocast(device.type, enabled=scaler.is_enabled()):
            logits, loss = batch_loss(model, before, after, label, target, device, dense_weight)
        optimizer.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        scaler.step(optimizer)
        scaler.update()
        scheduler.step()
        n = len(label)
        total += n
        loss_sum += loss.item() * n
        correct += (logits.argmax(1) == label).sum().item()
        t_end = time.perf_counter()
        bar.set_postfix(loss=f"{loss_sum / total:.3f}", acc=f"{correct / total:.3f}",
                        pairs_s=f"{total / max(t_end - t_start, 1e-9):.0f}")
    bar.close()
    elapsed = time.perf_counter() - t_start
    total, loss_sum, correct = all_sum([total, loss_sum, correct], device)   # all processes' pairs
    return {"train_loss": loss_sum / max(total, 1), "train_acc": correct / max(total, 1),
            "train_pairs_per_s": total / max(elapsed, 1e-9),
            "data_wait_share": wait / max(elapsed, 1e-9)}


@torch.no_grad()
def precise_batchnorm(model, loader, device, batches: int, flips: bool, generator) -> None:
    """Re-estimate every BatchNorm's running statistics as the plain average over ``batches``
    training batches with the current weights (PreciseBN, Wu & Johnson 2021).

    The running averages that training keeps lag behind the weights at high learning rates, so
    evaluation normalises with statistics of older weights; this pass makes validation (and so
    ``best.pt``) measure the network as it is. Costs ``batches`` forward passes.

    In a distributed run every process averages its own ``batches`` batches, then the processes'
    means and second moments (variance + mean^2) are averaged, so every process ends with the
    statistics of all their batches together (the batches are of equal size; each batch's
    variance keeps BatchNorm's unbiased estimate). With SyncBatchNorm they are equal already.
    """
    norms = [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    if not norms or batches < 1:
        return
    momenta = [m.momentum for m in norms]
    for m in norms:
        m.reset_running_stats()
        m.momentum = None                 # a cumulative average over the pass
    model.train()
    for i, (before, after, label, reversed_, target) in enumerate(loader):
        if i == batches:
            break
        before, after, _, _ = augment(before, after, label, reversed_, target, flips, generator)
        forward(model, before, after, device)
    for m, momentum in zip(norms, momenta):
        m.momentum = momentum
    if dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
        world = dist.get_world_size()
        for m in norms:
            moments = torch.stack([m.running_mean, m.running_var + m.running_mean ** 2])
            dist.all_reduce(moments)
            mean, square = moments / world
            m.running_mean.copy_(mean)
            m.running_var.copy_(square - mean ** 2)


@torch.inference_mode()
def evaluate(model, loader, device) -> dict:
    """Loss, accuracy and the per-pair P(separation) and labels over a loader."""
    model.eval()
    loss_fn = nn.CrossEntropyLoss(reduction="sum")
    probs, labels, loss_sum = [], [], 0.0
    for before, after, label, *_ in loader:
        logits = forward(model, before, after, device).float()
        loss_sum += loss_fn(logits, label.to(device)).item()
        probs.append(torch.softmax(logits, 1)[:, 1].cpu())
        labels.append(label)
    p, y = torch.cat(probs).numpy(), torch.cat(labels).numpy()
    return {"loss": loss_sum / max(len(y), 1), "acc": float(((p >= DECISION_THRESHOLD) == y).mean()) if len(y) else 0.0,
            "probability": p, "label": y}


def _plot_curves(rows: list[dict], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    epochs = [r["epoch"] for r in rows]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    ax1.plot(epochs, [r["train_loss"] for r in rows], label="train")
    ax1.plot(epochs, [r["val_loss"] for r in rows], label="val")
    ax1.set(xlabel="epoch", ylabel="cross-entropy", title="loss")
    ax2.plot(epochs, [r["train_acc"] for r in rows], label="train")
    ax2.plot(epochs, [r["val_acc"] for r in rows], label="val")
    ax2.set(xlabel="epoch", ylabel="accuracy", title="accuracy", ylim=(0.4, 1.0))
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)


def make_optimizer(cfg: TrainConfig, model: nn.Module) -> torch.optim.Optimizer:
    if cfg.optimizer == "sgd":
        return torch.optim.SGD(model.parameters(), lr=cfg.lr, momentum=cfg.momentum,
                               weight_decay=cfg.weight_decay)
    return torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)


def make_scheduler(cfg: TrainConfig, optimizer, steps_per_epoch: int):
    """Per-step learning-rate schedule: constant (the paper) or cosine decay over all epochs."""
    if cfg.schedule == "constant":
        return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: 1.0)
    return torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=cfg.epochs * steps_per_epoch)


def main(cfg: TrainConfig, resume: bool = False, progress: bool = True,
         device: torch.device | None = None, command: str | None = None) -> dict:
    """Train, writing into ``cfg.out``: last.pt, best.pt, metrics.csv, curves.png and config.json
    (``cfg``, the ``command`` line that ran it, and the effective batch and learning rate).
    Returns the best validation accuracy, the history and the trained ``model``.

    Under torchrun (WORLD_SIZE > 1 in the environment) it first joins the process group torchrun
    describes (NCCL on GPUs, each process on the GPU of its LOCAL_RANK; gloo on CPUs), unless one
    is initialised already, and leaves it at the end; :func:`train` does the rest.
    """
    procs = processes_from_env()
    per_process_batch(cfg, procs)                 # refuse an uneven split before anything starts
    owns_group = procs.world_size > 1 and not dist.is_initialized()
    if owns_group:
        if procs.backend == "nccl":
            torch.cuda.set_device(procs.local_rank)
        dist.init_process_group(procs.backend)    # env://: MASTER_ADDR, MASTER_PORT, RANK, ...
    try:
        if device is None and procs.backend == "nccl":
            device = torch.device("cuda", procs.local_rank)
        return train(cfg, procs, resume, progress and procs.main, device or default_device(),
                     command)
    finally:
        if owns_group:
            dist.destroy_process_group()


def train(cfg: TrainConfig, procs: Processes, resume: bool, progress: bool, device: torch.device,
          command: str | None) -> dict:
    """The training of :func:`main` in this process of ``procs``.

    A distributed run wraps the model in DistributedDataParallel (with SyncBatchNorm on GPUs when
    ``cfg.sync_batchnorm``), gives each process its own random streams (seeds ``seed + 2 rank``
    and ``seed + 2 rank + 1``; rank 0 keeps a single process's), evaluates and writes on rank 0
    only, and saves every process's random state in ``last.pt`` so that ``--resume`` with the
    same number of processes continues exactly.
    """
    out = Path(cfg.out)
    last, best = out / "last.pt", out / "best.pt"
    distributed = procs.world_size > 1
    if out.exists() and any(out.iterdir()) and not resume:
        raise FileExistsError(f"{out} is not empty; pass --resume to continue that run, or "
                              f"choose another --out")
    if distributed:
        dist.barrier()                            # every process has looked before rank 0 writes
    if procs.main:
        out.mkdir(parents=True, exist_ok=True)
    generator = seed_everything(cfg.seed + 2 * procs.rank)
    model = PRNet(cfg.model)
    if cfg.pretrained:
        backbone = get_backbone(cfg.model.backbone)
        for trunk in model.trunks():
            load_pretrained(trunk, backbone, cfg.pretrained)
    model.to(device)
    sync_bn = distributed and cfg.sync_batchnorm and device.type == "cuda"
    net = model
    if distributed:
        if sync_bn:
            model = nn.SyncBatchNorm.convert_sync_batchnorm(model)
        # DDP starts every process from rank 0's weights and buffers
        net = DistributedDataParallel(TrainForward(model),
                                      device_ids=[device.index] if device.type == "cuda" else None)
    augment_rng = torch.Generator().manual_seed(cfg.seed + 2 * procs.rank + 1)  # flips, here
    train_loader, val_loader, what = load_data(cfg, generator, progress, procs)
    optimizer = make_optimizer(cfg, model)
    scheduler = make_scheduler(cfg, optimizer, len(train_loader))
    scaler = torch.amp.GradScaler(device.type, enabled=device.type == "cuda")
    rows, start, best_acc = [], 1, -1.0
    if resume and last.exists():
        state = read_checkpoint(last)
        try:
            saved = from_dict(TrainConfig, state["train_config"])
        except (KeyError, TypeError, ValueError) as e:
            raise CheckpointError(f"{last}: damaged training config ({e})") from None
        if dataclasses.replace(saved, epochs=cfg.epochs) != cfg:
            raise CheckpointError(f"{last} was trained with another configuration; resume with "
                                  f"the same arguments (only --epochs may change)")
        saved_world = int(state.get("world_size", 1))
        if saved_world != procs.world_size:
            raise CheckpointError(f"{last} was trained by {saved_world} process(es); resume it "
                                  f"with {saved_world}, not {procs.world_size} (the data order, "
                                  f"the batch per process and the random streams depend on it)")
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        scaler.load_state_dict(state["scaler"])
        rng_cpu, rng_augment = ((state["rng_cpu"], state["rng_augment"]) if not distributed
                                else state["rng_ranks"][procs.rank])
        torch.set_rng_state(rng_cpu)
        generator.set_state(state["rng_loader"])
        augment_rng.set_state(rng_augment)
        rows, best_acc, start = state["history"], state["best_acc"], state["epoch"] + 1
    batch = per_process_batch(cfg, procs)
    effective = {"processes": procs.world_size, "backend": procs.backend,
                 "batch_per_process": batch, "global_batch": cfg.batch_size, "lr": cfg.lr,
                 "batchnorm": ("none" if not any(isinstance(m, nn.modules.batchnorm._BatchNorm)
                                                 for m in model.modules())
                               else "SyncBatchNorm" if sync_bn
                               else "per process" if distributed else "BatchNorm")}
    if procs.main:
        write_json(out / "config.json", {"command": command, "config": to_dict(cfg),
                                          "effective": effective})
    if progress:
        where = f"{device}" + (f" x {procs.world_size} processes ({procs.backend}, BatchNorm: "
                               f"{effective['batchnorm']})" if distributed else "")
        print(f"prnet-train: {what}, {cfg.model.backbone} on {where}, global batch "
              f"{cfg.batch_size} ({batch} per process), lr {cfg.lr:g}, epochs {start}..{cfg.epochs}",
              file=sys.stderr)
    for epoch in range(start, cfg.epochs + 1):
        t0 = time.perf_counter()
        set_epoch(train_loader, epoch)
        row = {"epoch": epoch, **train_one_epoch(net, train_loader, optimizer, scheduler, scaler,
                                                 device, epoch, progress, cfg.flips, augment_rng,
                                                 cfg.dense_weight)}
        precise_batchnorm(model, train_loader, device, cfg.precise_bn_batches, cfg.flips, augment_rng)
        rng_ranks = None
        if distributed:   # every process's random streams, for an exact resume
            rng_ranks = [None] * procs.world_size
            dist.all_gather_object(rng_ranks, [torch.get_rng_state(), augment_rng.get_state()])
        if procs.main:
            val = evaluate(model, val_loader, device)
            row.update(val_loss=val["loss"], val_acc=val["acc"], seconds=time.perf_counter() - t0)
            rows.append(row)
            extra = dict(train_config=to_dict(cfg), epoch=epoch,
                         history=rows, val_acc=val["acc"])
            if val["acc"] > best_acc:
                best_acc = val["acc"]
                save_checkpoint(best, model, **extra)
            save_checkpoint(last, model, optimizer=optimizer.state_dict(),
                            scheduler=scheduler.state_dict(), scaler=scaler.state_dict(),
                            rng_cpu=torch.get_rng_state(), rng_loader=generator.get_state(),
                            rng_augment=augment_rng.get_state(), best_acc=best_acc,
                            **({"world_size": procs.world_size, "rng_ranks": rng_ranks}
                               if distributed else {}), **extra)
            write_csv(out / "metrics.csv", rows)
            _plot_curves(rows, out / "curves.png")
        if distributed:   # rank 0's history (and its files written) before anyone goes on
            shared = [rows, best_acc]
            dist.broadcast_object_list(shared, src=0)
            rows, best_acc = shared
        if progress:
            row = rows[-1]
            print(f"epoch {epoch}: train loss {row['train_loss']:.4f} acc {row['train_acc']:.3f}, "
                  f"val loss {row['val_loss']:.4f} acc {row['val_acc']:.3f}, "
                  f"{row['train_pairs_per_s']:.0f} pairs/s, data wait {row['data_wait_share']:.0%}",
                  file=sys.stderr)
    return {"best_val_acc": best_acc, "history": rows, "model": model}


def _preset_help(text: str, name: str) -> str:
    """``text`` and the default of an option that the presets may set, from TrainConfig (or
    PRNetConfig for model fields) and :data:`PRESETS`: the paper's value, then each preset's."""
    model = name in {f.name for f in dataclasses.fields(PRNetConfig)}

    def value(preset: dict):
        if model:
            return getattr(preset.get("model", field_default(TrainConfig, "model")), name)
        return preset.get(name, field_default(TrainConfig, name))

    paper, others = value(PRESETS["paper"]), {}
    for k, v in PRESETS.items():
        if value(v) != paper:
            others.setdefault(value(v), []).append(k)
    return f"{text} (default {paper}" + "".join(
        f"; --preset {'/'.join(ks)}: {v}" for v, ks in others.items()) + ")"


def get_args_parser() -> argparse.ArgumentParser:
    """Options; those the presets set default to None (the preset's value), the rest to
    TrainConfig's."""
    from chid.cli import OneLineParser

    def default(name):
        return field_default(TrainConfig, name)

    p = OneLineParser(prog="prnet-train", description="Train PR-Net on CHID push pairs.")
    p.add_argument("--train", required=True, help="CHID training file")
    p.add_argument("--val", default=default("val"),
                   help="CHID validation file (default: cut from --train)")
    p.add_argument("--val-fraction", type=float, default=default("val_fraction"),
                   help="share of training scenes held out when there is no --val "
                        "(default %(default)s)")
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--backbone", choices=sorted(BACKBONES), default=None,
                   help=_preset_help("trunk", "backbone"))
    p.add_argument("--shared-trunk", action="store_true", help="one trunk for before and after")
    p.add_argument("--color", action=argparse.BooleanOptionalAction, default=None,
                   help=_preset_help("also the color-state-maps (compact trunk only)", "color"))
    p.add_argument("--input-size", type=int, default=None,
                   help=_preset_help("network input side", "input_size"))
    p.add_argument("--crop", type=int, default=None,
                   help=_preset_help("side in map pixels of the window around the objects that "
                                     "each pair is cut to before the resize, 0 = the whole map",
                                     "crop"))
    p.add_argument("--compact-depth", type=int, default=None,
                   help=_preset_help("convolutions per stage of the compact trunk",
                                     "compact_depth"))
    p.add_argument("--epochs", type=int, default=None, help=_preset_help("epochs", "epochs"))
    p.add_argument("--batch-size", type=int, default=None,
                   help=_preset_help("pairs per step", "batch_size"))
    p.add_argument("--optimizer", choices=OPTIMIZERS, default=None,
                   help=_preset_help("sgd, or adam (AdamW)", "optimizer"))
    p.add_argument("--lr", type=float, default=None, help=_preset_help("learning rate", "lr"))
    p.add_argument("--momentum", type=float, default=None,
                   help=_preset_help("SGD momentum", "momentum"))
    p.add_argument("--weight-decay", type=float, default=None,
                   help=_preset_help("weight decay", "weight_decay"))
    p.add_argument("--schedule", choices=SCHEDULES, default=None,
                   help=_preset_help("learning rate schedule", "schedule"))
    p.add_argument("--no-flips", action="store_true", help="no random horizontal/vertical flips")
    p.add_argument("--reverse-negatives", action="store_true",
                   help="add time-reversed pairs (after, before) labelled 0")
    p.add_argument("--pretrained", default=default("pretrained"),
                   help="PATH of a torchvision state dict, or 'imagenet' (needs the internet)")
    p.add_argument("--preset", choices=sorted(PRESETS), default="paper",
                   help="paper (default: VGG-16, the paper's training), cpu (the CPU "
                        "configuration) or quick; explicit options override it")
    p.add_argument("--quick", action="store_true", help="same as --preset quick")
    p.add_argument("--max-pairs", type=int, default=default("max_pairs"),
                   help="use only the first N pairs")
    p.add_argument("--workers", type=int, default=default("workers"),
                   help="data loading threads or processes (--loader; default %(default)s)")
    p.add_argument("--loader", choices=LOADERS, default=default("loader"),
                   help="when streaming: reader threads of this process (default) or "
                        "DataLoader worker processes")
    p.add_argument("--in-memory", action=argparse.BooleanOptionalAction, default=None,
                   help=_preset_help("decode all depth pairs into memory once at the input size",
                                     "in_memory"))
    p.add_argument("--read-block", type=int, default=default("read_block"),
                   help="when streaming, shuffle blocks of this many consecutive pairs and read "
                        "each with one call (default %(default)s: single pairs)")
    p.add_argument("--sync-batchnorm", action=argparse.BooleanOptionalAction,
                   default=default("sync_batchnorm"),
                   help="under torchrun on GPUs, BatchNorm over the global batch (default "
                        "%(default)s; CPU processes always normalise their own part)")
    p.add_argument("--seed", type=int, default=default("seed"), help="default %(default)s")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    return p


def config_from_args(args) -> TrainConfig:
    base = dict(PRESETS["quick" if args.quick else args.preset])
    model = base.pop("model", PRNetConfig())
    model_over = {k: v for k, v in (("backbone", args.backbone), ("input_size", args.input_size),
                                    ("color", args.color), ("crop", args.crop),
                                    ("compact_depth", args.compact_depth)) if v is not None}
    if args.shared_trunk:
        model_over["shared_trunk"] = True
    model = dataclasses.replace(model, **model_over)
    over = {k: v for k, v in (("epochs", args.epochs), ("batch_size", args.batch_size),
                              ("optimizer", args.optimizer), ("lr", args.lr),
                              ("momentum", args.momentum), ("weight_decay", args.weight_decay),
                              ("schedule", args.schedule), ("in_memory", args.in_memory))
            if v is not None}
    return TrainConfig(train=args.train, val=args.val, val_fraction=args.val_fraction, out=args.out,
                       model=model, flips=not args.no_flips, reverse_negatives=args.reverse_negatives,
                       pretrained=args.pretrained, max_pairs=args.max_pairs, seed=args.seed,
                       workers=args.workers, read_block=args.read_block, loader=args.loader,
                       sync_batchnorm=args.sync_batchnorm, **{**base, **over})


def cli(argv=None) -> int:
    """prnet-train. Exit status 2 for option values that make no sense, 1 for files or a run
    that cannot be read or continued (chid.cli's rule), 130 when interrupted.

    Under torchrun every process runs this; the errors that every process meets alike (options,
    input files) are printed by rank 0 alone, the others by the process they happened in."""
    from chid.cli import FAILURE, INTERRUPTED, USAGE_ERROR, fail
    from chid.schema import open_pairs

    prog = "prnet-train"
    args = get_args_parser().parse_args(argv)
    procs = processes_from_env()

    def refuse(message: str, status: int) -> int:     # the same on every process: rank 0 says it
        return fail(prog, message, status) if procs.main else status

    try:
        cfg = config_from_args(args)
        per_process_batch(cfg, procs)
    except ValueError as e:
        return refuse(str(e), USAGE_ERROR)
    command = shlex.join([prog, *(sys.argv[1:] if argv is None else argv)])
    try:
        for path in filter(None, (cfg.train, cfg.val)):
            open_pairs(path).close()
    except (OSError, ValueError) as e:                 # SchemaError
        return refuse(str(e), FAILURE)
    try:
        main(cfg, resume=args.resume, progress=not args.quiet, command=command)
    except (OSError, RuntimeError, ValueError) as e:   # SchemaError, CheckpointError: ValueErrors
        where = f"rank {procs.rank} of {procs.world_size}: " if procs.world_size > 1 else ""
        return fail(prog, where + str(e))
    except KeyboardInterrupt:
        print(f"{prog}: interrupted; rerun with --resume to continue", file=sys.stderr)
        return INTERRUPTED
    return 0


if __name__ == "__main__":
    sys.exit(cli())
