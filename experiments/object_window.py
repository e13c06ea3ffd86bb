"""How much of the map a pair's objects fill, and what PR-Net's object window keeps of them.

For ``--pairs`` pairs spread evenly over a CHID file: the side, in map pixels, of the bounding
box of the pixels above ``prnet.model.OBJECT_HEIGHT_M`` in the before and after maps together
(percentiles), and for each window side in ``--crop``, the share of those object pixels that the
window (``prnet.model.frame``) keeps: mean, minimum, and the share of pairs kept whole.
The study and its numbers: docs/experiments/prnet-configurations.md.

Run:  python experiments/object_window.py --file chid-test.h5 [--pairs 400] [--crop 128 160]
"""
from __future__ import annotations

import argparse
import dataclasses

import numpy as np
import torch

import chid
from prnet.config import PRESETS
from prnet.model import OBJECT_HEIGHT_M, frame


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--file", required=True, help="a CHID file")
    p.add_argument("--pairs", type=int, default=400, help="pairs, spread evenly over the file")
    p.add_argument("--crop", type=int, nargs="+", default=[128, 160], help="window sides (map px)")
    args = p.parse_args()
    pairs = chid.PushPairs(args.file)
    idx = np.linspace(0, len(pairs) - 1, min(args.pairs, len(pairs))).round().astype(int)
    items = [pairs[int(i)] for i in idx]
    before = torch.stack([it["before"] for it in items])          # (N, 1, H, W) m
    after = torch.stack([it["after"] for it in items])
    occupied = (before[:, 0] > OBJECT_HEIGHT_M) | (after[:, 0] > OBJECT_HEIGHT_M)
    extent = []
    for m in occupied.numpy():
        rows, cols = np.nonzero(m.any(1))[0], np.nonzero(m.any(0))[0]
        if len(rows):
            extent.append(max(rows[-1] - rows[0], cols[-1] - cols[0]) + 1)
    q = np.percentile(extent, [50, 90, 95, 100])
    print(f"{len(items)} pairs of {args.file}, maps of {before.shape[-1]} px: the objects' box "
          f"spans {q[0]:.0f} px (median), {q[1]:.0f} (90th percentile), {q[2]:.0f} (95th), "
          f"{q[3]:.0f} (largest)")
    total = occupied.sum((1, 2)).float() + 1e-9
    model = PRESETS["cpu"]["model"]
    for side in args.crop:
        cfg = dataclasses.replace(model, crop=side, input_size=min(model.input_size, side))
        b, a = frame(before, after, cfg)
        kept = ((b[:, 0] > OBJECT_HEIGHT_M) | (a[:, 0] > OBJECT_HEIGHT_M)).sum((1, 2)) / total
        mm = 1e3 * chid.Workspace().resolution * side / model.input_size
        print(f"window {side} px ({mm:.1f} mm pixels at {model.input_size} px): keeps "
              f"{kept.mean():.2%} of the object pixels on average, at least {kept.min():.2%}; "
              f"{(kept > 1 - 1e-6).float().mean():.0%} of the pairs whole")


if __name__ == "__main__":
    main()
