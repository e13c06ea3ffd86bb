"""How well SeparationNet, the learned stop's judgement of a scene, carries to object kinds it
never saw, measured without the test split.

The 15 training kinds are split in two: SeparationNet trains on greedy push episodes of scenes
made of 10 of them (kinds A) and its threshold is fitted on other A scenes, as
``policy-fit-stop --separation`` does on all 15; it is then judged on scenes made of the other
5 (kinds B), which the push net saw in training but SeparationNet did not. The test split's kinds
are unseen by both nets; B is the nearest check that leaves them unseen. For each variant of
the net's config the report gives, on the A fit episodes and on the B episodes, the share of
episodes that the fitted stop ends separated within 2n pushes (beside the oracle stop's) and
the share of separated and of unseparated states it reads right, and, to tell a threshold that
does not carry from a judgement that does not, the B success at the threshold fitted on the B
episodes themselves (in-sample, an upper bound); the Q stop (the checkpoint's ``stop_q``
fitted again on the A episodes) is the reference row. The study and its numbers:
docs/experiments/separation-stop.md.

    python experiments/separation_transfer.py                           # the shipped policy's nets
    python experiments/separation_transfer.py --checkpoint runs/dqn/best.pt --variants default depth
"""
import argparse
import dataclasses
import time

import torch

from chid.catalogue import load_catalogue
from chid.sim import Simulation
from policy.agents.learned import DQNPolicy
from policy.stop_config import SEPARATION_SCENES, STOP_SCENES, SeparationNetConfig
from policy.learning.separation_fit import fit_separation_net, held_out_kinds, separation_episodes
from policy.learning.stop_episodes import stop_samples
from policy.learning.stop_fit import fit_threshold, replayed
from policy.nets.checkpoint import load_nets, shipped_checkpoint
from policy.task.env import EnvConfig, PushGraspEnv
from policy.task.rewards import make_push_reward

TRANSFER_SCENES = 5_000_000     # the B episodes' scene indices (past SeparationNet's and the fit's)
VARIANTS = {
    "default": SeparationNetConfig(),
    "depth": SeparationNetConfig(color=False),
    "color-augment": SeparationNetConfig(color_augment=True),
    "wide": SeparationNetConfig(channels=(32, 64, 128)),
    "contact": SeparationNetConfig(head="contact"),
    "contact-depth": SeparationNetConfig(head="contact", color=False),
}


def row(name: str, val: str, fit: dict, b_episodes, ppo: int, rule) -> str:
    """One line of the report: the A fit, the B episodes replayed at its threshold, and B's
    own in-sample fit; ``rule`` writes a threshold."""
    b, b_fit = replayed(b_episodes, fit["threshold"], ppo), fit_threshold(b_episodes, ppo)
    return (f"| {name} | {val} | {fit['success']:.1%} ({fit['oracle_success']:.1%}) | "
            f"{fit['separated_recall']:.1%} / {fit['unseparated_recall']:.1%} | "
            f"{b['success']:.1%} ({b['oracle_success']:.1%}) | "
            f"{b['separated_recall']:.1%} / {b['unseparated_recall']:.1%} | "
            f"{b_fit['success']:.1%} at {rule(b_fit['threshold'])} |")


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", help="policy-train checkpoint (default: the shipped policy)")
    p.add_argument("--scenes", type=int, default=300, help="SeparationNet's A training episodes")
    p.add_argument("--fit-scenes", type=int, default=120, help="A episodes of the threshold fit")
    p.add_argument("--transfer-scenes", type=int, default=150, help="B episodes")
    p.add_argument("--variants", nargs="+", default=["default", "depth"], choices=list(VARIANTS))
    p.add_argument("--epochs", type=int, default=SeparationNetConfig().epochs)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    checkpoint = args.checkpoint or shipped_checkpoint()
    config, nets = load_nets(checkpoint)
    seed, ppo = config.seed, config.pushes_per_object
    catalogue = load_catalogue()
    b_kinds = set(held_out_kinds(catalogue, 3))
    a_kinds = {k.name for k in catalogue.in_split("train")} - b_kinds
    env_config = EnvConfig(split="train", difficulty="difficult",
                           max_actions=config.objects[1] * ppo + 2)
    t0 = time.perf_counter()
    sim = Simulation()
    try:
        def episodes(kinds_out, scenes, first, label, contact=False):
            env = PushGraspEnv(sim, catalogue.without(kinds_out), env_config,
                               make_push_reward("ground_truth"))   # the reward plays no part
            policy = DQNPolicy(env_config, sim.workspace, nets=nets, config=config, stop=False)
            return stop_samples(env, policy, seed, scenes, config.objects, ppo, first=first,
                                keep_maps=True, keep_contact=contact, progress=label)
        train = episodes(b_kinds, args.scenes, SEPARATION_SCENES, "A: SeparationNet's episodes",
                         contact=any(VARIANTS[v].head == "contact" for v in args.variants))
        fit_eps = episodes(b_kinds, args.fit_scenes, STOP_SCENES, "A: fit episodes")
        b_eps = episodes(a_kinds, args.transfer_scenes, TRANSFER_SCENES, "B: episodes")
    finally:
        sim.close()
    recorded = time.perf_counter() - t0
    states = sum(len(e.q) for e in train)
    print(f"checkpoint {checkpoint}; kinds A: {', '.join(sorted(a_kinds))}; "
          f"kinds B: {', '.join(sorted(b_kinds))}")
    print(f"episodes recorded in {recorded:.0f} s: {args.scenes} A ({states} states), "
          f"{args.fit_scenes} A fit, {args.transfer_scenes} B (n in {list(config.objects)})")
    lines = ["| stop | validation accuracy (A) | A fit: success (oracle) | A fit states right: "
             "separated / not | B: success (oracle) | B states right: separated / not | "
             "B at a threshold fitted on B (in-sample) |",
             "|---|---|---|---|---|---|---|"]
    q_fit = fit_threshold(fit_eps, ppo)
    lines.append(row(f"Q < {q_fit['threshold']:.4f}", "-", q_fit, b_eps, ppo,
                     lambda t: f"Q < {t:.4f}"))
    for name in args.variants:
        cfg = dataclasses.replace(VARIANTS[name], epochs=args.epochs)
        t1 = time.perf_counter()
        net, trained = fit_separation_net(train, cfg, seed)
        val = min(trained["history"], key=lambda h: h["val_loss"])["val_accuracy"]
        fit = fit_threshold(separation_episodes(net, fit_eps), ppo)
        lines.append(row(f"SeparationNet {name}, p >= {1 - fit['threshold']:.4f} "
                         f"({time.perf_counter() - t1:.0f} s)", f"{val:.1%}", fit,
                         separation_episodes(net, b_eps), ppo, lambda t: f"p >= {1 - t:.4f}"))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
