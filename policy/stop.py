"""The learned switch from pushing to grasping: Action-PNet's stop threshold (paper section III-A).

The paper: "the pushing state-action value decreases to a low level when the objects are
already separated", and the policy stops pushing below a threshold; it gives no level. A fixed
level does not carry from one trained net to another (the largest of some 10^5 masked Q values
sits well above their mean), so the level is fitted to the trained net, on training scenes only:

1. play greedy push episodes (no stop) on held-out difficult training scenes, n in [3, 6]
   (:data:`STOP_SCENES` on: neither policy-train's episodes nor its held-out evaluation), for
   2n pushes and one push past separation, recording before every push the largest masked push
   Q, q(s) = max over the push mask and the 16 headings, and whether s is separated;
2. the threshold t is the one that best tells the two apart, "stop" = q(s) < t, by balanced
   accuracy (each class weighs half, so the share of separated states does not bias t).

``python -m policy.stop --checkpoint best.pt --out stopped.pt`` writes a copy of the checkpoint
whose config carries t as ``DQNConfig.stop_q`` and whose ``stop_fit`` entry records the fit, and
a histogram PNG of q(s) by class with t.
"""
from __future__ import annotations

import dataclasses
import shlex
import sys
from pathlib import Path

import numpy as np

from policy.actions import PUSH

STOP_SCENES = 2_000_000       # scene indices of the fit (policy.train.HELD_OUT is 1_000_000)


def fit_threshold(q: np.ndarray, separated: np.ndarray) -> dict:
    """The threshold t that best separates q(s) of separated states (``separated`` True) from the
    others with "separated" = q < t, by balanced accuracy; t is the midpoint between the two
    sorted q values it falls between. Returns t and the fit's accuracies and counts.

    With only one class present there is nothing to tell apart: ValueError."""
    q, sep = np.asarray(q, float), np.asarray(separated, bool)
    if len(q) != len(sep) or sep.all() or not sep.any():
        raise ValueError(f"need states of both kinds, got {int(sep.sum())} separated and "
                         f"{int((~sep).sum())} not")
    order = np.argsort(q, kind="stable")
    qs, ss = q[order], sep[order]
    # cut c: the c lowest states are called separated (c = 0: never stop; c = N: always)
    tpr = np.r_[0, np.cumsum(ss)] / ss.sum()                  # separated states called so
    tnr = 1 - np.r_[0, np.cumsum(~ss)] / (~ss).sum()          # others left to push
    cuts = np.flatnonzero(np.r_[True, qs[1:] > qs[:-1], True])    # between distinct values
    balanced = (tpr[cuts] + tnr[cuts]) / 2
    c = int(cuts[int(np.argmax(balanced))])
    t = (qs[0] - 1e-6 if c == 0 else qs[-1] + 1e-6 if c == len(qs)
         else (qs[c - 1] + qs[c]) / 2)
    return {"threshold": float(t), "balanced_accuracy": float((tpr[c] + tnr[c]) / 2),
            "separated_recall": float(tpr[c]), "unseparated_recall": float(tnr[c]), "states": len(q), "separated_states": int(sep.sum())}


def greedy_push_episode(env, policy, n: int, pushes_per_object: int = 2,
                        after_separation: int = 1):
    """The pushes of one greedy push episode from ``env``'s current scene of ``n`` objects, as
    (separated before the push, action, step result): at most ``pushes_per_object`` * n pushes,
    ``after_separation`` pushes past separation, ending early at an empty push mask or the
    environment's end. While a tuple is in hand, ``policy.last_q_max`` (and for a
    :class:`policy.baselines.DQNPolicy`, ``last_q_action``) describe the state it pushed in."""
    pushes = after = 0
    while pushes < pushes_per_object * n and not env.done:
        separated = env.separated()
        if separated:
            if after >= after_separation:
                return
            after += 1
        action = policy.select(env.observation, PUSH)
        if action is None:            # an empty push mask
            return
        yield separated, action, env.step(action)
        pushes += 1


def stop_samples(env, policy, seed: int, scenes: int, objects: tuple[int, int],
                 pushes_per_object: int = 2, after_separation: int = 1):
    """(q, separated) of every state before a push of greedy push episodes on ``scenes`` scenes
    (indices :data:`STOP_SCENES` + k, n drawn per scene from ``objects``), for at most
    ``pushes_per_object`` * n pushes and ``after_separation`` pushes past separation
    (:func:`greedy_push_episode`).

    ``policy`` is a :class:`policy.baselines.DQNPolicy` built without its stop
    (``stop=False``), so that only an empty push mask ends a push phase early."""
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(STOP_SCENES,)))
    q, separated = [], []
    for k in range(scenes):
        n = int(rng.integers(objects[0], objects[1] + 1))
        env.reset(seed, n, STOP_SCENES + k)
        policy.reset(np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(n, k))))
        for sep, _, _ in greedy_push_episode(env, policy, n, pushes_per_object, after_separation):
            q.append(policy.last_q_max)
            separated.append(sep)
    return np.array(q), np.array(separated, bool)


def plot_fit(q: np.ndarray, separated: np.ndarray, fit: dict, path: Path) -> None:
    """Histograms of q(s) for separated and unseparated states, and the fitted threshold."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from chid.files import atomic_path

    fig, ax = plt.subplots(figsize=(5.5, 3.5))
    bins = np.linspace(q.min(), q.max(), 31)
    ax.hist(q[~separated], bins, alpha=0.6, label=f"not separated ({int((~separated).sum())})")
    ax.hist(q[separated], bins, alpha=0.6, label=f"separated ({int(separated.sum())})")
    ax.axvline(fit["threshold"], color="k", ls="--",
               label=f"stop below {fit['threshold']:.3f} (balanced acc. "
                     f"{fit['balanced_accuracy']:.2f})")
    ax.set_xlabel("largest masked push Q before a push")
    ax.set_ylabel("states")
    ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


def calibrate(checkpoint, out, scenes: int = 30, png=None, seed: int | None = None,
              command: str = "", push_net=None) -> dict:
    """Fit the stop threshold of ``checkpoint``'s Action-PNet (module docstring) and write the
    checkpoint with it to ``out``; returns the fit. ``push_net``: take Action-PNet from this
    other checkpoint of the same run instead (e.g. the push phase's last checkpoint, when the
    run's later ones push worse on held-out scenes); the fit records which."""
    from chid.catalogue import load_catalogue
    from chid.sim import Simulation
    from policy.baselines import DQNPolicy
    from policy.checkpoint import KINDS, load_nets, read_checkpoint, save_checkpoint
    from policy.env import EnvConfig, PushGraspEnv
    from policy.rewards import make_push_reward

    config, nets = load_nets(checkpoint)
    source = None
    if push_net is not None:
        other, other_nets = load_nets(push_net)
        if other != config:
            raise ValueError(f"--push-net {push_net} is not a checkpoint of the run of {checkpoint} "
                             f"(its config differs)")
        nets = {**nets, PUSH: other_nets[PUSH]}
        source = {"checkpoint": Path(push_net).name,
                  "step": read_checkpoint(push_net).get("run", {}).get("step")}
    seed = config.seed if seed is None else seed
    env_config = EnvConfig(split="train", difficulty="difficult",
                           max_actions=config.objects[1] * config.pushes_per_object + 2)
    sim = Simulation()
    try:
        env = PushGraspEnv(sim, load_catalogue(env_config.catalogue), env_config,
                           make_push_reward("ground_truth"))    # the reward plays no part here
        policy = DQNPolicy(env_config, sim.workspace, nets=nets, config=config, stop=False)
        q, separated = stop_samples(env, policy, seed, scenes, config.objects,
                                    config.pushes_per_object, config.after_separation)
    finally:
        sim.close()
    fit = {**fit_threshold(q, separated), "scenes": scenes, "seed": seed, "command": command,
           "push_net": source}
    dqn = dataclasses.replace(config.preset.dqn, stop_q=fit["threshold"])
    config = dataclasses.replace(config, preset=dataclasses.replace(config.preset, dqn=dqn))
    save_checkpoint(out, config, {k: nets[k] for k in KINDS}, stop_fit=fit)
    if png is not None:
        plot_fit(q, separated, fit, Path(png))
    return fit


def main(argv=None) -> int:
    from chid.cli import OneLineParser, fail, usage_error

    prog = "python -m policy.stop"
    p = OneLineParser(prog=prog, description="Fit Action-PNet's stop threshold on held-out "
                                             "training scenes and write the checkpoint with it.")
    p.add_argument("--checkpoint", required=True, help="policy-train checkpoint (best.pt)")
    p.add_argument("--out", required=True, help="the checkpoint with the fitted stop_q")
    p.add_argument("--scenes", type=int, default=30, help="greedy push episodes (default 30)")
    p.add_argument("--png", help="histogram of the fit (default: OUT with .png)")
    p.add_argument("--push-net", metavar="CHECKPOINT",
                   help="take Action-PNet from this checkpoint of the same run")
    args = p.parse_args(argv)
    if args.scenes < 1:
        return usage_error(prog, f"--scenes must be at least 1, got {args.scenes}")
    out = Path(args.out)
    if out.exists():
        return fail(prog, f"--out {out} exists; choose a new file name")
    try:
        fit = calibrate(args.checkpoint, out, args.scenes, args.png or out.with_suffix(".png"),
                        command=f"{prog} {shlex.join(sys.argv[1:] if argv is None else argv)}",
                        push_net=args.push_net)
    except (OSError, ValueError) as e:        # CheckpointError is a ValueError
        return fail(prog, str(e))
    print(f"stop below q = {fit['threshold']:.4f}: balanced accuracy "
          f"{fit['balanced_accuracy']:.3f} on {fit['states']} states of {fit['scenes']} scenes; "
          f"{fit['separated_states']} of the {fit['scenes']} greedy episodes separated -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
