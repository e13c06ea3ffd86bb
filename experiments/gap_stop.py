"""A stop that reads the gaps between objects (:mod:`policy.task.gaps`) against the shipped
SeparationNet stop and the simulator's, on greedy push episodes of the shipped push net; the
study and its numbers: docs/experiments/gap-stop.md.

Four sets of scenes, each played by the shipped push net greedily with no stop for the whole
budget of 2n pushes (past separation too; :func:`policy.learning.stop_episodes.record_episode`,
the policy reset as ``policy-eval`` resets it), n = 3..8:

* choose-train: ``--choose-seed`` (5), difficult scenes of the training kinds and 30 randomised
  ones (:func:`chid.catalogue.with_random_kinds`);
* choose-test: the same seed's scenes of the test kinds (``policy-eval --seed 5``'s first
  scenes). The reader's thresholds are chosen on these two sets together, and on nothing else;
* fresh: ``--fresh-seed`` (6), the test kinds, ``policy-eval --seed 6``'s scenes: held out from
  the choice;
* protocol: the test split, ``policy-eval``'s seed 0 scenes (the final check).

At every state it keeps the simulator's truth (S, S = 1 with nothing pushed out, whether an
object was pushed out), the chosen push's Q (NaN at an empty push mask, which ends the push
phase), SeparationNet's p(s) as the shipped stop reads it, and the gap reader's smallest gap and
region count for each reader setting of a grid (colour angle x height step). ``--save
FILE.npz`` keeps them (read without pickle) and ``--load FILE.npz`` replays them again without
simulating.

Replay: a rule stops at the first state it calls separated (or at an empty push mask); the
episode succeeds when that state is separated with nothing pushed out, within 2n pushes
(:func:`policy.learning.stop_fit.stop_outcome`, ``policy-eval``'s separation success). Rules:
the oracle (the simulator's S = 1), SeparationNet (its mean p over the last ``window`` states at
least the checkpoint's ``stop_p``), the gap reader (every region's gap at least the clearance),
and both / either of the last two. The reader's colour angle, height step and clearance are
the ones with the best success less 0.01 per push on the two choose sets
(:data:`policy.learning.stop_fit.PUSH_COST`, as ``policy-fit-stop`` fits a threshold).

    OMP_NUM_THREADS=1 python experiments/gap_stop.py --save runs/gap-stop/records.npz \\
        --png docs/figures/gap-stop.png
    python experiments/gap_stop.py --load runs/gap-stop/records.npz
"""
import argparse
import itertools
import json
import math
import time

import numpy as np
import torch

from chid.catalogue import load_catalogue, with_random_kinds
from chid.sim import Simulation
from policy.agents.learned import DQNPolicy
from policy.evaluation.protocol import policy_rng
from policy.learning.stop_episodes import StopEpisode, record_episode
from policy.learning.stop_fit import PUSH_COST, stop_outcome
from policy.nets.checkpoint import load_nets, load_separation, shipped_checkpoint
from policy.nets.separation_net import separated_probability, windowed_mean
from policy.task.env import EnvConfig, PushGraspEnv
from policy.task.gaps import GapConfig, read_gaps
from policy.task.rewards import make_push_reward

SETS = ("choose-train", "choose-test", "fresh", "protocol")
CHOOSE = ("choose-train", "choose-test")
CHROMA_DEG = (1.0, 2.0, 3.0, 5.0)          # the reader's colour angles on the grid
STEP_M = (0.01, 0.02, 0.03, 0.05, 1.0)     # ... and height steps (1 m: no height split)
CLEARANCES = tuple(np.round(np.arange(0.014, 0.0301, 0.0005), 4))   # m, the candidates
RULES = ("oracle", "SeparationNet", "gaps", "both", "either")
# policy-eval's counts on the protocol's scenes for the shipped policy (docs/policy.md, The
# shipped policy): the replay of the oracle and the SeparationNet rows should give them again.
DOCUMENTED = {"oracle": 118, "SeparationNet": 82}


class Watched:
    """``env`` keeping the observation after each of its steps in ``observations`` (the
    first: ``first``), so that a recorded episode keeps S, push-outs and the maps of every state."""

    def __init__(self, env, first):
        self.env, self.observations = env, [first]

    def step(self, action):
        result = self.env.step(action)
        self.observations.append(result.observation)
        return result

    def __getattr__(self, name):
        return getattr(self.env, name)


def grid():
    """The reader settings (chroma_deg, step_m) every state is read with."""
    return list(itertools.product(CHROMA_DEG, STEP_M))


def record_set(name, seed, split, random_kinds, per_n, objects, sim, nets, config, separation,
               t0):
    """Per-state columns (a dict of arrays) of the greedy episodes of one set (module
    docstring): ``per_n`` scenes per n in ``objects``."""
    ppo = config.pushes_per_object
    catalogue = with_random_kinds(load_catalogue(), random_kinds, seed, split)
    env_config = EnvConfig(split=split, max_actions=objects[1] * ppo + 2)
    env = PushGraspEnv(sim, catalogue, env_config, make_push_reward("ground_truth"))
    policy = DQNPolicy(env_config, sim.workspace, nets=nets, config=config, stop=False)
    settings = [GapConfig(chroma_deg=c, step_m=s) for c, s in grid()]
    rows, read_s, reads = [], 0.0, 0
    for n in range(objects[0], objects[1] + 1):
        for scene in range(per_n):
            first = env.reset(seed, n, scene)
            policy.reset(policy_rng(seed, n, scene))
            watched = Watched(env, first)
            episode = record_episode(watched, policy, n, first, ppo)
            obs = watched.observations
            assert len(obs) == len(episode.q), (len(obs), len(episode.q))
            p = separated_probability(separation.net, np.stack([o.color for o in obs]),
                                      np.stack([o.depth for o in obs]))
            gaps = np.zeros((len(obs), len(settings)), np.float32)
            regions = np.zeros((len(obs), len(settings)), np.int16)
            t_read = time.perf_counter()
            for i, o in enumerate(obs):
                for j, setting in enumerate(settings):
                    reading = read_gaps(o.color, o.depth, setting, sim.workspace)
                    gaps[i, j] = min(reading.min_gap, setting.cap)
                    regions[i, j] = len(reading.gaps)
            read_s += time.perf_counter() - t_read
            reads += len(obs) * len(settings)
            rows.append({"n": np.full(len(obs), n), "scene": np.full(len(obs), scene),
                         "state": np.arange(len(obs)), "q": episode.q,
                         "separated": episode.separated,
                         "score": np.array([o.score for o in obs]),
                         "out": np.array([o.out for o in obs]),
                         "objects": np.array([o.num_objects for o in obs]),
                         "p": p, "gap": gaps, "regions": regions})
        print(f"{name}: n = {n}, {per_n} episodes, {time.perf_counter() - t0:.0f} s "
              f"({1e3 * read_s / max(reads, 1):.1f} ms per reading)", flush=True)
    columns = {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}
    columns["episode"] = np.concatenate([np.full(len(r["n"]), i) for i, r in enumerate(rows)])
    return columns, 1e3 * read_s / max(reads, 1)


def record(args):
    """(columns per set, header) recorded with the shipped nets (module docstring)."""
    checkpoint = args.checkpoint or shipped_checkpoint()
    config, nets = load_nets(checkpoint)
    separation = load_separation(checkpoint)
    if separation is None:
        raise SystemExit(f"{checkpoint}: its stop does not read SeparationNet")
    plan = {"choose-train": (args.choose_seed, "train", args.random_kinds, args.per_n[0]),
            "choose-test": (args.choose_seed, "test", 0, args.per_n[1]),
            "fresh": (args.fresh_seed, "test", 0, args.per_n[2]),
            "protocol": (0, "test", 0, args.per_n[3])}
    t0 = time.perf_counter()
    sim = Simulation()
    data, ms = {}, {}
    try:
        for name in SETS:
            seed, split, kinds, per_n = plan[name]
            if per_n:
                data[name], ms[name] = record_set(name, seed, split, kinds, per_n, args.objects,
                                                  sim, nets, config, separation, t0)
    finally:
        sim.close()
    header = {"checkpoint": str(checkpoint), "stop_p": float(separation.stop_p),
              "window": int(separation.window), "pushes_per_object": config.pushes_per_object,
              "objects": list(args.objects),
              "sets": {k: dict(zip(("seed", "split", "random_kinds", "scenes_per_n"), v))
                       for k, v in plan.items() if k in data},
              "grid": [list(g) for g in grid()], "ms_per_reading": ms,
              "recorded_s": round(time.perf_counter() - t0, 1)}
    return data, header


def save(path, data, header):
    np.savez_compressed(path, header=json.dumps(header),
                        **{f"{s}_{k}": v for s, cols in data.items() for k, v in cols.items()})


def load(path):
    with np.load(path, allow_pickle=False) as f:
        header = json.loads(str(f["header"]))
        data = {s: {k.split("_", 1)[1]: f[k] for k in f.files if k.startswith(s + "_")}
                for s in SETS}
    return {s: cols for s, cols in data.items() if cols}, header


# --- replay ---------------------------------------------------------------------------------

def episodes(cols):
    """The per-state columns cut into episodes: a list of dicts of arrays."""
    cuts = np.flatnonzero(np.diff(cols["episode"])) + 1
    keys = [k for k in cols if k != "episode"]
    split = {k: np.split(cols[k], cuts) for k in keys}
    return [{k: split[k][i] for k in keys} for i in range(len(cuts) + 1)]


def calls(ep, rule, header, reader):
    """(P + 1,) bool: the states of episode ``ep`` that ``rule`` calls separated; ``reader``:
    (grid index, clearance m) of the gap reader."""
    j, clearance = reader
    net = windowed_mean(ep["p"], header["window"]) >= header["stop_p"]
    gaps = ep["gap"][:, j] >= clearance - 1e-9
    return {"oracle": ep["separated"], "SeparationNet": net, "gaps": gaps,
            "both": net & gaps, "either": net | gaps}[rule]


def outcome(ep, said, ppo):
    """(success, pushes) of one episode stopped at the first state in ``said``."""
    stat = np.where(np.isnan(ep["q"]), np.nan, np.where(said, 0.0, 1.0))
    return stop_outcome(StopEpisode(int(ep["n"][0]), stat, ep["separated"]), 0.5, ppo)


def successes(eps, rule, header, reader):
    """{n: (separated episodes, episodes, mean pushes)} of ``eps`` replayed under ``rule``."""
    out = {}
    for ep in eps:
        ok, pushes = outcome(ep, calls(ep, rule, header, reader), header["pushes_per_object"])
        s = out.setdefault(int(ep["n"][0]), [0, 0, 0.0])
        s[0] += ok
        s[1] += 1
        s[2] += pushes
    return {n: (a, b, c / b) for n, (a, b, c) in sorted(out.items())}


def choose_reader(eps, header):
    """The (grid index, clearance) with the best success less PUSH_COST per push on ``eps``;
    of ties the one nearest chid's 2 cm, a 2 degree angle and a 1 cm step."""
    ppo = header["pushes_per_object"]
    candidates = sorted(((j, c) for j in range(len(header["grid"])) for c in CLEARANCES),
                        key=lambda jc: (abs(jc[1] - 0.02), abs(header["grid"][jc[0]][0] - 2.0),
                                        abs(math.log(header["grid"][jc[0]][1] / 0.01))))
    best, best_score = None, -np.inf
    for reader in candidates:
        res = [outcome(ep, calls(ep, "gaps", header, reader), ppo) for ep in eps]
        score = np.mean([ok for ok, _ in res]) - PUSH_COST * np.mean([k for _, k in res])
        if score > best_score + 1e-12:
            best, best_score = reader, score
    return best


def precision_recall(eps, rule, header, reader):
    """{n: (precision, recall, states)} of ``rule``'s "separated" over the states before any
    push-out (after one, the episode has failed whatever the stop says)."""
    out = {}
    for ep in eps:
        keep = ~ep["out"]
        said, truth = calls(ep, rule, header, reader)[keep], ep["separated"][keep]
        s = out.setdefault(int(ep["n"][0]), np.zeros(3, int))
        s += [np.sum(said & truth), np.sum(said & ~truth), np.sum(~said & truth)]
    return {n: (tp / (tp + fp) if tp + fp else float("nan"),
                tp / (tp + fn) if tp + fn else float("nan"), tp + fn)
            for n, (tp, fp, fn) in sorted(out.items())}


def segmentation(eps, reader):
    """{n: (states read with fewer regions than objects, with more, states)}, before any
    push-out, at the reader's setting."""
    out = {}
    for ep in eps:
        keep = ~ep["out"]
        regions, objects = ep["regions"][keep, reader[0]], ep["objects"][keep]
        s = out.setdefault(int(ep["n"][0]), np.zeros(3, int))
        s += [np.sum(regions < objects), np.sum(regions > objects), keep.sum()]
    return dict(sorted(out.items()))


def report(data, header, png=None):
    sets = {s: episodes(cols) for s, cols in data.items()}
    chosen_on = [ep for s in CHOOSE for ep in sets.get(s, [])]
    if not chosen_on:
        raise SystemExit("no choose set recorded: nothing to choose the reader's thresholds on")
    reader = choose_reader(chosen_on, header)
    chroma, step = header["grid"][reader[0]]
    print(f"checkpoint {header['checkpoint']} (SeparationNet stop: mean p over the last "
          f"{header['window']} states >= {header['stop_p']:.4f}); recorded in "
          f"{header['recorded_s']:.0f} s; one reading "
          + ", ".join(f"{v:.1f} ms ({k})" for k, v in header["ms_per_reading"].items()))
    for s, spec in header["sets"].items():
        print(f"{s}: seed {spec['seed']}, {spec['split']} kinds"
              f"{' and %d randomised' % spec['random_kinds'] if spec['random_kinds'] else ''}, "
              f"{spec['scenes_per_n']} scenes per n, {len(sets[s])} episodes, "
              f"{len(data[s]['n'])} states")
    step_text = "no height split" if step >= 1.0 else f"height step {100 * step:g} cm"
    print(f"\nchosen on the choose sets ({len(chosen_on)} episodes): colour angle {chroma:g} "
          f"deg, {step_text}, clearance {100 * reader[1]:.2f} cm")
    ns = sorted({int(n) for cols in data.values() for n in np.unique(cols["n"])})
    per_set = {}
    for s, eps in sets.items():
        print(f"\n### {s}: separation success (scenes separated within 2n pushes, no push-out)\n")
        print("| stop | " + " | ".join(f"n = {n}" for n in ns) + " | all | mean pushes |")
        print("|---" * (len(ns) + 3) + "|")
        per_set[s] = {}
        for rule in RULES:
            res = successes(eps, rule, header, reader)
            per_set[s][rule] = res
            total = sum(a for a, _, _ in res.values()), sum(b for _, b, _ in res.values())
            pushes = sum(c * b for _, b, c in res.values()) / total[1]
            print(f"| {rule} | " + " | ".join(f"{res[n][0]}/{res[n][1]}" if n in res else "-"
                                             for n in ns)
                  + f" | {total[0]}/{total[1]} | {pushes:.2f} |")
        print(f"\n### {s}: precision / recall of \"separated\" over the states before any "
              f"push-out\n")
        print("| stop | " + " | ".join(f"n = {n}" for n in ns) + " |")
        print("|---" * (len(ns) + 1) + "|")
        for rule in RULES[1:]:
            pr = precision_recall(eps, rule, header, reader)
            print(f"| {rule} | " + " | ".join(f"{pr[n][0]:.2f} / {pr[n][1]:.2f}" if n in pr
                                             else "-" for n in ns) + " |")
        seg = segmentation(eps, reader)
        separated = {n: precision_recall(eps, "gaps", header, reader)[n][2] for n in seg}
        print("| states (separated); the reader's regions fewer / more than the objects | "
              + " | ".join(f"{seg[n][2]} ({separated[n]}); {seg[n][0]} / {seg[n][1]}"
                           if n in seg else "-" for n in ns) + " |")
    sensitivity(sets, chosen_on, header, reader)
    if "protocol" in per_set and header["sets"]["protocol"]["scenes_per_n"] == 25:
        for rule, count in DOCUMENTED.items():
            got = sum(a for a, _, _ in per_set["protocol"][rule].values())
            print(f"\nreplayed {rule} stop on the protocol's scenes: {got} of 150 "
                  f"(policy-eval: {count})")
    if png:
        plot(per_set, ns, png, f"gap reader: {chroma:g} deg, {step_text}, "
                               f"{100 * reader[1]:.2f} cm (chosen on the choose sets)")
        print(f"\nplot -> {png}")


def sensitivity(sets, chosen_on, header, reader):
    """The separated episodes of the choose sets and of the held-out fresh set for each reader
    setting at the chosen clearance, and for the chosen setting at other clearances."""
    held = sets.get("fresh", [])

    def row(r):
        ok = [sum(outcome(ep, calls(ep, "gaps", header, r), header["pushes_per_object"])[0]
                  for ep in eps) for eps in (chosen_on, held)]
        return f"{ok[0]}/{len(chosen_on)} | {ok[1]}/{len(held)}"

    print("\n### the reader's settings: separated episodes, choose sets | fresh set\n")
    print("| colour angle (deg) | height step | at the chosen clearance |")
    print("|---|---|---|")
    for j, (chroma, step) in enumerate(header["grid"]):
        print(f"| {chroma:g} | {'none' if step >= 1.0 else f'{100 * step:g} cm'} | "
              f"{row((j, reader[1]))} |")
    print("\n| clearance (cm), the chosen angle and step | choose sets | fresh set |")
    print("|---|---|---|")
    for c in np.round(np.arange(0.015, 0.0251, 0.0005), 4):
        print(f"| {100 * c:.2f} | {row((reader[0], c))} |")


def plot(per_set, ns, png, title):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = 2 if len(per_set) > 2 else len(per_set)
    rows = math.ceil(len(per_set) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.4 * rows), sharey=True,
                             squeeze=False)
    styles = {"oracle": ("k", "--"), "SeparationNet": ("tab:blue", "-"),
              "gaps": ("tab:red", "-"), "both": ("tab:purple", ":"),
              "either": ("tab:green", ":")}
    for ax, (s, rules) in zip(axes.flat, per_set.items()):
        for rule, res in rules.items():
            x = [n for n in ns if n in res]
            ax.plot(x, [100 * res[n][0] / res[n][1] for n in x], marker="o", ms=3,
                    color=styles[rule][0], ls=styles[rule][1],
                    zorder=3 if rule == "oracle" else 2,        # dashed, over the rule it equals
                    label=f"{rule} ({sum(v[0] for v in res.values())} of "
                          f"{sum(v[1] for v in res.values())})")
        ax.set_title(s)
        ax.set_xlabel("n objects")
        ax.set_ylim(0, 102)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower left")
    for ax in axes[:, 0]:
        ax.set_ylabel("separated within 2n pushes (%)")
    for ax in axes.flat[len(per_set):]:
        ax.set_visible(False)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", help="a checkpoint whose stop reads SeparationNet "
                                        "(default: the shipped policy)")
    p.add_argument("--choose-seed", type=int, default=5)
    p.add_argument("--fresh-seed", type=int, default=6)
    p.add_argument("--random-kinds", type=int, default=30,
                   help="randomised kinds beside the training kinds in choose-train")
    p.add_argument("--per-n", type=int, nargs=4, default=(6, 6, 13, 25),
                   metavar=("CHOOSE_TRAIN", "CHOOSE_TEST", "FRESH", "PROTOCOL"),
                   help="scenes per n of each set (0: not recorded)")
    p.add_argument("--objects", type=int, nargs=2, default=(3, 8), metavar=("MIN", "MAX"))
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--save", help="an .npz of every state's records")
    p.add_argument("--load", help="report from a --save file instead of recording")
    p.add_argument("--png", help="a plot of the separation success per n of each stop")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    if args.load:
        data, header = load(args.load)
    else:
        data, header = record(args)
        if args.save:
            save(args.save, data, header)
    report(data, header, args.png)


if __name__ == "__main__":
    main()
