"""The edge guard of the Q-map policies (policy.task.masks.MaskConfig.edge_guard), measured on
the shipped DQN: the pusher's end alone against the corridor of the push (its first blob, or
the chain of blobs it carries) at several margins, on the protocol's episodes of one seed. The
studies and their numbers: docs/experiments/corridor-guard.md, docs/experiments/chain-guard.md.

    python experiments/corridor_guard.py --seed 5 --stop gaps --out runs/corridor-s5.csv
    python experiments/corridor_guard.py --seed 5 --stop gaps --guards corridor:0.03 corridor:0.04
    python experiments/corridor_guard.py --seed 5 --stop gaps --grasps 0 --guards corridor:0.02 chain:0.02 chain:0.03

Each guard is ``corridor:MARGIN_M`` (the first blob the pusher meets carried on),
``chain:MARGIN_M`` (the blobs that a carried blob meets carried in turn as well, the default
guard), ``pusher`` (the pusher's end 5 cm inside) or ``off``. The study of the chain:
docs/experiments/chain-guard.md. Prints,
per guard, the separation success and push-outs per n and in all, and writes every episode's row
(the policy-eval columns, with the guard) to ``--out``.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

from chid.catalogue import load_catalogue  # noqa: E402
from chid.sim import Simulation  # noqa: E402
from policy.agents.registry import make_policy  # noqa: E402
from policy.evaluation.protocol import EPISODE_FIELDS, EvalConfig, run_episode  # noqa: E402
from policy.evaluation.runner import policy_arguments  # noqa: E402
from policy.task.env import PushGraspEnv  # noqa: E402
from policy.task.masks import MaskConfig  # noqa: E402
from policy.task.rewards import make_push_reward  # noqa: E402


def guard_config(spec: str) -> MaskConfig:
    """``chain:MARGIN`` (the blobs a carried blob meets carried too), ``corridor:MARGIN`` (the
    first blob met alone), ``pusher`` or ``off`` as the MaskConfig of that guard."""
    kind, _, margin = spec.partition(":")
    if kind in ("chain", "corridor"):
        margins = {"corridor_margin": float(margin)} if margin else {}    # else the default
        return MaskConfig(edge_guard="corridor", corridor_chain=kind == "chain", **margins)
    return MaskConfig(edge_guard=kind)


def play(config: EvalConfig, masks: MaskConfig) -> list[dict]:
    env_cfg = dataclasses.replace(config.env_config(), masks=masks)
    sim = Simulation()
    env = PushGraspEnv(sim, load_catalogue(env_cfg.catalogue), env_cfg,
                       make_push_reward(config.reward, config.prnet))
    policy = make_policy(config.policy, env=env_cfg, workspace=sim.workspace,
                         **policy_arguments(config))
    try:
        return [run_episode(env, policy, config, n, k) for n, k in config.episodes()]
    finally:
        sim.close()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=5, help="the protocol's root seed (default 5: "
                   "fresh scenes; 0 is the test split's)")
    p.add_argument("--stop", default="gaps", choices=("gaps", "learned", "oracle"))
    p.add_argument("--guards", nargs="+", default=["pusher", "corridor:0.0", "corridor:0.01",
                                                     "corridor:0.02"])
    p.add_argument("--objects", type=int, nargs=2, default=(3, 8))
    p.add_argument("--scenes-per-n", type=int, default=25)
    p.add_argument("--grasps", type=int, default=EvalConfig.grasps_per_object,
                   help="grasp attempts per object after the pushes (0: none; separation and "
                   "push-outs are the push phase's)")
    p.add_argument("--out", help="CSV of every episode")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    config = EvalConfig(policy="dqn", stop=args.stop, seed=args.seed, objects=tuple(args.objects),
                        scenes_per_n=args.scenes_per_n, grasps_per_object=args.grasps)
    rows = []
    ns = list(range(args.objects[0], args.objects[1] + 1))
    print(f"| guard (--stop {args.stop}, --seed {args.seed}) | "
          + " | ".join(f"n = {n}" for n in ns) + " | separated | push-outs |")
    print("|---|" + "---|" * (len(ns) + 2))
    for spec in args.guards:
        t0 = time.perf_counter()
        played = play(config, guard_config(spec))
        rows += [{"guard": spec, **r} for r in played]
        per_n = [sum(r["success"] for r in played if r["n"] == n) for n in ns]
        outs = sum(r["end"] == "push-out" for r in played)
        print(f"| {spec} | " + " | ".join(map(str, per_n)) + f" | {sum(per_n)} of {len(played)} "
              f"| {outs} |", flush=True)
        print(f"  ({len(played)} episodes in {time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    if args.out:
        with open(args.out, "w", newline="") as f:
            w = csv.DictWriter(f, ["guard", *EPISODE_FIELDS])
            w.writeheader()
            w.writerows({k: r[k] for k in ["guard", *EPISODE_FIELDS]} for r in rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
