"""PR-Net training throughput per backbone, data-loading share, and reward latency, in one run.

1. For each backbone: training pairs/s (forward, backward, SGD step) on batches of real CHID
   pairs already in memory, at the given input size (default 224, the paper's) and batch size.
2. For the quick preset: the share of a training step spent waiting for data, with the pairs
   decoded into memory once (the preset's default) and streamed from the file by the training's
   streaming loader (``TrainConfig.loader``: 2 reader threads), on 4,000 pairs of the file.
3. Reward latency: ``prnet.PushReward()``, the shipped model (or ``--checkpoint PATH``'s; several
   paths: their probabilities averaged), scoring 16 candidate pairs in one batch, in ms (median
   of 20 calls): on PushReward's own choice of threads (one for a small batch,
   ``prnet.reward.SMALL_BATCH``) and on torch's default, with flip test-time augmentation too,
   first with nothing started beside it, then with busy-loop processes keeping every core busy
   (``--busy``: how many; the real case is a simulator or a second worker beside the reward).
   The load average before each row says what else ran on the machine.

Run:  python bench/prnet_rate.py --file chid-train.h5 [--size 224] [--batch 32] [--steps 5] [--wait-steps 60]
      [--latency-only] [--checkpoint PATH [PATH ...]] [--busy 0 2]
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time

import torch

import chid
from prnet.backbones import BACKBONES
from prnet.config import PRESETS, TrainConfig
from prnet.data import augment
from prnet.model import PRNet, PRNetConfig
from prnet.reward import PushReward
from prnet.train import batch_loss, load_data, seed_everything


def train_rate(model_cfg: PRNetConfig, batch: list[torch.Tensor], steps: int,
               dense_weight: float = 0.0) -> float:
    """Training pairs/s; with ``dense_weight``, the dense head's loss (on a zero target) too."""
    model = PRNet(model_cfg).train()
    opt = torch.optim.SGD(model.parameters(), lr=1e-4, momentum=0.95)
    before, after, label = batch
    target = torch.zeros(len(label), 4, before.shape[-1] // 4, before.shape[-1] // 4)
    for i in range(steps + 1):
        if i == 1:
            t = time.perf_counter()   # the first step warms up the allocator
        opt.zero_grad()
        batch_loss(model, before, after, label, target, "cpu", dense_weight)[1].backward()
        opt.step()
    return steps * len(label) / (time.perf_counter() - t)


def epochs_of(loader):
    """The loader's batches, epoch after epoch, so that a small file still gives enough steps."""
    while True:
        empty = True
        for batch in loader:
            empty = False
            yield batch
        if empty:
            raise ValueError("the loader gives no batch: the file holds too few pairs")


def data_wait(cfg: TrainConfig, loader, batches: int = 60) -> tuple[float, float]:
    """(share of the step time spent waiting for the next batch, ms per step) of ``loader``,
    timed over ``batches`` steps after 5 warm-up steps."""
    model = PRNet(cfg.model).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    g = torch.Generator().manual_seed(0)
    wait = compute = 0.0
    timed = 0
    t_end = time.perf_counter()
    for i, (before, after, label, rev, target) in enumerate(epochs_of(loader)):
        t_data = time.perf_counter()
        before, after, label, target = augment(before, after, label, rev, target, cfg.flips, g)
        opt.zero_grad()
        batch_loss(model, before, after, label, target, "cpu", cfg.dense_weight)[1].backward()
        opt.step()
        if i >= 5:   # once the workers are running
            wait += t_data - t_end
            compute += time.perf_counter() - t_data
            timed += 1
        t_end = time.perf_counter()
        if timed == batches:
            break
    return wait / (wait + compute), (wait + compute) / timed * 1e3


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--file", required=True, help="a CHID file (train split)")
    p.add_argument("--size", type=int, default=224, help="input size for the backbone table")
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--steps", type=int, default=5, help="timed steps per backbone")
    p.add_argument("--wait-steps", type=int, default=60,
                   help="timed steps of the data-wait measurement (default 60)")
    p.add_argument("--latency-only", action="store_true", help="measure the reward latency alone")
    p.add_argument("--checkpoint", nargs="+", default=None,
                   help="the PR-Net checkpoint(s) of the latency (default: the shipped model); "
                        "several: their probabilities averaged")
    p.add_argument("--busy", nargs="+", type=int, default=[0, os.cpu_count() or 1],
                   help="busy-loop processes started beside the latency's calls, one row each "
                        "(default: 0, then one per core)")
    args = p.parse_args()
    torch.manual_seed(0)
    pairs = chid.PushPairs(args.file)
    items = [pairs[i] for i in range(args.batch)]
    batch = [torch.stack([it["before"] for it in items]), torch.stack([it["after"] for it in items]),
             torch.stack([it["label"] for it in items])]
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, batch {args.batch}")
    for name in BACKBONES if not args.latency_only else ():
        cfg = PRNetConfig(backbone=name, input_size=args.size)
        print(f"{name:20s} {args.size} px, two trunks: {train_rate(cfg, batch, args.steps):7.1f} "
              f"training pairs/s")
    if not args.latency_only:
        training_and_loading(args, batch)
    latency(items[:16], args.checkpoint, args.busy)


def training_and_loading(args, batch) -> None:
    """Parts 1 (the CPU presets' model) and 2 of the module docstring."""
    cpu = PRESETS["cpu"]
    cfg = cpu["model"]
    print(f"CPU presets' model   {cfg.input_size} px, {cfg.fusion} fusion, with the dense loss: "
          f"{train_rate(cfg, batch, args.steps * 4, cpu['dense_weight']):7.1f} training pairs/s")

    for in_memory in (True, False):
        quick = TrainConfig(train=args.file, out="-", max_pairs=4000,
                            **{**PRESETS["quick"], "in_memory": in_memory})
        t = time.perf_counter()
        loader, _, _ = load_data(quick, seed_everything(0))
        setup = time.perf_counter() - t
        share, ms = data_wait(quick, loader, args.wait_steps)
        how = (f"decoded into memory once ({setup / quick.max_pairs * 1e3:.2f} s per 1,000 pairs)" if in_memory
               else f"streamed from the file by {quick.workers} loader {quick.loader}")
        print(f"quick preset, pairs {how}: {share:.1%} of the step time waiting for data "
              f"({ms:.0f} ms per batch of {quick.batch_size}, {quick.batch_size / ms * 1e3:.0f} pairs/s)")


def busy_loops(n: int) -> list[subprocess.Popen]:
    """Start ``n`` processes that each keep one core busy until they are terminated."""
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]


def median_ms(reward: PushReward, before: torch.Tensor, after: torch.Tensor, calls: int = 20) -> float:
    """Median wall time of ``calls`` calls of ``reward`` on the batch, in ms, after 2 warm-ups."""
    for _ in range(2):
        reward(before, after)
    times = []
    for _ in range(calls):
        t = time.perf_counter()
        reward(before, after)
        times.append(time.perf_counter() - t)
    return statistics.median(times) * 1e3


def latency(sixteen: list[dict], checkpoint: list[str] | None = None, busy: list[int] = (0,)) -> None:
    """Part 3 of the module docstring."""
    b = torch.stack([it["before"] for it in sixteen])
    a = torch.stack([it["after"] for it in sixteen])
    default = torch.get_num_threads()
    # None: the shipped model (prnet.shipped); several paths: their probabilities averaged
    rewards = {"PushReward's choice": PushReward(checkpoint, device="cpu"),
               f"torch's default ({default} threads)": PushReward(checkpoint, device="cpu",
                                                                  threads=default),
               "flip TTA, PushReward's choice": PushReward(checkpoint, device="cpu", flips=True)}
    first = rewards["PushReward's choice"]
    cfg = first.model.config
    window = f", window {cfg.crop} px" if cfg.crop else ""
    what = ("the shipped model" if checkpoint is None else " + ".join(checkpoint))
    print(f"reward latency, {what} ({cfg.backbone}, {cfg.input_size} px{window}), 16 pairs in one "
          f"batch, ms (median of 20); PushReward's choice: {first.threads_for(len(b))} thread(s)")
    for n in busy:
        load = os.getloadavg()[0]
        spinners = busy_loops(n)
        try:
            time.sleep(0.5 if n else 0.0)     # the loops running before the first call
            row = {name: median_ms(r, b, a) for name, r in rewards.items()}
        finally:
            for s in spinners:
                s.terminate()
            for s in spinners:
                s.wait()
        cells = ", ".join(f"{name} {ms:.1f}" for name, ms in row.items())
        print(f"  {n} busy-loop process(es) beside it (load average {load:.2f} before): {cells}")


if __name__ == "__main__":
    main()
