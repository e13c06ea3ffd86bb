"""What a step through the Gymnasium adapter costs against the same step through PushGraspEnv.

Each id's episodes are played in lockstep by two environments of one process: the adapter
(policy.task.gym_env, masks and observation included) and a PushGraspEnv of the same config and
push reward, each with its own simulation. Every action is drawn from the adapter's mask and run
by both; only the step calls are timed, in alternating order, and their rewards must agree.

    python bench/gym_step.py --episodes 3
"""
import argparse
import time

import numpy as np
import torch

import gymnasium as gym

import policy.task.gym_env  # noqa: F401  (registers the ids)
from chid.catalogue import load_catalogue
from chid.sim import Simulation
from policy.task.env import PushGraspEnv
from policy.task.gym_env import ENV_IDS
from policy.task.rewards import make_push_reward


def lockstep(env_id: str, episodes: int, seed: int, **kwargs) -> dict:
    """Seconds spent in the adapter's steps and in PushGraspEnv's, and the step counts."""
    env = gym.make(env_id, **kwargs).unwrapped
    cfg = env.config
    sim = Simulation()
    plain = PushGraspEnv(sim, load_catalogue(cfg.catalogue), cfg.env_config(),
                         make_push_reward(cfg.reward, cfg.prnet_checkpoint, cfg.device))
    rng = np.random.default_rng(seed)
    spent = {"adapter": 0.0, "plain": 0.0, "push": 0, "grasp": 0}
    for k in range(episodes):
        _, info = env.reset(seed=seed + k)
        plain.reset(seed + k, env.task.observation.num_objects, 0)
        done, t = False, 0
        while not done:
            index = int(rng.choice(np.flatnonzero(info["action_mask"])))
            action = env.decode(index)
            order = ("adapter", "plain") if t % 2 == 0 else ("plain", "adapter")
            for who in order:
                t0 = time.perf_counter()
                if who == "adapter":
                    _, reward, terminated, truncated, info = env.step(index)
                else:
                    step = plain.step(action)
                spent[who] += time.perf_counter() - t0
            if step.reward != reward:
                raise AssertionError(f"{env_id}: the rewards differ ({reward} != {step.reward})")
            spent[action.kind] += 1
            done, t = terminated or truncated, t + 1
    env.close()
    sim.close()
    return spent


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=3, help="episodes per id")
    p.add_argument("--ids", nargs="+", default=list(ENV_IDS), choices=list(ENV_IDS))
    p.add_argument("--map-size", type=int, default=224)
    p.add_argument("--action-grid", type=int, default=None)
    p.add_argument("--reward", default="prnet")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    torch.set_num_threads(1)
    print(f"map {args.map_size} px, action grid {args.action_grid or args.map_size}, reward "
          f"{args.reward}, {args.episodes} episodes per id, one process, one torch thread")
    total = {"adapter": 0.0, "plain": 0.0}
    for env_id in args.ids:
        s = lockstep(env_id, args.episodes, args.seed, map_size=args.map_size,
                     action_grid=args.action_grid, reward=args.reward)
        steps = s["push"] + s["grasp"]
        for who in total:
            total[who] += s[who]
        print(f"{env_id:18s} {steps:3d} steps ({s['push']} pushes, {s['grasp']} grasps): adapter "
              f"{1e3 * s['adapter'] / steps:6.1f} ms, PushGraspEnv {1e3 * s['plain'] / steps:6.1f} "
              f"ms per step, ratio {s['adapter'] / s['plain']:.3f}")
    print(f"all ids: ratio {total['adapter'] / total['plain']:.3f} (target <= 1.10)")


if __name__ == "__main__":
    main()
