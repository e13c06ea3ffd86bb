"""PR-Net's training as a standalone classifier on CHID pairs (prnet-train, :mod:`prnet.cli`).

Flat functions in order: :func:`load_data`, :func:`train_one_epoch` (with :func:`batch_loss`
and :func:`precise_batchnorm`), :func:`evaluate`, :func:`train` and :func:`main`. The config
and its presets are :mod:`prnet.config`; the datasets, in-memory batches and augmentation are
:mod:`prnet.data`; the processes of a torchrun job are :mod:`prnet.distributed`.

Under ``torchrun`` (``torchrun --nproc_per_node N --no-python prnet-train ...``) it trains with
DistributedDataParallel, one process per GPU (NCCL) or CPU process (gloo); the process group is
made from the environment torchrun sets, and a single process trains exactly as without it.
``batch_size`` stays the global batch (the paper's 32), split evenly over the processes; each
process reads its part of every epoch through a distributed sampler; only rank 0 evaluates and
writes. See :func:`main` and docs/prnet.md.
"""
from __future__ import annotations

import random
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.data import DataLoader, DistributedSampler, Subset

from chid.config import from_dict, to_dict
from chid.files import atomic_path, first_difference, write_csv, write_json
from chid.sampler import BlockShuffleSampler
from prnet import distributed
from prnet.backbones import get_backbone, load_pretrained
from prnet.checkpoint import CheckpointError, default_device, read_checkpoint, save_checkpoint
from prnet.config import TrainConfig
from prnet.data import (InMemoryBatches, PairDataset, ThreadedBatches, augment, clearance_cap,
                        frame_with_target, reverse_delta, scene_split)
from prnet.distributed import SINGLE, Processes, per_process_batch, processes_from_env, unwrap
from prnet.model import DECISION_THRESHOLD, PRNet, frame, prepare


def seed_everything(seed: int) -> torch.Generator:
    """Seed Python's, numpy's and torch's global generators with ``seed``; return a torch
    generator of its own for the data order, seeded alike."""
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
    dense head; with the dS head (``cfg.model.delta_weight``), training and validation batches
    add the pairs' dS as a sixth element. In a distributed run (``procs``) the training batches
    are this process's part of each epoch (:func:`per_process_batch` pairs each; set the epoch
    with :func:`set_epoch`), and only rank 0 gets validation batches (the others get None)."""
    import chid

    dense, color, delta = cfg.dense_weight > 0, cfg.model.color, cfg.model.delta_head
    train_pairs = chid.PushPairs(cfg.train, seg=dense, clearance=dense, color=color, delta=delta)
    cap = clearance_cap(train_pairs.path) if dense else None
    if cfg.max_pairs:
        train_pairs = Subset(train_pairs, range(min(cfg.max_pairs, len(train_pairs))))
        frame = train_pairs.dataset.frame.iloc[list(train_pairs.indices)]
    else:
        frame = train_pairs.frame
    if cfg.val:
        val_pairs = chid.PushPairs(cfg.val, color=color, delta=delta)
        train_idx = np.arange(len(frame))
    else:
        train_idx, val_idx = scene_split(frame, cfg.val_fraction, cfg.seed)
        # a reader of its own: validation needs no segmentation maps or clearances
        val_pairs = Subset(chid.PushPairs(cfg.train, color=color, delta=delta), val_idx)
    train_subset = Subset(train_pairs, train_idx)
    what = f"{len(train_subset) * (2 if cfg.reverse_negatives else 1)} train / {len(val_pairs)} val pairs"
    batch, split = per_process_batch(cfg, procs), procs.world_size > 1
    if cfg.in_memory:
        kw = dict(batch_size=batch, workers=cfg.workers, progress=progress, color=color,
                  delta=delta)
        train = InMemoryBatches(train_subset, cfg.model, shuffle=True, drop_last=True,
                                reverse_negatives=cfg.reverse_negatives, generator=generator,
                                desc="loading train pairs", clearance_cap=cap, seed=cfg.seed,
                                num_replicas=procs.world_size, rank=procs.rank, **kw)
        val = InMemoryBatches(val_pairs, cfg.model, shuffle=False, drop_last=False,
                              reverse_negatives=False, generator=None, desc="loading val pairs",
                              **kw) if procs.main else None
        return train, val, what + " in memory"
    train_set = PairDataset(train_subset, cfg.reverse_negatives, cap, color, delta)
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
                                       reverse_negatives=cfg.reverse_negatives, color=color,
                                       delta=delta)
        val_loader = ThreadedBatches(val_pairs, batch, cfg.workers, color=color,
                                     delta=delta) if procs.main else None
        return train_loader, val_loader, what
    val_set = PairDataset(val_pairs, color=color, delta=delta)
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


def _inputs(model, before: torch.Tensor, after: torch.Tensor, device):
    """The model's input images of a batch of (B, M, H, W) state-map pairs: framed
    (:func:`prnet.model.frame`) and prepared (:func:`prnet.model.prepare`) on ``device``."""
    cfg = unwrap(model).config
    b, a = frame(before.to(device, non_blocking=True), after.to(device, non_blocking=True), cfg)
    return prepare(b, cfg), prepare(a, cfg)


def forward(model, before: torch.Tensor, after: torch.Tensor, device):
    """Logits of a batch of (B, M, H, W) state-map pairs (:func:`prnet.model.prepare`).
    ``model``: a PRNet, or a DDP-wrapped :class:`prnet.distributed.TrainForward`."""
    return model(*_inputs(model, before, after, device))


def forward_heads(model, before: torch.Tensor, after: torch.Tensor, device):
    """(logits, the dense head's maps or None, the dS head's (B,) prediction or None) of a batch
    of state-map pairs, as :func:`forward` (:meth:`prnet.model.PRNet.forward_heads`)."""
    b, a = _inputs(model, before, after, device)
    if distributed.is_wrapped(model):
        return model(b, a, heads=True)
    return model.forward_heads(b, a)


def batch_loss(model, before, after, label, target, device, dense_weight: float = 0.0,
               delta: torch.Tensor | None = None):
    """(logits, loss) of an augmented training batch: the cross-entropy, plus ``dense_weight``
    times the dense head's mean squared error against ``target`` (cut to the pair's crop window
    like its maps, then pooled to the head's size), plus, for a model with the dS head and a
    ``delta`` given (the batch's dS, :func:`prnet.data.reverse_delta` applied), the model's
    ``delta_weight`` times the head's mean squared error against it."""
    cfg = unwrap(model).config
    delta = delta if cfg.delta_head else None
    if dense_weight > 0:     # cut once here: forward's frame leaves maps at the window's side
        before, after, target = frame_with_target(before, after, target, cfg)
    if dense_weight == 0 and delta is None:
        logits = forward(model, before, after, device)
        return logits, F.cross_entropy(logits, label)
    logits, dense, predicted = forward_heads(model, before, after, device)
    loss = F.cross_entropy(logits, label)
    if dense_weight > 0:
        target = F.adaptive_avg_pool2d(target.to(device), dense.shape[-2:])
        loss = loss + dense_weight * F.mse_loss(dense.float(), target)
    if delta is not None:
        loss = loss + cfg.delta_weight * F.mse_loss(predicted.float(), delta.to(device))
    return logits, loss


def train_one_epoch(model, loader, optimizer, scheduler, scaler, device, epoch: int,
                    progress: bool, flips: bool, generator: torch.Generator,
                    dense_weight: float = 0.0) -> dict:
    from tqdm import tqdm

    model.train()
    total = correct = 0
    loss_sum = wait = 0.0
    t_start = t_end = time.perf_counter()
    bar = tqdm(loader, desc=f"epoch {epoch}", unit="batch", disable=not progress, leave=False)
    for before, after, label, reversed_, target, *change in bar:
        t_data = time.perf_counter()
        wait += t_data - t_end
        delta = reverse_delta(change[0], reversed_) if change else None    # with the dS head
        before, after, label, target = augment(before, after, label, reversed_, target, flips,
                                               generator)
        label = label.to(device)
        with torch.autocast(device.type, enabled=scaler.is_enabled()):
            logits, loss = batch_loss(model, before, after, label, target, device, dense_weight,
                                      delta)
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
    # all processes' pairs
    total, loss_sum, correct = distributed.all_sum([total, loss_sum, correct], device)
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
    for i, (before, after, label, reversed_, target, *_) in enumerate(loader):
        if i == batches:
            break
        before, after, _, _ = augment(before, after, label, reversed_, target, flips, generator)
        forward(model, before, after, device)
    for m, momentum in zip(norms, momenta):
        m.momentum = momentum
    distributed.average_batchnorm(norms)


@torch.inference_mode()
def evaluate(model, loader, device) -> dict:
    """Loss, accuracy and the per-pair P(separation) and labels over a loader; for a model with
    the dS head and batches with dS (:func:`load_data`), also ``delta_mae``, the mean absolute
    error of its prediction."""
    model.eval()
    loss_fn = nn.CrossEntropyLoss(reduction="sum")
    probs, labels, errors, loss_sum = [], [], [], 0.0
    for before, after, label, *rest in loader:
        if unwrap(model).config.delta_head and len(rest) == 3:     # (reversed, target, dS)
            logits, _, predicted = forward_heads(model, before, after, device)
            errors.append((predicted.float().cpu() - rest[2]).abs())
        else:
            logits = forward(model, before, after, device)
        logits = logits.float()
        loss_sum += loss_fn(logits, label.to(device)).item()
        probs.append(torch.softmax(logits, 1)[:, 1].cpu())
        labels.append(label)
    p, y = torch.cat(probs).numpy(), torch.cat(labels).numpy()
    out = {"loss": loss_sum / max(len(y), 1),
           "acc": float(((p >= DECISION_THRESHOLD) == y).mean()) if len(y) else 0.0,
           "probability": p, "label": y}
    if errors:
        out["delta_mae"] = float(torch.cat(errors).mean())
    return out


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


# What a run folder holds. last.pt is written last in each epoch: a run stopped anywhere (Ctrl-C,
# kill -9, a full disk) resumes from the last epoch whose every file was written, and redoes the
# one after it, rewriting that epoch's best.pt, metrics.csv and curves.png.
RUN_FILES = ("config.json", "best.pt", "metrics.csv", "curves.png", "last.pt")
# The settings that --resume may change, because the run computes the same with them: the data
# loading threads or processes, the folder's place (a run moved), and the number of epochs, whose
# first N of a longer run are the run of N epochs under a constant learning rate (a cosine
# schedule decays over the run's epochs: check_resume refuses to change them then). Every other
# setting defines the model, the data or the optimisation, and must stay.
RESUMABLE = ("epochs", "workers", "out")


def check_resume(last: Path, cfg: TrainConfig, procs: Processes) -> dict:
    """The checkpoint ``last.pt`` that ``--resume`` continues with ``cfg`` in ``procs``, after
    checking that it may: a :class:`CheckpointError` naming the first setting that differs
    (:func:`chid.files.first_difference`: the setting, and its value started and now) where one
    other than :data:`RESUMABLE` does, where ``epochs`` changes under a cosine schedule or ends
    before the epochs already finished, or where the number of processes is not the saved one."""
    state = read_checkpoint(last)
    try:
        saved = from_dict(TrainConfig, state["train_config"])
        done = int(state["epoch"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{last}: damaged training config ({e})") from None
    started, now = to_dict(saved), to_dict(cfg)
    differs = first_difference({k: v for k, v in started.items() if k not in RESUMABLE},
                               {k: v for k, v in now.items() if k not in RESUMABLE})
    if differs:
        raise CheckpointError(f"{last} was trained with other settings ({differs}); resume with "
                              f"the same ones (only --epochs and --workers may change)")
    if cfg.epochs != saved.epochs and cfg.schedule == "cosine":
        raise CheckpointError(f"{last} was trained with other settings "
                              f"({first_difference(saved.epochs, cfg.epochs, 'epochs')}); a "
                              f"cosine schedule decays over the epochs a run started with, so "
                              f"only a run with --schedule constant can change them")
    if cfg.epochs < done:
        raise CheckpointError(f"{last} has finished {done} epochs; --epochs {cfg.epochs} would "
                              f"end before them (give at least {done})")
    saved_world = int(state.get("world_size", 1))
    if saved_world != procs.world_size:
        raise CheckpointError(f"{last} was trained by {saved_world} process(es); resume it "
                              f"with {saved_world}, not {procs.world_size} (the data order, "
                              f"the batch per process and the random streams depend on it)")
    return state


def restore(state: dict, procs: Processes, model, optimizer, scheduler, scaler,
            generator: torch.Generator, augment_rng: torch.Generator) -> tuple[list, float, int]:
    """Load the run of a ``last.pt`` (``state``, from :func:`check_resume`) into the training
    state for ``--resume``: (the history, the best validation accuracy, the next epoch)."""
    model.load_state_dict(state["model"])
    optimizer.load_state_dict(state["optimizer"])
    scheduler.load_state_dict(state["scheduler"])
    scaler.load_state_dict(state["scaler"])
    rng_cpu, rng_augment = ((state["rng_cpu"], state["rng_augment"]) if procs.world_size < 2
                            else state["rng_ranks"][procs.rank])
    torch.set_rng_state(rng_cpu)
    generator.set_state(state["rng_loader"])
    augment_rng.set_state(rng_augment)
    return state["history"], state["best_acc"], state["epoch"] + 1


def check_run_folder(out: Path, resume: bool) -> None:
    """Refuse a run folder that this run may not write: one that holds anything without
    ``resume`` (a FileExistsError), or, with ``resume`` but no ``last.pt`` to continue, one that
    holds files other than a run's (a ValueError: it is not a prnet-train run's folder)."""
    if not out.is_dir() or not any(out.iterdir()):
        return
    if not resume:
        raise FileExistsError(f"{out} is not empty; pass --resume to continue that run, or "
                              f"choose another --out")
    if (out / "last.pt").exists():
        return
    foreign = sorted(p.name for p in out.iterdir()
                     if not any(p.name == f or (p.name.startswith(f + ".") and p.suffix == ".tmp")
                                for f in RUN_FILES))
    if foreign:
        raise ValueError(f"{out} has no last.pt to resume and holds files of no prnet-train run "
                         f"({foreign[0]}); choose another --out")


def remove_stale(out: Path) -> None:
    """Remove what a killed run left half-written in ``out``: its files' temporary copies
    (``NAME.PID.tmp``, :func:`chid.files.atomic_path`). Only the writer that holds the run's lock
    may call it."""
    for name in RUN_FILES:
        for stale in out.glob(f"{name}.*.tmp"):
            stale.unlink(missing_ok=True)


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
    check_run_folder(out, resume)
    # checked before the data loads, so that a refused resume costs nothing
    saved = check_resume(last, cfg, procs) if resume and last.exists() else None
    distributed.barrier(procs)                    # every process has looked before rank 0 writes
    if procs.main:
        out.mkdir(parents=True, exist_ok=True)
        remove_stale(out)
    generator = seed_everything(cfg.seed + 2 * procs.rank)
    model = PRNet(cfg.model)
    if cfg.pretrained:
        backbone = get_backbone(cfg.model.backbone)
        for trunk in model.trunks():
            load_pretrained(trunk, backbone, cfg.pretrained)
    model.to(device)
    model, net, sync_bn = distributed.wrap(model, procs, device, cfg.sync_batchnorm)
    augment_rng = torch.Generator().manual_seed(cfg.seed + 2 * procs.rank + 1)  # flips, here
    train_loader, val_loader, what = load_data(cfg, generator, progress, procs)
    optimizer = make_optimizer(cfg, model)
    scheduler = make_scheduler(cfg, optimizer, len(train_loader))
    scaler = torch.amp.GradScaler(device.type, enabled=device.type == "cuda")
    rows, start, best_acc = [], 1, -1.0
    if saved is not None:
        rows, best_acc, start = restore(saved, procs, model, optimizer, scheduler, scaler,
                                        generator, augment_rng)
        del saved                                 # its tensors are in the model and optimizer now
    batch, several = per_process_batch(cfg, procs), procs.world_size > 1
    effective = {"processes": procs.world_size, "backend": procs.backend,
                 "batch_per_process": batch, "global_batch": cfg.batch_size, "lr": cfg.lr,
                 "batchnorm": ("none" if not any(isinstance(m, nn.modules.batchnorm._BatchNorm)
                                                 for m in model.modules())
                               else "SyncBatchNorm" if sync_bn
                               else "per process" if several else "BatchNorm")}
    if procs.main:
        write_json(out / "config.json", {"command": command, "config": to_dict(cfg),
                                          "effective": effective})
    if progress:
        where = f"{device}" + (f" x {procs.world_size} processes ({procs.backend}, BatchNorm: "
                               f"{effective['batchnorm']})" if several else "")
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
        # every process's random streams, for an exact resume (None in a single process)
        rng_ranks = distributed.gather(procs, [torch.get_rng_state(), augment_rng.get_state()])
        if procs.main:
            val = evaluate(model, val_loader, device)
            row.update(val_loss=val["loss"], val_acc=val["acc"],
                       **({"val_delta_mae": val["delta_mae"]} if "delta_mae" in val else {}),
                       seconds=time.perf_counter() - t0)
            rows.append(row)
            extra = dict(train_config=to_dict(cfg), epoch=epoch,
                         history=rows, val_acc=val["acc"])
            if val["acc"] > best_acc:
                best_acc = val["acc"]
                save_checkpoint(best, model, **extra)
            write_csv(out / "metrics.csv", rows)
            _plot_curves(rows, out / "curves.png")
            # last: the epoch is finished once last.pt holds it (RUN_FILES)
            save_checkpoint(last, model, optimizer=optimizer.state_dict(),
                            scheduler=scheduler.state_dict(), scaler=scaler.state_dict(),
                            rng_cpu=torch.get_rng_state(), rng_loader=generator.get_state(),
                            rng_augment=augment_rng.get_state(), best_acc=best_acc,
                            **({"world_size": procs.world_size, "rng_ranks": rng_ranks}
                               if several else {}), **extra)
        # rank 0's history (and its files written) before anyone goes on
        rows, best_acc = distributed.from_main(procs, [rows, best_acc])
        if progress:
            row = rows[-1]
            print(f"epoch {epoch}: train loss {row['train_loss']:.4f} acc {row['train_acc']:.3f}, "
                  f"val loss {row['val_loss']:.4f} acc {row['val_acc']:.3f}, "
                  f"{row['train_pairs_per_s']:.0f} pairs/s, data wait {row['data_wait_share']:.0%}",
                  file=sys.stderr)
    return {"best_val_acc": best_acc, "history": rows, "model": model}


def main(cfg: TrainConfig, resume: bool = False, progress: bool = True,
         device: torch.device | None = None, command: str | None = None) -> dict:
    """Train, writing into ``cfg.out``: last.pt, best.pt, metrics.csv, curves.png and config.json
    (``cfg``, the ``command`` line that ran it, and the effective batch and learning rate).
    Returns the best validation accuracy, the history and the trained ``model``.

    With ``resume`` it continues the run that ``last.pt`` holds (:func:`check_resume` says which
    settings may change), or starts one in a folder that has none; each file is written
    atomically and last.pt last of each epoch (:data:`RUN_FILES`), so that a run stopped at any
    moment resumes to the result it would have had. It takes no lock: prnet-train
    (:func:`prnet.cli.train_main`) holds the run's :func:`chid.files.run_lock` around it.

    Under torchrun (WORLD_SIZE > 1 in the environment) it first joins the process group torchrun
    describes (NCCL on GPUs, each process on the GPU of its LOCAL_RANK; gloo on CPUs), unless one
    is initialised already, and leaves it at the end; :func:`train` does the rest.
    """
    procs = processes_from_env()
    per_process_batch(cfg, procs)                 # refuse an uneven split before anything starts
    with distributed.process_group(procs):
        if device is None and procs.backend == "nccl":
            device = torch.device("cuda", procs.local_rank)
        return train(cfg, procs, resume, progress and procs.main, device or default_device(),
                     command)
