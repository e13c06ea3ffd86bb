"""How well the labels can be read off the maps without learning: two fixed rules, one run.

For N pairs of a CHID file, the separation score S of each map is recomputed in pixels and the
label predicted as S_after - S_before > margin (and 0 when an object vanished, i.e. left the
table), with the file's own clearance cap and margin:

1. from the segmentation maps: instances known, each object's clearance is its distance in
   pixels to the nearest pixel of another object;
2. from the depth maps alone: "objects" are the connected components of heights above 3 mm, so
   touching objects merge into one.

Rule 1 is what a reward model could reach if it told touching objects apart; rule 2 is the
naive depth-only reading. Prints the accuracy of each against the stored labels.

Run:  python bench/label_ceiling.py --file chid-test.h5 [--pairs 2000] [--seed 0]
"""
from __future__ import annotations

import argparse
import json

import numpy as np
from scipy import ndimage

from chid import schema
from chid.config import from_dict
from chid.separation import separation_score
from chid.workspace import Workspace

OBJECT_HEIGHT_M = 0.003   # depth rule: a pixel higher than this above the table is an object


def pixel_score(instances: np.ndarray, cap_px: float) -> tuple[float, int]:
    """(S, number of objects) of an instance map (0 = table, k > 0 = object k), clearances in px."""
    ids = [k for k in np.unique(instances) if k]
    clearances = []
    for k in ids:
        others = (instances > 0) & (instances != k)
        if not others.any():
            clearances.append(cap_px)
            continue
        distance = ndimage.distance_transform_edt(~others)
        clearances.append(distance[instances == k].min() - 1.0)   # adjacent pixels = 0
    return separation_score(clearances, cap_px), len(ids)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--file", required=True, help="a CHID file")
    p.add_argument("--pairs", type=int, default=2000, help="pairs drawn at random (default 2000)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    with schema.open_pairs(args.file) as f:
        config = json.loads(f.attrs["config"])
        workspace = from_dict(Workspace, json.loads(f.attrs["workspace"]))
        n = len(f["label"])
        rows = np.sort(np.random.default_rng(args.seed).choice(n, min(args.pairs, n), replace=False))
        cap_px = config["label"]["clearance_cap"] / workspace.resolution
        margin = config["label"]["margin"]
        label = f["label"][...][rows]
        scale = {w: f[f"{w}/depth"].attrs["scale_m"] for w in ("before", "after")}
        right = {"segmentation": 0, "depth components": 0}
        for i, j in enumerate(rows):   # one pair at a time: fancy indexing of chunked maps is slow
            maps = {w: {"segmentation": f[f"{w}/seg"][j],
                        "depth components": ndimage.label(
                            f[f"{w}/depth"][j] * scale[w] > OBJECT_HEIGHT_M)[0]}
                    for w in ("before", "after")}
            for rule in right:
                (s_b, n_b), (s_a, n_a) = (pixel_score(maps[w][rule], cap_px) for w in ("before", "after"))
                vanished = rule == "segmentation" and n_a < n_b
                right[rule] += int((s_a - s_b > margin and not vanished) == bool(label[i]))
    print(f"{args.file}: {len(rows)} pairs, clearance cap {cap_px:.1f} px, margin {margin}")
    for rule, k in right.items():
        print(f"label from the {rule}: {k / len(rows):.1%} right")


if __name__ == "__main__":
    main()
