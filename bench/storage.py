"""Storage cost of a CHID file: bytes per pair on disk, per field group, against the raw size.

Generates N train pairs (or takes ``--file``), then prints the file size per pair and, for each
field group (before/after depth, color, seg, and all other fields together), the compressed
bytes per pair from h5py's ``dataset.id.get_storage_size()`` next to the raw (uncompressed)
bytes per pair and the compression ratio. Finally checks that depth storage is lossless: the
stored uint16 -> meters (as ``PushPairs`` converts it) -> ``schema.depth_to_units`` gives the
identical uint16 for every pixel of every pair.

Run:  python bench/storage.py [--pairs 300] [--workers 2] [--file PATH] [--out PATH]
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from chid import schema
from chid.config import GenerateConfig
from chid.generate import generate

GROUPS = ["before/depth", "after/depth", "before/color", "after/color", "before/seg", "after/seg"]


def report(path: Path) -> None:
    with schema.open_pairs(path) as f:
        n = int(f.attrs["num_pairs"])
        disk = os.path.getsize(path)
        print(f"{path.name}: {n} pairs, {disk / n / 1e3:.1f} KB per pair on disk "
              f"({disk / 1e6:.1f} MB in all)")
        sizes = {}
        for fld in schema.FIELDS:
            ds = f[fld.name]
            group = fld.name if fld.name in GROUPS else "the rest"
            stored, raw = sizes.get(group, (0, 0))
            sizes[group] = (stored + ds.id.get_storage_size(), raw + ds.size * ds.dtype.itemsize)
        print(f"{'field group':<14}{'stored KB/pair':>16}{'raw KB/pair':>13}{'ratio':>8}")
        for group in [*GROUPS, "the rest"]:
            stored, raw = sizes[group]
            print(f"{group:<14}{stored / n / 1e3:>16.2f}{raw / n / 1e3:>13.2f}{raw / max(stored, 1):>7.1f}x")
        stored = sum(s for s, _ in sizes.values())
        raw = sum(r for _, r in sizes.values())
        print(f"{'all fields':<14}{stored / n / 1e3:>16.2f}{raw / n / 1e3:>13.2f}{raw / stored:>7.1f}x"
              f"   (file overhead {(disk - stored) / n / 1e3:.2f} KB/pair)")

        for name in ("before/depth", "after/depth"):
            ds = f[name]
            units = ds[...]
            meters = units.astype(np.float32) * np.float32(ds.attrs["scale_m"])
            back = schema.depth_to_units(meters)
            same = np.array_equal(back, units)
            print(f"{name}: uint16 -> m -> uint16 {'identical' if same else 'DIFFERS'} "
                  f"({int((back != units).sum())} of {units.size} pixels differ, "
                  f"max height {units.max() * ds.attrs['scale_m'] * 100:.1f} cm)")


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--pairs", type=int, default=300, help="train pairs to generate")
    p.add_argument("--workers", type=int, default=2, help="generator processes")
    p.add_argument("--file", type=Path, default=None, help="measure this CHID file instead")
    p.add_argument("--out", type=Path, default=None, help="keep the generated file here")
    args = p.parse_args()
    if args.file:
        report(args.file)
        return
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp) / "storage.h5"
        t = time.perf_counter()
        generate(GenerateConfig.for_split("train", pairs=args.pairs), out, workers=args.workers,
                 progress=False)
        print(f"generated {args.pairs} train pairs in {time.perf_counter() - t:.1f} s")
        report(out)


if __name__ == "__main__":
    main()
