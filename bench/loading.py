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
  float32 meters inside the timing (on a GPU that conversion would run on the device);
- threads (for W >= 1): ``chid.PairBatches(pairs, 64, threads=W)``, a plain shuffle read by W
  threads of this process, no worker processes; "threads, units" the same with
  ``depth_units=True``.

Each loader takes one warm-up batch (worker start, file open), then ``--epochs`` full epochs are
timed (each epoch starts its workers anew, as in training); this process copies every batch's
maps into float32 buffers it reuses (see :func:`rate`; ``--no-stage`` leaves them untouched, as
the bench did before block reads), with ``--threads`` intra-op threads
(default 1, so that it does not spin against its own workers). With ``--repeats R`` every
loader is timed R times, round robin, and the best pairs/s and least CPU per pair are kept.

It prints pairs/s, MB/s of depth maps delivered, the CPU time per pair of the process and its
workers (the figure to compare on a machine whose cores are shared) and of this process alone,
the ratios blocks / per pair, and what the blocks cost in randomness: the mean number of
distinct scenes in a batch of each loader's order. The target is 4000 pairs/s with W=2. One run
on a noisy machine; nothing is asserted.

``--lz4`` also times the uint16 batch loader on a copy of the pairs read (``--limit``) whose
image fields are re-encoded with HDF5's LZ4 filter (``hdf5plugin.LZ4``, lossless: the same
bytes read back, checked) instead of the schema's Blosc-Zstd, in the same round robin, and
prints both files' bytes per pair. ``--parts`` first splits a pair's cost in this process, CPU ms per pair
over the same batches of blocks: reading its two depth maps into reused buffers (HDF5 and
decompression), the same into fresh shared memory (as a worker does), and filling fresh shared
memory of that size without reading (the page cost alone); for the LZ4 copy too with ``--lz4``.

Run:  python bench/loading.py [--pairs 1000] [--file PATH] [--workers 0 2] [--epochs 2]
      [--batch-size 64] [--block-size 8] [--limit N] [--repeats 1] [--no-stage] [--threads 1]
      [--lz4] [--parts]
"""
from __future__ import annotations

import argparse
import resource
import tempfile
import time
from pathlib import Path

import h5py
import hdf5plugin
import numpy as np
import torch
from torch.utils.data import BatchSampler, DataLoader, RandomSampler, Subset

import chid
from chid import schema
from chid.config import GenerateConfig
from chid.generate import generate
from chid.sampler import BlockShuffleSampler

TARGET = 4000  # pairs/s with 2 workers
LOADERS = ("items", "batches", "batches, units")
THREADED = ("threads", "threads, units")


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
         stage: bool = True) -> tuple[float, float, float, float]:
    """(pairs/s, MB/s of depth maps delivered as float32, CPU ms per pair of the process and its
    workers, CPU ms per pair of the process alone) over ``epochs`` after one warm-up batch.

    With ``stage``, each batch's before and after maps are copied into float32 buffers of this
    process that are reused from batch to batch, as ``pin_memory`` stages a batch for the GPU,
    so that every loader pays for reading what it delivered; with ``scale_m`` the batch holds
    depth units and the copy converts them to meters (``PushPairs.meters``: float32, times the
    scale). Without ``stage`` the batches are not touched (the bench before block reads).
    """
    next(iter(loader))  # warm-up
    pairs = nbytes = 0
    buffers, scale = {}, torch.tensor(scale_m or 1.0, dtype=torch.float32)
    t, cpu, own = time.perf_counter(), cpu_seconds(), own_cpu_seconds()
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
    own = own_cpu_seconds() - own
    return pairs / seconds, nbytes / seconds / 1e6, cpu / pairs * 1e3, own / pairs * 1e3


def own_cpu_seconds() -> float:
    """CPU time (user + system) of this process alone."""
    me = resource.getrusage(resource.RUSAGE_SELF)
    return me.ru_utime + me.ru_stime


def lz4_copy(src: Path, dst: Path, n: int) -> None:
    """The first ``n`` pairs of ``src`` into a new ``dst``, image fields (one pair per chunk)
    re-encoded with HDF5's LZ4 filter, the rest as stored; the root attributes but ``checksums``
    (of the stored chunks, which change). Lossless: every field reads back the same bytes
    (checked)."""
    with h5py.File(src, "r") as f, h5py.File(dst, "w") as g:
        g.attrs.update({k: v for k, v in f.attrs.items() if k != "checksums"})
        g.attrs["num_pairs"] = n

        def copy(name, ds):
            if not isinstance(ds, h5py.Dataset):
                return
            image = ds.chunks[0] == 1
            chunks = ds.chunks if image else (min(n, ds.chunks[0]), *ds.chunks[1:])
            out = g.create_dataset(name, shape=(n, *ds.shape[1:]), dtype=ds.dtype, chunks=chunks,
                                   **(dict(hdf5plugin.LZ4()) if image else schema.COMPRESSION))
            out.attrs.update(dict(ds.attrs))
            for a in range(0, n, 1024):        # a slice at a time: the color maps are GBs
                out[a:a + 1024] = ds[a:min(a + 1024, n)]
            for a in range(0, n, 1024):
                assert out[a:a + 1024].tobytes() == ds[a:min(a + 1024, n)].tobytes(), name

        f.visititems(copy)


def stored_kb_per_pair(path: Path) -> tuple[float, float]:
    """KB per pair stored (compressed) of the two depth maps, and of every field."""
    with h5py.File(path, "r") as f:
        sizes = {}
        f.visititems(lambda name, ds: sizes.__setitem__(name, ds.id.get_storage_size())
                     if isinstance(ds, h5py.Dataset) else None)
        n = len(f["label"])
    return (sizes["before/depth"] + sizes["after/depth"]) / n / 1e3, sum(sizes.values()) / n / 1e3


def cost_parts(pairs: chid.PushPairs, batches: list[list[int]]) -> tuple[float, float, float]:
    """CPU ms per pair, in this process, over ``batches`` of positions: reading the two depth
    maps into reused buffers; reading them into fresh shared memory (``pairs[positions]`` as in a
    worker); filling fresh shared memory of that size without reading."""
    n = sum(len(b) for b in batches)
    pairs[batches[0]]   # open the file
    out = np.empty((max(len(b) for b in batches), *pairs._dataset("before/depth").shape[1:]),
                   np.uint16)
    t = own_cpu_seconds()
    for b in batches:
        _, rows, runs = pairs._locate(b)
        for name in ("before/depth", "after/depth"):
            pairs._read_rows(name, rows, runs, out=out[:len(rows)])
    reused = own_cpu_seconds() - t
    t = own_cpu_seconds()
    for b in batches:
        _, rows, runs = pairs._locate(b)
        pairs._columns(rows, runs, shared=True)
    shared = own_cpu_seconds() - t
    t = own_cpu_seconds()
    for b in batches:
        for _ in range(2):
            x = torch.empty(0, dtype=torch.uint16)
            x.new(x._typed_storage()._new_shared(len(b) * out[0].size)).numpy().fill(1)
    pages = own_cpu_seconds() - t
    return reused / n * 1e3, shared / n * 1e3, pages / n * 1e3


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
    p.add_argument("--lz4", action="store_true",
                   help="also time the uint16 batches on an LZ4 copy of the pairs read")
    p.add_argument("--parts", action="store_true",
                   help="first split a pair's cost in this process (read, shared memory)")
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
        files = {"": path}
        if args.lz4:
            files[", LZ4 copy"] = Path(tmp) / "lz4.h5"
            t = time.perf_counter()
            lz4_copy(path, files[", LZ4 copy"], n)
            print(f"LZ4 copy of {n} pairs made and checked in {time.perf_counter() - t:.1f} s")
            for tag, f in files.items():
                depth, total = stored_kb_per_pair(f)
                print(f"{'LZ4 copy' if tag else 'the file (Blosc-Zstd)'}: {depth:.1f} KB of depth "
                      f"maps per pair stored, {total:.1f} KB in all")
        if args.parts:
            order = BlockShuffleSampler(range(n), args.block_size[0]).epoch_order(0)
            batches = [order[k:k + args.batch_size] for k in range(0, n, args.batch_size)]
            for tag, f in files.items():
                reused, shared, pages = cost_parts(chid.PushPairs(f, depth_units=True), batches)
                print(f"a pair's two uint16 depth maps{tag}, CPU ms per pair in this process: "
                      f"read into reused buffers {reused:.3f}, read into fresh shared memory "
                      f"{shared:.3f}, fresh shared memory filled without reading {pages:.3f}")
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
            for how in THREADED if w >= 1 else ():
                ds, base = pairs(chid.PushPairs, depth_units=how == "threads, units")
                loaders[how] = (chid.PairBatches(ds, args.batch_size, threads=w),
                                base.scale_m if base.depth_units else None)
            for b in args.block_size if args.lz4 else ():
                ds = chid.PushPairs(files[", LZ4 copy"], depth_units=True)   # its first n pairs
                loader = DataLoader(ds, batch_size=None, num_workers=w, sampler=BatchSampler(
                    BlockShuffleSampler(ds, b), args.batch_size, drop_last=False))
                loaders[f"blocks of {b}, batches, units, LZ4"] = (loader, ds.scale_m)
            best = {}   # name -> (best pairs/s, its MB/s, least CPU ms per pair: all, this
            # process) over the repeats
            for _ in range(args.repeats):      # round robin, so that drifting load hits all alike
                for name, (loader, scale) in loaders.items():
                    r, mb, cpu, own = rate(loader, args.epochs, scale, args.stage)
                    old = best.get(name, (0.0, 0.0, float("inf"), float("inf")))
                    best[name] = (max(old[0], r), mb if r > old[0] else old[1], min(old[2], cpu),
                                  min(old[3], own))
            old_rate, _, old_cpu, _ = best["per pair"]
            for name, (r, mb, cpu, own) in best.items():
                line = (f"{'threads' if name in THREADED else 'num_workers'}={w}, {name + ':':<33} {r:7.0f} pairs/s, {mb:6.1f} MB/s of "
                        f"depth maps, {cpu:.2f} CPU ms per pair ({own:.2f} in this process)")
                if name != "per pair":
                    line += f"; {r / old_rate:.2f}x the pairs/s, {old_cpu / cpu:.2f}x less CPU per pair"
                    if w == 2:
                        line += f", target {TARGET}: {r / TARGET:.0%} of it"
                print(line)

if __name__ == "__main__":
    main()
