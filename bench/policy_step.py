"""Milliseconds per environment step (push or grasp, settle and observe included) and
evaluation episodes per second, on this machine, one process.

    python bench/policy_step.py --episodes 6
"""
import argparse
import time

import numpy as np

from chid.catalogue import load_catalogue
from chid.sim import Simulation
from policy.task.actions import GRASP, PUSH
from policy.agents.registry import make_policy
from policy.task.env import EnvConfig, PushGraspEnv
from policy.evaluation.protocol import EvalConfig, run_episode


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=6)
    p.add_argument("--objects", type=int, default=5)
    args = p.parse_args()
    catalogue = load_catalogue(None)
    sim = Simulation()
    env = PushGraspEnv(sim, catalogue, EnvConfig(max_actions=40))
    policy = make_policy("random")
    times = {PUSH: [], GRASP: []}
    for k in range(args.episodes):
        env.reset(0, args.objects, k)
        policy.reset(np.random.default_rng(k))
        for kind, count in ((PUSH, 10), (GRASP, args.objects)):
            for _ in range(count):
                action = policy.select(env.observation, kind)
                if action is None or env.done:
                    break
                t = time.perf_counter()
                env.step(action)
                times[kind].append(time.perf_counter() - t)
    for kind, ts in times.items():
        print(f"{kind:5s} step: {1e3 * np.mean(ts):6.1f} ms mean, {1e3 * np.median(ts):6.1f} ms median "
              f"over {len(ts)} steps (n = {args.objects}, settle + observe included)")
    config = EvalConfig(policy="heuristic", objects=(3, 8), scenes_per_n=1)
    env = PushGraspEnv(sim, catalogue, config.env_config())
    heuristic = make_policy("heuristic")
    t = time.perf_counter()
    for n, k in config.episodes():
        run_episode(env, heuristic, config, n, k)
    wall = time.perf_counter() - t
    print(f"evaluation: {len(config.episodes()) / wall:.2f} episodes/s (heuristic, n = 3..8, one "
          f"process); the 150-episode protocol ~ {150 * wall / len(config.episodes()):.0f} s per worker")
    sim.close()


if __name__ == "__main__":
    main()
