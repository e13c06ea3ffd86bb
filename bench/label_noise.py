"""The label noise floor of a CHID file: how often a push's label flips when the push is repeated
with its start moved 0.5 mm or its heading turned 0.5 degrees (``chid.label_noise`` measures it
and says how).

Prints the flip rate, the flip rate and the share of pairs by the distance |dS - margin| of the
stored change of the separation score from the margin, the share of pairs that never flip, and
the implied accuracy ceiling of any classifier. ``--png PATH`` plots the flip rate against
|dS - margin|; ``--json PATH`` writes the summary with the command and the figure's path, which
``chid-card --label-noise PATH`` puts into the dataset card's labelling section. One run;
nothing is asserted.

Run:  python bench/label_noise.py --file chid-train.h5 [--pairs 300] [--repeats 8] [--seed 0]
                                  [--png label_noise.png] [--json label_noise.json]
"""
from __future__ import annotations

import argparse
import os
import shlex
import sys

from chid.label_noise import measure, plot, summarize, write_summary


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--file", required=True, help="a CHID file (the train split)")
    p.add_argument("--pairs", type=int, default=300, help="pairs drawn at random (default 300)")
    p.add_argument("--repeats", type=int, default=8, help="perturbed repeats per pair (default 8)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--png", help="write the flip rate against |dS - margin| here")
    p.add_argument("--json", help="write the summary here (for chid-card --label-noise)")
    args = p.parse_args()
    m = measure(args.file, args.pairs, args.repeats, args.seed)
    print(f"{args.file}: {m['drawn']} of {m['file_pairs']} pairs drawn; {m['not_reproduced']} whose "
          f"before state was not reproduced and {m['label_differs']} whose unperturbed repeat gave "
          f"another label left out; {m['void_repeats']} repeats blocked or still moving")
    if not m["label"]:
        print("no pair measured")
        return
    s = summarize(m)
    print(f"flip rate {s['flips'] / s['repeats']:.1%} ({s['flips']} of {s['repeats']} repeats, "
          f"{s['pairs']} pairs); {s['never_flip']} of {s['pairs']} pairs "
          f"({s['never_flip'] / s['pairs']:.1%}) never flip")
    print(f"implied accuracy ceiling (1 - mean minority share per pair): {s['ceiling']:.1%}")
    print("| |dS - margin| | pairs | share of pairs | repeats | flip rate |\n|---|---|---|---|---|")
    for b in s["bins"]:
        rate = f"{b['flips'] / b['repeats']:.1%}" if b["repeats"] else "-"
        print(f"| {b['bin']} | {b['pairs']} | {b['pairs'] / s['pairs']:.1%} | {b['repeats']} | {rate} |")
    if args.png:
        plot(s, args.png)
        print(f"wrote {args.png}")
    if args.json:
        write_summary(args.json, m, shlex.join(["python", "bench/label_noise.py", *sys.argv[1:]]),
                      os.path.basename(args.file), args.png)
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
