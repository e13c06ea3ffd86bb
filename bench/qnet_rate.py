"""The size of a preset's Q net (Action-PNet and Action-GNet share it) and the cost of one
forward and backward pass over all 16 rotations, per batch size, on this machine.

For each batch size in ``--batch``: random uint8 colour and depth maps of the preset's input
size, one warm-up pass, then the fastest of ``--repeats`` forward + backward passes of the 16
rotations (``policy.nets.qnet.QNet``), in ms per batch and per state, with ``--threads`` torch
threads. One run on a noisy machine; nothing is asserted.

Run:  python bench/qnet_rate.py [--preset cpu] [--batch 1 8] [--repeats 3] [--threads 1]
"""
import argparse
import time

import numpy as np
import torch

from chid.push import NUM_DIRECTIONS, direction_angle
from policy.config import PRESETS
from policy.nets.qnet import QNet, parameter_count


def forward_backward_s(net: QNet, batch: int, repeats: int, headings: torch.Tensor) -> float:
    """Seconds of the fastest of ``repeats`` forward + backward passes of ``batch`` random states
    over ``headings`` (radians), after one warm-up pass."""
    s = net.config.input_size
    color = torch.randint(0, 256, (batch, s, s, 3), dtype=torch.uint8)
    depth = torch.rand(batch, s, s) * 0.1                                 # m above the table
    net(color, depth, headings).sum().backward()                          # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        net(color, depth, headings).sum().backward()
        times.append(time.perf_counter() - start)
    return min(times)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", choices=sorted(PRESETS), default="cpu")
    p.add_argument("--batch", type=int, nargs="+", default=[1, 8], help="batch sizes")
    p.add_argument("--repeats", type=int, default=3, help="timed passes per batch size")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    config = PRESETS[args.preset].qnet
    torch.manual_seed(0)
    net = QNet(config)
    headings = torch.as_tensor(direction_angle(np.arange(NUM_DIRECTIONS)), dtype=torch.float32)
    print(f"{args.preset} preset: {parameter_count(net):,} parameters, {config.trunk} trunk, "
          f"{config.input_size} px input")
    for batch in args.batch:
        t = forward_backward_s(net, batch, args.repeats, headings)
        print(f"batch {batch}: forward + backward of {NUM_DIRECTIONS} rotations {1e3 * t:.0f} ms "
              f"({1e3 * t / batch:.0f} ms per state; best of {args.repeats}, "
              f"{torch.get_num_threads()} thread(s))")


if __name__ == "__main__":
    main()
