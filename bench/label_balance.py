"""Label balance of the default configuration, per split, difficulty and number of objects.

Generates N pairs of each split (train and test, ``GenerateConfig.for_split`` defaults) with 2
workers and prints, from ``chid.metadata.pair_metadata``: the share of label 1 (separation)
overall, per difficulty and per number of objects, and the share of pushes flagged
out_of_workspace. ``--aim-share`` and ``--margin`` override ``config.push.aim_share`` and
``config.label.margin`` for tuning. The PushConfig comment's aim is that neither label falls
below 35%; the smaller label share is printed against it (nothing is asserted).

Run:  python bench/label_balance.py [--pairs 1000] [--workers 2]
      [--aim-share F] [--margin F] [--seed 0] [--out DIR]
"""
from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

from chid.config import GenerateConfig
from chid.generate import generate
from chid.metadata import pair_metadata

AIM = 0.35  # neither label below this share


def config_for(split: str, args) -> GenerateConfig:
    config = GenerateConfig.for_split(split, pairs=args.pairs, seed=args.seed)
    if args.aim_share is not None:
        config = dataclasses.replace(config, push=dataclasses.replace(config.push,
                                                                      aim_share=args.aim_share))
    if args.margin is not None:
        config = dataclasses.replace(config, label=dataclasses.replace(config.label,
                                                                       margin=args.margin))
    return config


def shares(df, by: str) -> str:
    g = df.groupby(by, observed=True)["label"]
    return ", ".join(f"{k}: {m:.0%} (n={c})" for k, m, c in zip(g.mean().index, g.mean(), g.count()))


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--pairs", type=int, default=1000, help="pairs per split")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--aim-share", type=float, default=None, help="override config.push.aim_share")
    p.add_argument("--margin", type=float, default=None, help="override config.label.margin")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None, help="keep the files in this folder")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.out or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        for split in ("train", "test"):
            config = config_for(split, args)
            path = folder / f"balance-{split}.h5"
            t = time.perf_counter()
            generate(config, path, workers=args.workers, progress=False)
            df = pair_metadata(path)
            ones = df["label"].mean()
            print(f"{split}: {len(df)} pairs in {time.perf_counter() - t:.0f} s, aim_share "
                  f"{config.push.aim_share}, margin {config.label.margin}, objects "
                  f"{config.scene.objects_min}-{config.scene.objects_max}, {config.scene.difficulty}")
            print(f"  label 1 overall: {ones:.1%}  (smaller label {min(ones, 1 - ones):.1%}, "
                  f"aim >= {AIM:.0%}: {'met' if min(ones, 1 - ones) >= AIM else 'NOT met'})")
            print(f"  label 1 by difficulty: {shares(df, 'difficulty')}")
            print(f"  label 1 by objects: {shares(df, 'scene_num_objects')}")
            print(f"  out_of_workspace: {df['separation_out_of_workspace'].mean():.1%} of pushes")


if __name__ == "__main__":
    main()
