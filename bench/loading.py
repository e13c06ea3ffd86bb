"""Data-loading throughput: pairs/s that a PyTorch DataLoader over ``chid.PushPairs`` delivers,
reading one pair at a time (shuffled) against reading runs of consecutive pairs (block-shuffled).

For each W in ``--workers`` (default 0 and 2) it builds these loaders of ``batch_size=64`` and
``num_workers=W`` and times them in one run, one after the other:

- per pair: ``DataLoader(PushPairs(path), shuffle=True)`` with batched reads switched off, so
  every pair costs one h5py call per field (the loader as it was before batched reads);
- blocks, items: ``DataLoader(PushPairs(path), sampler=BlockShuffleSampler(pairs, B))`` for
  each B in ``--block-size`` (default 8): each batch is about 64 / B runs of B consecutive
  pairs, read by ``PushPairs.__getitems__`` with one h5py call per run and field, then stacked
  by ``default_collate``;
- blocks, batches: ``DataLoader(pairs, batch_size=None, sampler=BatchSampler(blocks, 64))``:
  ``pairs[positions]`` reads the batch straight into the shared memory it is sent from, with
  no per-item tensors and no stacking;
- blocks, batches, units: the same with ``PushPairs(path, depth_units=True)``: the workers send
  the stored uint16 depth, half the bytes of float32, and this process turns each batch into
  float32 meters inside the timing (on a GPU that conversion would run on the device).

Each loader takes one warm-up batch (worker start, file open), then ``--epochs`` full epochs are
timed (each epoch starts its workers anew, as in training); this process copies every batch's
maps into float32 buffers it reuses (see :func:`rate`). It prints pairs/s, MB/s of depth maps
delivered, the CPU time per pair of the process and its workers (the figure to compare on a
machine whose cores are shared), the ratios blocks / per pair, and what the blocks cost in
randomness: the mean number of distinct scenes in a batch of each loader's order. The target is
4000 pairs/s with W=2. One run on a noisy machine; nothing is asserted.

Run:  python bench/loading.py [--pairs 1000] [--file PATH] [--workers 0 2] [--epochs 2]
      [--batch-size 64] [--block-size 8] [--limit N]
"""
from __future__ import annotations

import argparse
import resource
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import BatchSampler, DataLoader, RandomSampler, Subset

import chid
from chid.config import GenerateConfig
from chid.generate import generate
from chid.sampler import BlockShuffleSampler

TARGET = 4000  # pairs/s with 2 workers
LOADERS = ("items", "batches", "batches, units")


class PerPairReads(chid.PushPairs):
    """PushPairs with DataLoader's batched reads switched off: one h5py call per pair and field."""

    __getitems__ = None


def cpu_seconds() -> float:
    """CPU time (user + system) of this process and of its finished children (loader workers)."""
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def rate(loader: DataLoader, epochs: int, scale_m: float | None = None) -> tuple[float, float, float]:
    """(pairs/s, MB/s of float32 depth maps delivered, CPU ms per pair of the process and its
    workers) over ``epochs`` after one warm-up batch.

    Each batch's before and after maps are copied into float32 buffers of this process that are
    reused from batch to batch, as ``pin_memory`` stages a batch for the GPU, so that every
    loader pays for reading what it delivered; with ``scale_m`` the batch holds depth units and
    the copy converts them to meters (``PushPairs.meters``: float32, times the scale).
    """
    next(iter(loader))  # warm-up
    pairs = nbytes = 0
    stage, scale = {}, torch.tensor(scale_m or 1.0, dtype=torch.float32)
    t, cpu = time.perf_counter(), cpu_seconds()
    for _ in range(epochs):
        for batch in loader:
            for key in ("before", "after"):
                maps = batch[key]
                buf = stage.get(key)
                if buf is None or buf.shape != maps.shape:
                    buf = stage[key] = torch.empty(maps.shape, dtype=torch.float32)
                buf.copy_(maps)
                if scale_m is not None:
                    buf.mul_(scale)
                nbytes += buf.nbytes
            pairs += batch["label"].shape[0]
    seconds, cpu = time.perf_counter() - t, cpu_seconds() - cpu   # the workers have exited
    return pairs / seconds, nbytes / seconds / 1e6, cpu / pairs * 1e3


def scenes_per_batch(order: list[int], scene: np.ndarray, batch_size: int) -> float:
    """Mean number of distinct scenes in the batches of one epoch's ``order``."""
    counts = [len(np.unique(scene[order[k:k + batch_size]])) for k in range(0, len(order), batch_size)]
    return float(np.mean(counts))


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--pairs", type=int, default=1000, help="train pairs to generate")
    p.add_argument("--file", type=Path, default=None, help="read this CHID file instead")
    p.add_argument("--workers", type=int, nargs="+", default=[0, 2], help="num_workers values")
    p.add_argument("--epochs", type=int, default=2)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--block-size", type=int, nargs="+", default=[8],
                   help="consecutive pairs per block (one or more values)")
    p.add_argument("--limit", type=int, default=None,
                   help="read only the first N pairs of the file (a shorter epoch)")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = args.file
        if path is None:
            path = Path(tmp) / "loading.h5"
            t = time.perf_counter()
            generate(GenerateConfig.for_split("train", pairs=args.pairs), path, workers=2,
                     progress=False)
            print(f"generated {args.pairs} train pairs in {time.perf_counter() - t:.1f} s")

        def pairs(cls, **kw):
            """(the pairs to read, the PushPairs under them)."""
            ds = cls(path, **kw)
            return (Subset(ds, range(min(args.limit, len(ds)))) if args.limit else ds), ds

        n = len(pairs(chid.PushPairs)[0])
        scene = chid.pair_metadata(path)["scene_id"].to_numpy()[:n]
        print(f"{path.name}: {n} pairs, batch {args.batch_size}, {args.epochs} epochs timed, "
              f"torch {torch.__version__}, {torch.get_num_threads()} intra-op threads")
        shuffled = list(RandomSampler(range(n), generator=torch.Generator().manual_seed(0)))
        print(f"per pair: {scenes_per_batch(shuffled, scene, args.batch_size):.1f} distinct "
              f"scenes per batch of {args.batch_size}")
        for b in args.block_size:
            order = BlockShuffleSampler(range(n), b).epoch_order(0)
            print(f"blocks of {b}: {scenes_per_batch(order, scene, args.batch_size):.1f} distinct "
                  f"scenes per batch of {args.batch_size}")
        for w in args.workers:
            old = DataLoader(pairs(PerPairReads)[0], batch_size=args.batch_size, num_workers=w,
                             shuffle=True)
            old_rate, old_mb, old_cpu = rate(old, args.epochs)
            print(f"num_workers={w}, {'per pair:':<28} {old_rate:7.0f} pairs/s, {old_mb:6.1f} MB/s of "
                  f"depth maps, {old_cpu:.2f} CPU ms per pair")
            for b, how in [(b, how) for b in args.block_size for how in LOADERS]:
                ds, base = pairs(chid.PushPairs, depth_units=how == "batches, units")
                blocks = BlockShuffleSampler(ds, b)
                if how == "items":
                    new = DataLoader(ds, batch_size=args.batch_size, num_workers=w, sampler=blocks)
                else:   # the dataset reads whole batches: ds[list of positions]
                    new = DataLoader(ds, batch_size=None, num_workers=w,
                                     sampler=BatchSampler(blocks, args.batch_size, drop_last=False))
                scale = base.scale_m if base.depth_units else None
                new_rate, new_mb, new_cpu = rate(new, args.epochs, scale)
                extra = f", target {TARGET}: {new_rate / TARGET:.0%} of it" if w == 2 else ""
                name = f"blocks of {b}, {how}:"
                print(f"num_workers={w}, {name:<28} {new_rate:7.0f} pairs/s, {new_mb:6.1f} MB/s "
                      f"of depth maps, {new_cpu:.2f} CPU ms per pair; {new_rate / old_rate:.2f}x "
                      f"the pairs/s, {old_cpu / new_cpu:.2f}x less CPU per pair{extra}")

if __name__ == "__main__":
    main()
