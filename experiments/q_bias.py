"""How far Action-PNet's Q lies above the returns its greedy pushes earn: the overestimation
that Double DQN (``DQNConfig.double``) is there to remove.

Greedy push episodes (PolicyNMS, no stop) on held-out difficult training scenes of the run's n,
each as a training episode runs: at most 2n pushes, one push past separation, a push-out ends it.
Before each push it records Q(s, a) of the chosen push and the largest masked Q; after the
episode, the discounted return G_t = r_t + gamma r_{t+1} + ... (gamma from the checkpoint)
of the push reward the run trained on (``--reward`` for another). A calibrated Q has a mean
Q(s, a) - G_t near 0; the report splits it by whether the scene was already separated, where the
learned stop needs Q low. The study and its numbers: docs/experiments/double-dqn.md.

    python experiments/q_bias.py --checkpoint runs/dqn/last.pt --scenes 30
    python experiments/q_bias.py --scenes 30                   # the shipped policy
"""
import argparse
import time

import numpy as np
import torch

from chid.catalogue import load_catalogue
from chid.sim import Simulation
from policy.agents.learned import DQNPolicy
from policy.learning.stop_episodes import greedy_push_episode
from policy.learning.trainer import stored_transition
from policy.task.actions import PUSH
from policy.nets.checkpoint import load_nets, shipped_checkpoint
from policy.task.env import EnvConfig, PushGraspEnv
from policy.task.rewards import make_push_reward

SCENES = 3_000_000      # scene indices past training's, the evaluation's and the stop fit's


def episode_rows(env, policy, n: int, scene: int, seed: int, config) -> list[tuple]:
    """(Q(s, a), max masked Q, reward, separated before the push, G) per push of one episode,
    the episode as a training one (:func:`policy.learning.stop_fit.greedy_push_episode`), the
    rewards and terminals as the run trained on them: with ``separation_terminal``, the push
    that reaches separation earns ``completion_reward`` more and, like every push made in a
    separated scene, ends the return there."""
    env.reset(seed, n, scene)
    policy.reset(np.random.default_rng(scene))
    rows, terminal = [], []
    for separated, _, step in greedy_push_episode(env, policy, n, config.pushes_per_object,
                                                  config.after_separation):
        reward, end = stored_transition(config, PUSH, step.reward, step.info["reason"],
                                        separated, env.separated())
        rows.append([policy.last_q_action, policy.last_q_max, reward, separated])
        terminal.append(end)
    g = 0.0
    for row, end in zip(reversed(rows), reversed(terminal)):
        g = row[2] + (0.0 if end else config.preset.dqn.gamma * g)
        row.append(g)
    return [tuple(r) for r in rows]


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", help="policy-train checkpoint (default: the shipped policy)")
    p.add_argument("--scenes", type=int, default=30)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--reward", choices=("prnet", "ground_truth", "final"),
                   help="the push reward of the returns (default: the run's)")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    checkpoint = args.checkpoint or shipped_checkpoint()
    config, nets = load_nets(checkpoint)
    gamma = config.preset.dqn.gamma
    reward = args.reward or config.reward
    if reward == "local":
        p.error("the local reward reads the Q net being trained; give --reward prnet, "
                "ground_truth or final")
    env_config = EnvConfig(split="train", difficulty="difficult",
                           max_actions=config.objects[1] * config.pushes_per_object + 2)
    sim = Simulation()
    rng = np.random.default_rng(args.seed)
    t0 = time.perf_counter()
    try:
        env = PushGraspEnv(sim, load_catalogue(env_config.catalogue), env_config,
                           make_push_reward(reward, config.prnet if reward == "prnet" else None))
        policy = DQNPolicy(env_config, sim.workspace, nets=nets, config=config, stop=False)
        rows = []
        for k in range(args.scenes):
            n = int(rng.integers(config.objects[0], config.objects[1] + 1))
            rows += episode_rows(env, policy, n, SCENES + k, args.seed, config)
    finally:
        sim.close()
    r = np.array(rows, float)
    qa, qmax, rew, sep, g = r.T
    sep = sep.astype(bool)
    print(f"{checkpoint}: {len(r)} greedy pushes of {args.scenes} held-out training scenes "
          f"({time.perf_counter() - t0:.0f} s), push reward {reward}, gamma {gamma}, "
          f"TD target {'double' if config.preset.dqn.double else 'max'}")
    print(f"all states: Q(s, a) {qa.mean():.3f}, max Q {qmax.mean():.3f}, return G {g.mean():.3f}, "
          f"bias Q(s, a) - G {np.mean(qa - g):+.3f}, corr(Q, G) {np.corrcoef(qa, g)[0, 1]:.2f}")
    for name, m in (("not separated", ~sep), ("separated", sep)):
        if m.any():
            print(f"{name} ({m.sum()} states): Q(s, a) {qa[m].mean():.3f}, max Q "
                  f"{qmax[m].mean():.3f}, G {g[m].mean():.3f}, bias {np.mean(qa[m] - g[m]):+.3f}")


if __name__ == "__main__":
    main()
