"""How well the labels can be read off the maps without learning, by input resolution and n.

For N pairs of a CHID file, the separation score S of each map is recomputed in pixels and the
label predicted as S_after - S_before > margin (and 0 when an object vanished, i.e. left the
table), with the file's own clearance cap and margin, at each map side of ``--sides``
(:mod:`prnet.ceiling` says how):

1. from the segmentation maps resampled to that side: instances known, each object's clearance
   is its distance in pixels to the nearest pixel of another object (the ideal reader);
2. from the depth maps alone: "objects" are the connected components of heights above 3 mm, so
   touching objects merge into one.

Rule 1 is what a reward model could reach at that input if it told touching objects apart;
rule 2 is the naive depth-only reading. The default sides are the stored map's (224 px, the
paper preset's input), each preset's (its window resized to its input size, as a side of the
whole map: prnet.ceiling.preset_sides) and a few more for the curve. Prints a table of the
accuracy of each rule per side and, for rule 1, per number of objects and per |dS| band.
``--noise PATH`` (a ``bench/label_noise.py --json`` summary) adds the physics noise floor's
ceiling; ``--png`` draws the curve (``--metrics``: with a prnet-eval metrics.json's model on
it) and ``--json`` writes the summary that ``prnet-export --ceiling`` puts into the model card.
One run; nothing is asserted.

Run:  python bench/label_ceiling.py --file chid-test.h5 [--pairs 2000] [--seed 0] [--sides 224 179 128]
                                    [--noise label_noise.json] [--png ceiling.png] [--json ceiling.json]
                                    [--metrics runs/cpu/eval-test/metrics.json]
"""
from __future__ import annotations

import argparse
import os
import shlex
import sys

from chid.files import markdown_table
from chid.workspace import Workspace
from prnet.ceiling import (ceiling_table, measure, model_side, plot, preset_sides, summary_of,
                           write_summary)


def default_sides() -> list[int]:
    size = Workspace().size
    return sorted({size, *preset_sides(size).values(), 160, 128, 112, 96}, reverse=True)


def model_point(metrics_path: str, summary: dict) -> tuple[float, float]:
    """(pixel mm, test accuracy) of the model of a prnet-eval metrics.json."""
    import json

    from chid.config import from_dict
    from prnet.config import TrainConfig

    metrics = json.loads(open(metrics_path).read())
    model = from_dict(TrainConfig, metrics["train_config"]).model
    side = model_side(model, summary["map_size"])
    return summary["resolution_m"] * summary["map_size"] / side * 1e3, metrics["accuracy"]


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--file", required=True, help="a CHID file")
    p.add_argument("--pairs", type=int, default=2000, help="pairs drawn at random (default 2000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sides", type=int, nargs="+", default=None,
                   help="map sides in px to read at (default: 224, the presets' and a few more)")
    p.add_argument("--noise", help="a bench/label_noise.py --json summary: its accuracy ceiling")
    p.add_argument("--png", help="write the accuracy against the input's pixel size here")
    p.add_argument("--metrics", help="a prnet-eval metrics.json: its model drawn on the curve at "
                                     "its input's pixel size")
    p.add_argument("--json", help="write the summary here (for prnet-export --ceiling)")
    args = p.parse_args()
    noise = None
    if args.noise:
        from chid.label_noise import read_summary
        noise = read_summary(args.noise)["ceiling"]
    sides = args.sides or default_sides()
    m = measure(args.file, sides, args.pairs, args.seed)
    command = shlex.join(["python", "bench/label_ceiling.py", *sys.argv[1:]])
    summary = summary_of(m, command, os.path.basename(args.file), noise, args.png)
    presets = ", ".join(f"{name} {side} px" for name, side in preset_sides(m["map_size"]).items())
    print(f"{args.file}: {len(m['label'])} pairs, clearance cap {m['cap_m'] * 1e3:g} mm, margin "
          f"{m['margin']}; the presets' inputs as sides of the whole map: {presets}")
    for row in summary["sides"]:
        seg, depth = (row["rules"][r]["accuracy"] for r in ("segmentation", "depth components"))
        print(f"side {row['side']} px ({row['pixel_mm']:.2f} mm): label from the segmentation "
              f"{seg:.1%} right, from the depth components {depth:.1%} right")
    header, rows = ceiling_table(summary)
    print("\n".join(markdown_table(header, rows)))
    bands = list(summary["sides"][0]["rules"]["segmentation"]["by_size"])
    print("\n".join(markdown_table(["side", *(f"|dS| {b}" for b in bands)],
                                   [[f"{r['side']} px", *(f"{r['rules']['segmentation']['by_size'].get(b, float('nan')):.1%}"
                                                          for b in bands)]
                                    for r in summary["sides"]])))
    if noise is not None:
        print(f"physics noise floor ({args.noise}): accuracy ceiling {noise:.1%}")
    if args.png:
        plot(summary, args.png, model_point(args.metrics, summary) if args.metrics else None)
        print(f"wrote {args.png}")
    if args.json:
        write_summary(args.json, summary)
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
