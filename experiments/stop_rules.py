"""Which reading of the learned stop carries to the test kinds, measured on full-budget episodes
of the ``policy-eval --seed S`` scenes (S = 1 by default: not the test split's seed 0).

A checkpoint whose stop reads SeparationNet (``policy-fit-stop --separation``) records how its
threshold was fitted (``stop_fit``: the held-out kinds, the seed, the scenes). This script
records those fit episodes again (the same scenes and pushes, so the one-view SeparationNet row
reproduces the checkpoint's threshold), and greedy push episodes of the policy on the
evaluation scenes of ``policy-eval --seed S`` (n = 3..8, test kinds, each for the whole budget
of 2n pushes, past separation too). Each rule is fitted on the fit episodes alone, as
``policy.learning.stop_fit`` fits one (the best success less 0.01 per push), and replayed on
the evaluation episodes (a replay of ``policy-eval``'s learned stop on them):

* Q: Action-PNet's Q of the chosen push below t (the paper's reading);
* p: SeparationNet's p(s) at least t (the checkpoint's stop, fitted again);
* p, 8 views: the mean p over the 8 flips and quarter turns of the maps;
* p or Q: stop when either says so; p and Q: only when both do (a threshold for each, the pair
  fitted jointly over a grid of Q thresholds);
* p's rise: logit p(s) - logit p(s_0) at least t, p against the episode's first state, so that
  a shift of p that a kind's shapes and palette give every state of its scenes cancels;
* p over the last W states: their mean p at least t (W = 2, 3: ``policy-fit-stop
  --separation-window W``), so that one state misread as separated does not end the phase.

``--save FILE.npz`` keeps every state's statistics (n, Q, separated, both p) and ``--load
FILE.npz`` reports from them again without recording (the same table).

Beside each rule: the evaluation episodes replayed at a threshold fitted on them (in-sample, an
upper bound of what the rule's statistic can give there), and the oracle stop. The study and its
numbers: docs/experiments/separation-stop.md.

    python experiments/stop_rules.py                                  # the shipped policy
    python experiments/stop_rules.py --checkpoint runs/dqn/contact.pt --seed 2
"""
import argparse
import time

import numpy as np
import torch

from chid.catalogue import load_catalogue
from chid.sim import Simulation
from policy.agents.learned import DQNPolicy
from policy.evaluation.protocol import policy_rng
from policy.stop_config import STOP_SCENES
from policy.learning.stop_episodes import StopEpisode, record_episode, stop_samples
from policy.learning.stop_fit import fit_threshold, stop_outcome
from policy.nets.checkpoint import load_nets, load_separation, read_checkpoint, shipped_checkpoint
from policy.nets.separation_net import separated_probability, windowed_mean
from policy.task.env import EnvConfig, PushGraspEnv
from policy.task.rewards import make_push_reward

NEVER, ALWAYS = -1.0, 2.0       # statistic values outside 1 - p's [0, 1]: stop at once / never


def with_statistic(episodes, values):
    """``episodes`` with their per-state statistic replaced by ``values`` (one array each), NaN
    (an empty push mask, which ends a push phase) kept."""
    return [e._replace(q=np.where(np.isnan(e.q), np.nan, v)) for e, v in zip(episodes, values)]


def combined(episodes, p, t_q, rule):
    """The statistic of "p or Q" / "p and Q" at Q threshold ``t_q``, on the 1 - p scale that
    :func:`policy.learning.stop_fit.fit_threshold` thresholds from below."""
    if rule == "or":
        return with_statistic(episodes, [np.where(e.q < t_q, NEVER, 1 - pe)
                                         for e, pe in zip(episodes, p)])
    return with_statistic(episodes, [np.where(e.q < t_q, 1 - pe, ALWAYS)
                                     for e, pe in zip(episodes, p)])


def fit_combined(episodes, p, ppo, rule, grid=40):
    """(t_q, fit) of the best pair over ``grid`` quantiles of the recorded Q."""
    q = np.concatenate([e.q for e in episodes])
    best = None
    for t_q in np.unique(np.nanquantile(q, np.linspace(0, 1, grid))):
        fit = fit_threshold(combined(episodes, p, t_q, rule), ppo)
        score = fit["success"] - fit["push_cost"] * fit["pushes_mean"]
        if best is None or score > best[0] + 1e-12:
            best = (score, float(t_q), fit)
    return best[1], best[2]


def rise(p):
    """logit p(s) - logit p(s_0) along one episode's states (p clipped to [1e-6, 1 - 1e-6])."""
    logit = np.log(np.clip(p, 1e-6, 1 - 1e-6)) - np.log1p(-np.clip(p, 1e-6, 1 - 1e-6))
    return logit - logit[0]


def outcome(episodes, t, ppo):
    """Separated episodes in all, per n, and mean pushes of ``episodes`` stopped below t."""
    res = [stop_outcome(e, t, ppo) for e in episodes]
    per_n = {}
    for e, (ok, _) in zip(episodes, res):
        per_n.setdefault(e.n, []).append(ok)
    return (sum(ok for ok, _ in res), {n: round(100 * np.mean(v)) for n, v in sorted(per_n.items())},
            np.mean([k for _, k in res]))


def record(args):
    """(fit episodes, evaluation episodes, {views: (fit p, evaluation p)}, header) recorded
    with ``args.checkpoint``'s nets (module docstring)."""
    checkpoint = args.checkpoint or shipped_checkpoint()
    config, nets = load_nets(checkpoint)
    separation = load_separation(checkpoint)
    if separation is None:
        raise SystemExit(f"{checkpoint}: its stop does not read SeparationNet")
    fit_record = read_checkpoint(checkpoint)["stop_fit"]
    ppo = config.pushes_per_object
    catalogue = load_catalogue()
    train_kinds = {k.name for k in catalogue.in_split("train")}
    held = set(fit_record.get("held_kinds") or [])
    fit_env_config = EnvConfig(split="train", difficulty="difficult",
                               max_actions=config.objects[1] * ppo + 2)
    eval_env_config = EnvConfig(max_actions=8 * ppo + 2)
    t0 = time.perf_counter()
    sim = Simulation()
    try:
        env = PushGraspEnv(sim, catalogue.without(train_kinds - held) if held else catalogue,
                           fit_env_config, make_push_reward("ground_truth"))  # no reward used
        policy = DQNPolicy(fit_env_config, sim.workspace, nets=nets, config=config, stop=False)
        fit_eps = stop_samples(env, policy, fit_record["seed"],
                               args.fit_scenes or fit_record["scenes"],
                               config.objects, ppo, first=STOP_SCENES, keep_maps=True,
                               progress="fit episodes")
        env = PushGraspEnv(sim, catalogue, eval_env_config, make_push_reward("ground_truth"))
        policy = DQNPolicy(eval_env_config, sim.workspace, nets=nets, config=config, stop=False)
        eval_eps = []
        for n in range(3, 9):
            for scene in range(args.scenes_per_n):
                obs = env.reset(args.seed, n, scene)
                policy.reset(policy_rng(args.seed, n, scene))
                eval_eps.append(record_episode(env, policy, n, obs, ppo, keep_maps=True))
            print(f"evaluation episodes, n = {n}: {time.perf_counter() - t0:.0f} s", flush=True)
    finally:
        sim.close()
    views = {v: [[separated_probability(separation.net, e.color, e.depth, views=v) for e in eps]
                 for eps in (fit_eps, eval_eps)] for v in (1, 8)}
    header = (f"checkpoint {checkpoint} (its stop: p >= {separation.stop_p:.4f}, window "
              f"{separation.window}); fit episodes: {len(fit_eps)}, kinds "
              f"{', '.join(sorted(held)) or 'all training'}; evaluation episodes: "
              f"{len(eval_eps)} (policy-eval --seed {args.seed}); recorded in "
              f"{time.perf_counter() - t0:.0f} s")
    return ([e._replace(color=None, depth=None) for e in fit_eps],
            [e._replace(color=None, depth=None) for e in eval_eps], views, header, ppo)


def save(path, fit_eps, eval_eps, views, header, ppo):
    parts = (("fit", fit_eps, views[1][0], views[8][0]), ("eval", eval_eps, views[1][1], views[8][1]))
    np.savez_compressed(path, header=header, ppo=ppo, **{
        f"{part}_{key}": np.concatenate(values) for part, eps, p1, p8 in parts
        for key, values in (("episode", [np.full(len(e.q), i) for i, e in enumerate(eps)]),
                            ("n", [np.full(len(e.q), e.n) for e in eps]),
                            ("q", [e.q for e in eps]), ("separated", [e.separated for e in eps]),
                            ("p", p1), ("p8", p8))})


def load(path):
    """What :func:`save` wrote, as :func:`record` returns it."""
    data = np.load(path, allow_pickle=False)
    out = {}
    for part in ("fit", "eval"):
        ep = data[f"{part}_episode"]
        cuts = np.flatnonzero(np.diff(ep)) + 1
        split = {k: np.split(data[f"{part}_{k}"], cuts) for k in ("n", "q", "separated", "p", "p8")}
        out[part] = ([StopEpisode(int(n[0]), q, s.astype(bool))
                      for n, q, s in zip(split["n"], split["q"], split["separated"])],
                     split["p"], split["p8"])
    views = {1: (out["fit"][1], out["eval"][1]), 8: (out["fit"][2], out["eval"][2])}
    return out["fit"][0], out["eval"][0], views, str(data["header"]), int(data["ppo"])


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", help="a checkpoint whose stop reads SeparationNet "
                                        "(default: the shipped policy)")
    p.add_argument("--seed", type=int, default=1, help="policy-eval's root seed of the scenes")
    p.add_argument("--scenes-per-n", type=int, default=25)
    p.add_argument("--fit-scenes", type=int, help="fit episodes (default: the checkpoint's)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--save", help="an .npz of every state's statistics")
    p.add_argument("--load", help="report from a --save file instead of recording")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    if args.load:
        fit_eps, eval_eps, views, header, ppo = load(args.load)
    else:
        fit_eps, eval_eps, views, header, ppo = record(args)
        if args.save:
            save(args.save, fit_eps, eval_eps, views, header, ppo)
    oracle = sum(bool(np.any(e.separated[:ppo * e.n + 1])) for e in eval_eps)
    print(f"{header}; oracle stop on the evaluation episodes: {oracle}")
    print("| rule | fitted | fit: success (oracle) | evaluation scenes separated | n = 3..8 (%) "
          "| mean pushes | in-sample on the evaluation scenes |")
    print("|---|---|---|---|---|---|---|")

    def report(name, rule, fit, eval_stat, in_sample):
        sep, per_n, pushes = outcome(eval_stat, fit["threshold"], ppo)
        best = outcome(eval_stat, fit_threshold(in_sample, ppo)["threshold"], ppo)[0]
        print(f"| {name} | {rule} | {fit['success']:.1%} ({fit['oracle_success']:.1%}) | "
              f"{sep} | {', '.join(str(v) for v in per_n.values())} | {pushes:.2f} | {best} |",
              flush=True)

    def p_rule(name, transform, rule, view=1):
        fit = fit_threshold(with_statistic(fit_eps, [transform(x) for x in views[view][0]]), ppo)
        stat = with_statistic(eval_eps, [transform(x) for x in views[view][1]])
        report(name, rule(fit["threshold"]), fit, stat, stat)

    q_fit = fit_threshold(fit_eps, ppo)
    report("Q", f"q < {q_fit['threshold']:.4f}", q_fit, eval_eps, eval_eps)
    p_rule("p", lambda x: 1 - x, lambda t: f"p >= {1 - t:.4f}")
    p_rule("p, 8 views", lambda x: 1 - x, lambda t: f"p >= {1 - t:.4f}", view=8)
    p_rule("p's rise", lambda x: -rise(x), lambda t: f"logit p - logit p(s_0) >= {-t:.3f}")
    for w in (2, 3):
        p_rule(f"p over the last {w} states", lambda x, w=w: 1 - windowed_mean(x, w),
               lambda t: f"mean p >= {1 - t:.4f}")
    for rule in ("or", "and"):
        t_q, fit = fit_combined(fit_eps, views[1][0], ppo, rule)
        stat = combined(eval_eps, views[1][1], t_q, rule)
        report(f"p {rule} Q", f"p >= {1 - fit['threshold']:.4f} {rule} q < {t_q:.4f}", fit,
               stat, stat)


if __name__ == "__main__":
    main()
