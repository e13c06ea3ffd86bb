"""How much of the map a pair's objects span: what a crop window (PRNetConfig.crop) keeps.

For N pairs of a CHID file, the side (px) of the square bounding box of the pixels higher than
the crop threshold in either map, as percentiles, and the share of pairs whose objects fit in
windows of several sides; those pairs are cropped without cutting an object.

Run:  python bench/object_extent.py --file chid-test.h5 [--pairs 2000] [--seed 0]
"""
from __future__ import annotations

import argparse

import numpy as np

from chid import schema
from prnet.model import PRNetConfig


def extent(occupied: np.ndarray) -> int:
    """Side (px) of the square bounding box of an (H, W) boolean map; 0 when it is empty."""
    rows, cols = np.nonzero(occupied.any(axis=1))[0], np.nonzero(occupied.any(axis=0))[0]
    if not len(rows):
        return 0
    return int(max(rows[-1] - rows[0], cols[-1] - cols[0]) + 1)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--file", required=True, help="a CHID file")
    p.add_argument("--pairs", type=int, default=2000, help="pairs drawn at random (default 2000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--windows", default="128,160,192", help="window sides to report (px)")
    args = p.parse_args()
    height = PRNetConfig().crop_height_m
    with schema.open_pairs(args.file) as f:
        n, size = len(f["label"]), f["before/depth"].shape[-1]
        rows = np.sort(np.random.default_rng(args.seed).choice(n, min(args.pairs, n), replace=False))
        scale = f["before/depth"].attrs["scale_m"]
        sides = np.array([extent((f["before/depth"][j] * scale > height) |
                                 (f["after/depth"][j] * scale > height)) for j in rows])
    q = np.percentile(sides, [50, 90, 95, 99, 100])
    print(f"{args.file}: {len(rows)} pairs, {size} px maps; objects above {height} m span "
          f"(px) median {q[0]:.0f}, 90% {q[1]:.0f}, 95% {q[2]:.0f}, 99% {q[3]:.0f}, max {q[4]:.0f}")
    for w in (int(x) for x in args.windows.split(",")):
        print(f"window {w} px: the objects of {np.mean(sides <= w):.1%} of the pairs fit")


if __name__ == "__main__":
    main()
