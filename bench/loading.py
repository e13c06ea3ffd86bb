"""Data-loading throughput: pairs/s that a PyTorch DataLoader over ``chid.PushPairs`` delivers.

For each W in ``--workers`` (default 0 and 2) it builds
``DataLoader(PushPairs(path), batch_size=64, num_workers=W, shuffle=True)``, takes one warm-up
batch (worker start, file open), then times 2 full epochs (each epoch starts its workers anew,
as in training) and prints pairs/s and MB/s of depth maps delivered. The target is 2000 pairs/s
with W=2. One run on a noisy machine; nothing is asserted.

Run:  python bench/loading.py [--pairs 1000] [--file PATH] [--workers 0 2]
      [--epochs 2] [--batch-size 64]
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader

import chid
from chid.config import GenerateConfig
from chid.generate import generate

TARGET = 2000  # pairs/s with 2 workers


def rate(path: Path, workers: int, epochs: int, batch_size: int) -> tuple[float, float]:
    """(pairs/s, MB/s of the before+after depth tensors) over ``epochs`` after one warm-up batch."""
    loader = DataLoader(chid.PushPairs(path), batch_size=batch_size, num_workers=workers,
                        shuffle=True)
    next(iter(loader))  # warm-up
    pairs = nbytes = 0
    t = time.perf_counter()
    for _ in range(epochs):
        for batch in loader:
            pairs += batch["label"].shape[0]
            nbytes += batch["before"].nbytes + batch["after"].nbytes
    seconds = time.perf_counter() - t
    return pairs / seconds, nbytes / seconds / 1e6


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--pairs", type=int, default=1000, help="train pairs to generate")
    p.add_argument("--file", type=Path, default=None, help="read this CHID file instead")
    p.add_argument("--workers", type=int, nargs="+", default=[0, 2], help="num_workers values")
    p.add_argument("--epochs", type=int, default=2)
    p.add_argument("--batch-size", type=int, default=64)
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = args.file
        if path is None:
            path = Path(tmp) / "loading.h5"
            t = time.perf_counter()
            generate(GenerateConfig.for_split("train", pairs=args.pairs), path, workers=2,
                     progress=False)
            print(f"generated {args.pairs} train pairs in {time.perf_counter() - t:.1f} s")
        n = len(chid.PushPairs(path))
        print(f"{path.name}: {n} pairs, batch {args.batch_size}, {args.epochs} epochs timed, "
              f"torch {torch.__version__}, {torch.get_num_threads()} intra-op threads")
        for w in args.workers:
            pairs_s, mb_s = rate(path, w, args.epochs, args.batch_size)
            extra = f"  (target {TARGET}: {pairs_s / TARGET:.0%} of it)" if w == 2 else ""
            print(f"num_workers={w}: {pairs_s:7.0f} pairs/s, {mb_s:6.1f} MB/s of depth maps{extra}")


if __name__ == "__main__":
    main()
