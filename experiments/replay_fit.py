"""How well Action-PNet settings learn a push reward: fit the executed-pixel Q to the rewards of a
policy-train run's replay buffer, and rank held-out transitions.

A policy-train ``last.pt`` holds the current phase's replay buffer (2,000 transitions for the cpu
preset): give one written during the push phase (a run stopped in it, or a copy of ``last.pt``
taken while it ran; a finished run's holds the grasp phase's). This script trains fresh push nets
of several settings on its rewards alone (gamma 0: Q(s, a) -> r, Huber loss on the executed
pixel, as the DQN update with no bootstrap), and prints for each after every quarter of its
steps the held-out ROC-AUC of Q at the executed pixel for the separating pushes (r > 0) against
the rest. A setting that cannot rank the rewards it is given
cannot learn from them by Q-learning either. The study and its numbers:
docs/experiments/cpu-presets.md.

    python experiments/replay_fit.py --checkpoint runs/dqn/last.pt
    python experiments/replay_fit.py --checkpoint runs/dqn/last.pt --settings sgd-s8 adam-s4
    python experiments/replay_fit.py --checkpoint runs/dqn/last.pt --trained   # the run's own net

``--chid FILE`` takes the pushes of a CHID file instead of a replay (their before-state maps
resized to ``--size`` px, the push's start pixel and direction as the action, +0.5 for a label
1 and -0.5 for a label 0), e.g. to ask whether a larger input would rank pushes better:

    python experiments/replay_fit.py --chid chid-train.h5 --size 64 --settings adam-s4 --steps 1200
    python experiments/replay_fit.py --chid chid-train.h5 --size 112 --settings adam-s4 --steps 1200
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F

from chid.schema import DEPTH_SCALE_M
from policy.config import DQNConfig, QNetConfig
from policy.learning.dqn import make_optimizer
from policy.nets.checkpoint import read_checkpoint
from policy.nets.qnet import QNet
from policy.task.actions import PUSH, action_angle

STRIDE8 = QNetConfig(trunk="compact", input_size=64, compact_channels=(8, 16, 32), head_channels=32)
STRIDE4 = dataclasses.replace(STRIDE8, compact_channels=(16, 32, 64), compact_strides=(2, 2, 1))
# name: (net, optimizer, lr, transitions per step, steps): the same 4,000-8,000 transitions seen
SETTINGS = {
    "sgd-s8": (STRIDE8, "sgd", 1e-4, 1, 4000),        # the first cpu preset: the paper's SGD
    "adam-s8": (STRIDE8, "adam", 1e-3, 8, 1000),
    "adam-s4": (STRIDE4, "adam", 1e-3, 4, 2000),       # the cpu preset's trunk
    "adam-s4-b2": (STRIDE4, "adam", 1e-3, 2, 4000),    # the cpu preset
}


def roc_auc(score: np.ndarray, positive: np.ndarray) -> float:
    pos, neg = score[positive], score[~positive]
    return float((pos[:, None] > neg[None]).mean() + 0.5 * (pos[:, None] == neg[None]).mean())


def fit(name, data, train, test, seed: int, steps: int | None = None
        ) -> list[tuple[int, float, float]]:
    qnet, optimizer_name, lr, batch, default_steps = SETTINGS[name]
    steps = steps or default_steps
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    net = QNet(dataclasses.replace(qnet, input_size=data["depth"].shape[-1]))
    dqn = DQNConfig(optimizer=optimizer_name, lr=lr)
    optimizer = make_optimizer(net, dqn)
    angles = torch.as_tensor(action_angle(PUSH, np.arange(qnet.rotations)), dtype=torch.float32)

    def executed_q(idx):
        a = torch.as_tensor(data["action"][idx])
        q = net(torch.as_tensor(data["color"][idx]), torch.as_tensor(data["depth"][idx]),
                angles[a[:, 0]][:, None])[:, 0]
        return q[torch.arange(len(idx)), a[:, 1], a[:, 2]]

    out, t0 = [], time.perf_counter()
    for step in range(1, steps + 1):
        idx = rng.choice(train, batch)
        net.train()
        loss = F.huber_loss(executed_q(idx), torch.as_tensor(data["reward"][idx]))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step % (steps // 4) == 0:
            net.eval()
            with torch.no_grad():
                q = np.concatenate([executed_q(test[i:i + 50]).numpy()
                                    for i in range(0, len(test), 50)])
            out.append((step, roc_auc(q, data["reward"][test] > 0), time.perf_counter() - t0))
    return out


def trained_q(checkpoint, data) -> None:
    """The run's own Action-PNet on its replay: mean Q at the executed pixel per reward value,
    and the in-sample ROC-AUC (what the trained net has learned of the rewards it was fed)."""
    from policy.nets.checkpoint import load_nets

    net = load_nets(checkpoint)[1][PUSH]
    angles = torch.as_tensor(action_angle(PUSH, np.arange(net.config.rotations)), dtype=torch.float32)
    qs = []
    with torch.no_grad():
        for i in range(0, len(data["reward"]), 50):
            a = torch.as_tensor(data["action"][i:i + 50])
            q = net(torch.as_tensor(data["color"][i:i + 50]), torch.as_tensor(data["depth"][i:i + 50]),
                    angles[a[:, 0]][:, None])[:, 0]
            qs.append(q[torch.arange(len(a)), a[:, 1], a[:, 2]].numpy())
    q, r = np.concatenate(qs), data["reward"]
    print(f"the run's push net, in sample: ROC-AUC {roc_auc(q, r > 0):.3f} (r > 0 vs the rest)")
    for v in np.unique(r.round(3)):
        sel = r.round(3) == v
        print(f"  r = {v:+g}: {int(sel.sum())} transitions, executed-pixel Q {q[sel].mean():+.3f} "
              f"+- {q[sel].std():.3f}")


def chid_pushes(path: str, pairs: int, size: int, seed: int) -> dict:
    """``pairs`` pushes drawn at random from a CHID file as replay-like transitions at ``size``
    px: before-state color and depth (m), action (direction, row, col), reward +-0.5."""
    from chid import PushPairs, schema
    from chid.config import from_dict
    from chid.workspace import Workspace
    from prnet.model import area_resize

    with schema.open_pairs(path) as f:
        workspace = from_dict(Workspace, json.loads(f.attrs["workspace"]))
    data = PushPairs(path, color=True)
    frame = data.frame
    pixel = workspace.world_to_pixel(frame[["push_start_x", "push_start_y"]].to_numpy())
    inside = np.flatnonzero(((pixel >= 0) & (pixel < workspace.size)).all(1))
    idx = np.sort(np.random.default_rng(seed).choice(inside, min(pairs, len(inside)),
                                                     replace=False))
    color, depth = [], []
    with torch.no_grad():
        for i in range(0, len(idx), 500):        # read and resized in parts: a few 100 MB
            batch = data[idx[i:i + 500]]
            depth.append(area_resize(batch["before"][:, 0], size).numpy())
            c = area_resize(batch["before_color"].float(), size)
            color.append(c.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).numpy())
    scale = size / workspace.size
    action = np.column_stack([frame["push_direction"].to_numpy()[idx].astype(np.int64),
                              np.floor(pixel[idx] * scale).astype(np.int64)])
    reward = np.where(frame["label"].to_numpy()[idx] == 1, 0.5, -0.5).astype(np.float32)
    return {"color": np.ascontiguousarray(np.concatenate(color)), "depth": np.concatenate(depth),
            "action": action, "reward": reward}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--checkpoint", help="a policy-train last.pt (push phase)")
    source.add_argument("--chid", metavar="FILE", help="the pushes of a CHID file instead")
    p.add_argument("--pairs", type=int, default=6000, help="--chid: pushes drawn (default 6000)")
    p.add_argument("--size", type=int, default=64, help="--chid: map size in px (default 64)")
    p.add_argument("--settings", nargs="+", choices=sorted(SETTINGS), default=list(SETTINGS))
    p.add_argument("--held-out", type=int, default=300, help="transitions held out (default 300)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, help="steps of every setting (default: each its own, "
                                             "so that each sees the same 4,000-8,000 transitions)")
    p.add_argument("--trained", action="store_true",
                   help="only score the run's own push net on its replay (no fitting)")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    if args.chid is not None:
        if args.trained:
            print("replay_fit.py: error: --trained scores a run's replay: give --checkpoint",
                  file=sys.stderr)
            return 2
        if args.size < 16 or args.size % 8 or args.pairs < 1:
            print("replay_fit.py: error: need --size a multiple of 8, at least 16, and --pairs "
                  ">= 1", file=sys.stderr)
            return 2
        try:
            data = chid_pushes(args.chid, args.pairs, args.size, args.seed)
        except (OSError, ValueError) as e:         # chid.schema.SchemaError is a ValueError
            print(f"replay_fit.py: error: {e}", file=sys.stderr)
            return 1
    else:
        try:
            fields = read_checkpoint(args.checkpoint)["replay"]["fields"]
        except (ValueError, KeyError) as e:
            print(f"replay_fit.py: error: {args.checkpoint}: {e}", file=sys.stderr)
            return 1
        data = {k: fields[k].numpy() for k in ("color", "depth", "action", "reward")}
        data["depth"] = data["depth"].astype(np.float32) * DEPTH_SCALE_M  # stored units -> m
        data["action"] = data["action"].astype(np.int64)
    n = len(data["reward"])
    if args.steps is not None and args.steps < 4:
        print("replay_fit.py: error: --steps must be at least 4", file=sys.stderr)
        return 2
    if n <= args.held_out + 10:
        print(f"replay_fit.py: error: {n} transitions; need more than --held-out + 10", file=sys.stderr)
        return 1
    if args.trained:
        trained_q(args.checkpoint, data)
        return 0
    perm = np.random.default_rng(args.seed).permutation(n)
    test, train = perm[:args.held_out], perm[args.held_out:]
    values, counts = np.unique(data["reward"].round(3), return_counts=True)
    print(f"{n} transitions ({args.held_out} held out); rewards "
          + ", ".join(f"{v:+g}: {c}" for v, c in zip(values, counts)))
    print("setting      step   held-out ROC-AUC (r > 0 vs the rest)   seconds")
    for name in args.settings:
        for step, auc, seconds in fit(name, data, train, test, args.seed, args.steps):
            print(f"{name:<12} {step:>5}   {auc:.3f}                                 {seconds:.0f}",
                  flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
