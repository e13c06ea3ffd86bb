"""Data-loading throughput: pairs/s that a PyTorch DataLoader over ``chid.PushPairs`` delivers,
reading one pair at a time (shuffled) against reading runs of consecutive pairs (block-shuffled).

For each W in ``--workers`` (default 0 and 2) it builds these loaders of ``batch_size=64`` and
``num_workers=W`` and times them in one run, one after the other:

- per pair: ``DataLoader(PushPairs(path), shuffle=True)`` as it read before batched reads
  (:class:`PerPairReads`): every pair costs one h5py call per field and is stacked by
  ``default_collate``;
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
maps into float32 buffers it reuses (see :func:`rate`; ``--no-stage`` leaves them untouched, as
the bench did before block reads), with ``--threads`` intra-op threads
(default 1, so that it does not spin against its own workers). With ``--repeats R`` every
loader is timed R times, round robin, and the best pairs/s and least CPU per pair are kept.

It prints pairs/s, MB/s of depth maps delivered, the CPU time per pair of the process and its
workers (the figure to compare on a machine whose cores are shared), the ratios blocks / per
pair, and what the blocks cost in randomness: the mean number of distinct scenes in a batch of
each loader's order. The target is 4000 pairs/s with W=2. One run on a noisy machine; nothing
is asserted.

Run:  python bench/loading.py [--pairs 1000] [--file PATH] [--workers 0 2] [--epochs 2]
      [--batch-size 64] [--block-size 8] [--limit N] [--repeats 1] [--no-stage] [--threads 1]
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
    """PushPairs as it read before batched reads: DataLoader's batched reads switched off, and
    each item's depth maps read with one h5py call each (the old ``__getitem__``, depth only)."""

    __getitems__ = None

    def __getitem__(self, i: int) -> dict:
        j, scale = int(self.indices[i]), np.float32(self.scale_m)

        def depth(name):
            return torch.from_numpy(self._dataset(name)[j].astype(np.float32) * scale)[None]

        return {"before": depth("before/depth"), "after": depth("after/depth"),
                "label": self._labels[i], "index": j}


def cpu_seconds() -> float:
    """CPU time (user + system) of this process and of its finished children (loader workers)."""
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def rate(loader: DataLoader, epochs: int, scale_m: float | None = None,
         stage: bool = True) -> tuple[float, float, float]:
    """(pairs/s, MB/s of depth maps delivered as float32, CPU ms per pair of the process and its
    workers) over ``epochs`` after one warm-up batch.

    With ``stage``, each batch's before and after maps are copied into float32 buffers of this
    process that are reused from batch to batch, as ``pin_memory`` stages a batch for the GPU,
    so that every loader pays for reading what it delivered; with ``scale_m`` the batch holds
    depth units and the copy converts them to meters (``PushPairs.meters``: float32, times the
    scale). Without ``stage`` the batches are not touched (the bench before block reads).
    """
    next(iter(loader))  # warm-up
    pairs = nbytes = 0
    buffers, scale = {}, torch.tensor(scale_m or 1.0, dtype=torch.float32)
    t, cpu = time.perf_counter(), cpu_seconds()
    for _ in range(epochs):
        for batch in loader:
            for key in ("before", "after"):
                maps = batch[key]
                nbytes += maps.numel() * 4
                if not stage:
                    continue
                buf = buffers.get(key)
                if buf is None or buf.shape != maps.shape:
                    buf = buffers[key] = torch.empty(maps.shape, dtype=torch.float32)
                buf.copy_(maps)
                if scale_m is not None:
                    buf.mul_(scale)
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
    p.add_argument("--repeats", type=int, default=1,
                   help="time every loader this many times, round robin; report the best")
    p.add_argument("--stage", action=argparse.BooleanOptionalAction, default=True,
                   help="copy every batch into reused float32 buffers (default); --no-stage "
                        "leaves the batches untouched, as the bench did before block reads")
    p.add_argument("--threads", type=int, default=1,
                   help="intra-op threads of this process (default 1: the workers have the cores)")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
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
            loaders = {"per pair": (DataLoader(pairs(PerPairReads)[0], batch_size=args.batch_size,
                                               num_workers=w, shuffle=True), None)}
            for b, how in [(b, how) for b in args.block_size for how in LOADERS]:
                ds, base = pairs(chid.PushPairs, depth_units=how == "batches, units")
                blocks = BlockShuffleSampler(ds, b)
                if how == "items":
                    loader = DataLoader(ds, batch_size=args.batch_size, num_workers=w, sampler=blocks)
                else:   # the dataset reads whole batches: ds[list of positions]
                    loader = DataLoader(ds, batch_size=None, num_workers=w,
                                        sampler=BatchSampler(blocks, args.batch_size, drop_last=False))
                loaders[f"blocks of {b}, {how}"] = (loader, base.scale_m if base.depth_units else None)
            best = {}   # name -> (best pairs/s, its MB/s, least CPU ms per pair) over the repeats
            for _ in range(args.repeats):      # round robin, so that drifting load hits all alike
                for name, (loader, scale) in loaders.items():
                    r, mb, cpu = rate(loader, args.epochs, scale, args.stage)
                    old = best.get(name, (0.0, 0.0, float("inf")))
                    best[name] = (max(old[0], r), mb if r > old[0] else old[1], min(old[2], cpu))
            old_rate, _, old_cpu = best["per pair"]
            for name, (r, mb, cpu) in best.items():
                line = (f"num_workers={w}, {name + ':':<28} {r:7.0f} pairs/s, {mb:6.1f} MB/s of "
                        f"depth maps, {cpu:.2f} CPU ms per pair")
                if name != "per pair":
                    line += f"; {r / old_rate:.2f}x the pairs/s, {old_cpu / cpu:.2f}x less CPU per pair"
                    if w == 2:
                        line += f", target {TARGET}: {r / TARGET:.0%} of it"
                print(line)

if __name__ == "__main__":
    main()
