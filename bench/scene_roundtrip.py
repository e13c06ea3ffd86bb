"""Data check: the protocol's seeded scenes saved with ``policy-eval --save-scenes`` and played
again from the file give the same episodes, over many seeds.

    python bench/scene_roundtrip.py --seeds 20 --scenes-per-n 2

For each seed it runs ``policy-eval --policy heuristic`` on the seeded scenes with
``--save-scenes``, then on the saved file, and compares the two episodes.csv row by row: the
outcome columns (separation, pushes, grasps, push-outs, rewards, the end) and every other column
but :data:`IGNORED`, the scores included. A saved scene starts from a respawn at exactly the
poses of the seeded episode's start (``rest``, ``chid.sim.Simulation.respawn_poses``), so the
rows should be equal to the last digit; the number of equal outcomes, of equal rows and the
largest start-score difference are printed. Exit 1 if a row differs.
"""
from __future__ import annotations

import argparse
import csv
import os
import subprocess
import sys
import tempfile
from pathlib import Path

OUTCOMES = ("n", "separated", "success", "pushes", "blocked_pushes", "grasp_attempts", "grasped",
            "multi_lifts", "unlifted", "objects_out", "grasp_ratio", "push_reward", "grasp_reward",
            "end")
# A scene of a file has no seed; a seeded episode's physics_steps include the settle of its
# packing, which a replay from settled poses skips; wall_s is a timing.
IGNORED = ("seed", "physics_steps", "wall_s")


def episodes(folder: Path) -> list[dict]:
    with open(folder / "episodes.csv", newline="") as f:
        return list(csv.DictReader(f))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=20, help="root seeds 0 .. SEEDS-1")
    p.add_argument("--scenes-per-n", type=int, default=2)
    p.add_argument("--objects", type=int, nargs=2, default=(3, 8))
    args = p.parse_args(argv)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    run = [sys.executable, "-c", "import sys; from policy.cli.evaluate import eval_main; "
           "sys.exit(eval_main(sys.argv[1:]))", "--policy", "heuristic", "--no-progress"]
    same = equal = total = 0
    worst = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(args.seeds):
            d = Path(tmp) / str(seed)
            d.mkdir()
            subprocess.run([*run, "--seed", str(seed), "--objects", *map(str, args.objects),
                            "--scenes-per-n", str(args.scenes_per_n), "--save-scenes",
                            str(d / "s.json"), "--out", str(d / "a")], env=env, check=True,
                           capture_output=True)
            replay = subprocess.run([*run, "--scenes", str(d / "s.json"), "--out", str(d / "b")],
                                    env=env, capture_output=True, text=True)
            if replay.returncode != 0:
                print(f"seed {seed}: the saved scenes are refused: {replay.stderr.strip()}")
                total += len(episodes(d / "a"))
                continue
            for a, b in zip(episodes(d / "a"), episodes(d / "b"), strict=True):
                total += 1
                same += all(a[k] == b[k] for k in OUTCOMES)
                equal += all(a[k] == b[k] for k in a if k not in IGNORED)
                worst = max(worst, abs(float(a["score_start"]) - float(b["score_start"])))
    print(f"{same} of {total} replayed episodes have the seeded episode's outcomes, {equal} its "
          f"whole row ({args.seeds} seeds, {args.scenes_per_n} scenes per n); largest start-score "
          f"difference {worst:.2e}")
    return 0 if equal == total else 1


if __name__ == "__main__":
    raise SystemExit(main())
