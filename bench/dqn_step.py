"""The cost of one DQN training step of a ``policy-train`` preset, broken down (environment,
push reward, acting forward, update: TD target, online forward, backward; replay), and training
steps/s, on this machine, one process, policy-train's torch threads (``--threads``, default 2).

    python bench/dqn_step.py --push-steps 100 --grasp-steps 40             # the default preset
    python bench/dqn_step.py --preset cpu --push-steps 100 --grasp-steps 0 --reward prnet
    python bench/dqn_step.py --push-steps 100 --grasp-steps 0 --reward prnet --norm group

``--reward prnet`` uses an untrained PR-Net of the prnet CPU presets' architecture (its cost is
that of a trained one). Steps run through :class:`policy.learning.trainer.Trainer`, the loop policy-train
runs; the update's parts are then timed one by one on replayed batches.
"""
import argparse
import dataclasses
import statistics
import tempfile
import time
from pathlib import Path

import torch

from policy.learning.dqn import batch_target, executed_q, to_tensors
from policy.config import DEFAULT_TRAIN_PRESET, NORMS, TRAIN_PRESETS
from policy.learning.trainer import DEFAULT_THREADS, KINDS, Trainer


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", choices=sorted(TRAIN_PRESETS), default=DEFAULT_TRAIN_PRESET,
                   help=f"a policy-train preset (default {DEFAULT_TRAIN_PRESET})")
    p.add_argument("--push-steps", type=int, default=100)
    p.add_argument("--grasp-steps", type=int, default=40)
    p.add_argument("--reward", choices=("ground_truth", "prnet"), default="ground_truth")
    p.add_argument("--norm", choices=NORMS, help="the nets' normalisation (default: the preset's)")
    p.add_argument("--threads", type=int, default=DEFAULT_THREADS,
                   help=f"torch threads (default {DEFAULT_THREADS}, policy-train's)")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    run = TRAIN_PRESETS[args.preset]
    qnet = run.preset.qnet if args.norm is None else dataclasses.replace(run.preset.qnet,
                                                                         norm=args.norm)
    preset = dataclasses.replace(run.preset, qnet=qnet, dqn=dataclasses.replace(
        run.preset.dqn, push_steps=args.push_steps, grasp_steps=args.grasp_steps))
    with tempfile.TemporaryDirectory() as tmp:
        prnet = None
        if args.reward == "prnet":
            from prnet.checkpoint import save_checkpoint
            from prnet.model import PRNet
            from prnet.config import PRESETS as PRNET_PRESETS
            prnet = str(Path(tmp) / "prnet.pt")
            save_checkpoint(prnet, PRNet(PRNET_PRESETS["cpu"]["model"]))
        # no evaluation and no checkpoint inside the measured steps
        config = dataclasses.replace(run, preset=preset, reward=args.reward, prnet=prnet,
                                     checkpoint_every=10**9, eval_every=10**9)
        trainer = Trainer(config, Path(tmp))
        trainer.state.next_eval = trainer.state.next_checkpoint = 10**9
        t0 = time.perf_counter()
        for kind, steps in zip(KINDS, (args.push_steps, args.grasp_steps)):
            phase0, s0 = time.perf_counter(), trainer.state.step
            tim0 = dict(trainer.timings)
            while trainer.state.phase_step < steps:
                trainer.state.rows.append(trainer.episode(kind))
            n = trainer.state.step - s0
            wall = time.perf_counter() - phase0
            if n:
                parts = {k: (trainer.timings[k] - tim0[k]) / n * 1e3 for k in trainer.timings}
                other = wall / n * 1e3 - sum(parts.values())
                print(f"{kind:5s} phase, {args.preset} preset, {n} steps: {n / wall:.2f} steps/s; "
                      f"ms per step: " + ", ".join(f"{k} {v:.0f}" for k, v in parts.items())
                      + f", resets and bookkeeping {other:.0f}")
            trainer.state.phase, trainer.state.phase_step = trainer.state.phase + 1, 0
            if kind == KINDS[0] and args.grasp_steps:
                trainer.replay = type(trainer.replay)(preset.replay)
        total = trainer.state.step / (time.perf_counter() - t0)
        # the update's parts, on replayed batches of the last phase's net
        kind = KINDS[min(trainer.state.phase, len(KINDS)) - 1]
        net, target = trainer.nets[kind].train(), trainer.targets[kind]
        angles = torch.as_tensor(trainer.angles[kind], dtype=torch.float32)
        times = {"TD target": [], "online forward (executed rotation)": [],
                 "backward and SGD step": []}
        for _ in range(10):
            batch = to_tensors(trainer.replay.sample(preset.dqn.batch_size, trainer.rng, 0), "cpu")
            t = time.perf_counter()
            batch_target(net, target, batch, preset.dqn, angles)
            t1 = time.perf_counter()
            q = executed_q(net, batch, angles)
            t2 = time.perf_counter()
            trainer.optimizers[kind].zero_grad()
            q.mean().backward()
            trainer.optimizers[kind].step()
            t3 = time.perf_counter()
            for name, v in zip(times, (t1 - t, t2 - t1, t3 - t2)):
                times[name].append(v)
        trainer.close()
    print(f"update of batch {preset.dqn.batch_size} (median of 10), ms: "
          + ", ".join(f"{k} {statistics.median(v) * 1e3:.0f}" for k, v in times.items()))
    print(f"overall: {total:.2f} training steps/s ({args.threads} torch thread(s)); "
          f"the preset's {run.preset.dqn.push_steps:,} push steps would take "
          f"{run.preset.dqn.push_steps / max(total, 1e-9) / 60:.0f} min at this rate")


if __name__ == "__main__":
    main()
