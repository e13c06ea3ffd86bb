"""The learned switch from pushing to grasping: the stop's threshold, fitted to a trained
checkpoint (paper section III-A; ``policy-fit-stop``, :mod:`policy.cli.fit_stop`).

The paper: "the pushing state-action value decreases to a low level when the objects are
already separated", and the policy stops pushing below a threshold; it gives no level. A fixed
level does not carry from one trained net to another (the largest of some 10^5 masked Q values
sits well above their mean), so the level is fitted to the trained net, on training scenes only:

1. play greedy push episodes with no stop on held-out difficult training scenes, n in [3, 6]
   (:data:`policy.stop_config.STOP_SCENES` on: neither policy-train's episodes nor its held-out
   evaluation), for the whole budget of 2n pushes (past separation too), recording in every
   state s before a push and after the last one q(s), the Q of the push that eq. (2) chooses
   there (the masked argmax of Q x pi_NMS), and whether s is separated with nothing pushed out
   (:mod:`policy.learning.stop_episodes`);
2. replay the recorded episodes under each threshold t: an episode stops at its first state with
   q(s) < t (or at its end), and succeeds when the scene is separated there, within 2n pushes,
   as ``policy-eval`` counts it. t is the one with the best success less 0.01 per push
   (:data:`PUSH_COST`, the weight ``policy-train``'s checkpoint score gives a push).

The criterion is the episode's, not the state's: a stop in any of the unseparated states before
separation loses the episode, a late stop costs a push. And q(s) is the chosen push's Q, not the
largest masked one: on held-out training scenes it stops the shipped policy in a separated state
more often (docs/experiments/separation-stop.md, "Fitting the Q threshold by episodes").

:func:`calibrate` writes a copy of the checkpoint with the fitted stop, whose ``stop_fit``
entry records the fit, and a PNG of the statistic by class and of the success against t.
:class:`policy.stop_config.StopFitConfig` says how, its defaults the shipped policy's stop: the
statistic is 1 - p(s), p(s) SeparationNet's probability that s is separated
(:mod:`policy.learning.separation_fit`, not in the paper), averaged over the push phase's last
3 states; the net is trained first on the policy's greedy push episodes of other held-out
scenes without every third training kind (and with 30 randomised kinds), and the threshold
fitted on scenes of those held-out kinds alone, as the test split's kinds are unseen. The copy
carries net and threshold in its ``separation_net`` entry (``stop_p`` = 1 - t); ``stop_q``
stays as it was. With ``stop="q"`` the statistic is q(s) and the copy carries t as
``DQNConfig.stop_q``. Each way to fit (:attr:`~policy.stop_config.StopFitConfig.mode`) is one
function below.

An interrupted fit resumes: every finished greedy episode is kept in the parts folder, and so
is every trained SeparationNet (which lets go of its training episodes there); the same fit
resumed plays only the missing episodes and trains only the missing nets. Episodes do not
depend on each other, so the fit equals an uninterrupted one's.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from chid.files import atomic_path
from policy.stop_config import STOP_SCENES, StopFitConfig
from policy.learning.separation_fit import (held_out_kinds, separation_episodes,
                                            train_on_episodes)
from policy.learning.stop_episodes import StopEpisode, stop_samples
from policy.task.actions import PUSH

# success given up for one push fewer (the weight policy.learning.trainer's best score gives it)
PUSH_COST = 0.01


def stop_outcome(episode: StopEpisode, t: float, pushes_per_object: int = 2) -> tuple[bool, int]:
    """(success, pushes) of ``episode`` replayed with the stop "q(s) < t": the push phase ends
    at its first state below t (or with an empty push mask), and succeeds when that state is
    separated within ``pushes_per_object`` * n pushes. An episode that never stops fails: it
    ended in a push-out, or ``policy-eval`` would push on past the budget."""
    q = np.asarray(episode.q, float)
    stops = np.flatnonzero(np.isnan(q) | (q < t))
    if not stops.size:
        return False, len(q) - 1
    i = int(stops[0])
    return bool(episode.separated[i]) and i <= pushes_per_object * episode.n, i


def fit_threshold(episodes: list[StopEpisode], pushes_per_object: int = 2,
                  push_cost: float = PUSH_COST) -> dict:
    """The threshold t whose replay of ``episodes`` (:func:`stop_outcome`) has the best share of
    successes less ``push_cost`` times the mean pushes; candidates are the midpoints between
    the distinct recorded q values and one below (never stop) and one above them all (never
    push); of tied candidates the lowest. Returns t, the success share and mean pushes there,
    the oracle's share (stopping at the first separated state within the budget), and at t the
    state-level recall of both classes."""
    if not episodes:
        raise ValueError("need at least one episode to fit the stop")
    all_q = np.concatenate([np.asarray(e.q, float) for e in episodes])
    all_sep = np.concatenate([np.asarray(e.separated, bool) for e in episodes])
    qs = np.unique(all_q[~np.isnan(all_q)])
    candidates = (np.r_[qs[0] - 1e-6, (qs[1:] + qs[:-1]) / 2, qs[-1] + 1e-6] if qs.size
                  else np.zeros(1))
    best, best_score = None, -np.inf
    for t in candidates:
        outcomes = [stop_outcome(e, t, pushes_per_object) for e in episodes]
        success = float(np.mean([s for s, _ in outcomes]))
        pushes = float(np.mean([p for _, p in outcomes]))
        if success - push_cost * pushes > best_score + 1e-12:
            best, best_score = (float(t),), success - push_cost * pushes
    return {"threshold": best[0], **replayed(episodes, best[0], pushes_per_object),
            "states": int(len(all_q)), "separated_states": int(all_sep.sum()),
            "episodes": len(episodes), "push_cost": push_cost}


def replayed(episodes: list[StopEpisode], t: float, pushes_per_object: int = 2) -> dict:
    """``episodes`` replayed with the stop "q(s) < t" (:func:`stop_outcome`): the success share
    and mean pushes, the oracle's share (stopping at the first separated state within the
    budget), and the state-level recall of both classes at t (None for a class with no state)."""
    outcomes = [stop_outcome(e, t, pushes_per_object) for e in episodes]
    oracle = [bool(np.any(np.asarray(e.separated, bool)[:pushes_per_object * e.n + 1]))
              for e in episodes]
    all_q = np.concatenate([np.asarray(e.q, float) for e in episodes])
    all_sep = np.concatenate([np.asarray(e.separated, bool) for e in episodes])
    known = ~np.isnan(all_q)
    sep, unsep = known & all_sep, known & ~all_sep
    return {"success": float(np.mean([s for s, _ in outcomes])),
            "pushes_mean": float(np.mean([p for _, p in outcomes])),
            "oracle_success": float(np.mean(oracle)),
            "separated_recall": float(np.mean(all_q[sep] < t)) if sep.any() else None,
            "unseparated_recall": float(np.mean(all_q[unsep] >= t)) if unsep.any() else None}


def stop_outcome_share(episodes: list[StopEpisode], t: float, pushes_per_object: int = 2) -> float:
    """The share of ``episodes`` that succeed when replayed with threshold ``t``."""
    return float(np.mean([stop_outcome(e, t, pushes_per_object)[0] for e in episodes]))


def plot_fit(episodes: list[StopEpisode], fit: dict, path: Path,
             pushes_per_object: int = 2, statistic: str = "Q of the chosen push") -> None:
    """Left, histograms of q(s) for separated and unseparated states with the fitted threshold;
    right, the replayed episodes' success share against the threshold, beside the oracle's."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    q = np.concatenate([e.q for e in episodes])
    separated = np.concatenate([e.separated for e in episodes])
    q, separated = q[~np.isnan(q)], separated[~np.isnan(q)]      # NaN: an empty push mask
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 3.6))
    bins = np.linspace(q.min(), q.max(), 31) if q.size else 10
    ax.hist(q[~separated], bins, alpha=0.6, label=f"not separated ({int((~separated).sum())})")
    ax.hist(q[separated], bins, alpha=0.6, label=f"separated ({int(separated.sum())})")
    ax.axvline(fit["threshold"], color="k", ls="--", label=f"stop below {fit['threshold']:.3f}")
    ax.set_xlabel(statistic)
    ax.set_ylabel("states")
    ax.legend(fontsize=8)
    ts = np.linspace(q.min() - 0.05, q.max() + 0.05, 121) if q.size else np.zeros(1)
    bx.plot(ts, [stop_outcome_share(episodes, t, pushes_per_object) for t in ts],
            label="success, stop below t")
    bx.axhline(fit["oracle_success"], color="g", ls=":", label="oracle stop")
    bx.axvline(fit["threshold"], color="k", ls="--",
               label=f"fit: {fit['success']:.0%}, {fit['pushes_mean']:.1f} pushes")
    bx.set_xlabel("threshold t")
    bx.set_ylabel(f"episodes separated within 2n (of {len(episodes)})")
    bx.set_ylim(0, 1)
    bx.legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


class FitScenes:
    """What one fit plays on: the simulator, the catalogue, the greedy policy without its stop,
    the checkpoint's run config (objects, pushes per object) and the fit's; the episodes it
    plays are kept in ``parts`` where given."""

    def __init__(self, sim, catalogue, env_config, policy, run, config: StopFitConfig,
                 seed: int, parts: Path | None):
        self.sim, self.catalogue, self.env_config, self.policy = sim, catalogue, env_config, policy
        self.run, self.config, self.seed, self.parts = run, config, seed, parts
        self.train_kinds = {k.name for k in catalogue.in_split("train")}

    def environment(self, kinds):
        """A difficult training environment on the catalogue ``kinds``; the reward plays no part."""
        from policy.task.env import PushGraspEnv
        from policy.task.rewards import make_push_reward

        return PushGraspEnv(self.sim, kinds, self.env_config, make_push_reward("ground_truth"))

    def threshold_episodes(self, kinds, first: int = STOP_SCENES, tag: str = "fit") -> list:
        """The ``config.scenes`` greedy push episodes the threshold is fitted to, on scenes of
        ``kinds`` from scene index ``first`` (maps kept for SeparationNet's stop)."""
        run = self.run
        return stop_samples(self.environment(kinds), self.policy, self.seed, self.config.scenes,
                            run.objects, run.pushes_per_object, first=first,
                            keep_maps=self.config.stop == "separation",
                            progress="stop fit's episodes", parts=self.parts, tag=tag)

    def group_episodes(self, f: int, group: list[str]) -> list:
        """:meth:`threshold_episodes` on scenes of the kinds ``group`` alone, the ``f``-th group
        of a fit (scene indices of its own)."""
        return self.threshold_episodes(self.catalogue.without(self.train_kinds - set(group)),
                                       STOP_SCENES + f * self.config.scenes, f"fit{f}")

    def separation_net(self, without: list[str], tag: str = "all"):
        """SeparationNet and its training record, trained on the greedy push episodes of scenes
        without the kinds ``without``, with ``config.random_kinds`` randomised ones."""
        from chid.catalogue import with_random_kinds

        kinds = with_random_kinds(self.catalogue.without(without), self.config.random_kinds,
                                  self.seed)
        return train_on_episodes(self.environment(kinds), self.policy, self.seed,
                                 self.config.separation_scenes, self.run.objects,
                                 self.run.pushes_per_object, self.config.net, self.parts, tag)


# --- one function per mode: (the episodes the threshold is fitted to, SeparationNet or None,
# the net's training record) ----------------------------------------------------------------

def fit_on_q(play: FitScenes):
    """The paper's stop: q(s) of the episodes on every training kind."""
    return play.threshold_episodes(play.catalogue), None, {}


def refit_kept_net(play: FitScenes, net, groups: list[list[str]], trained: dict):
    """The checkpoint's SeparationNet again, on the held-out kinds its fit recorded (``groups``:
    none or one)."""
    episodes = (play.group_episodes(0, groups[0]) if groups
                else play.threshold_episodes(play.catalogue))
    return separation_episodes(net, episodes, play.config.window), net, trained


def fit_on_all_kinds(play: FitScenes):
    """A new SeparationNet on every training kind, its threshold fitted on every kind."""
    net, trained = play.separation_net([])
    return separation_episodes(net, play.threshold_episodes(play.catalogue),
                               play.config.window), net, trained


def fit_on_held_kinds(play: FitScenes, group: list[str]):
    """A new SeparationNet without the kinds ``group``, its threshold fitted on scenes of those
    kinds alone: the threshold for kinds the net never saw."""
    net, trained = play.separation_net(group, "without0")
    return separation_episodes(net, play.group_episodes(0, group), play.config.window), net, trained


def fit_in_folds(play: FitScenes, groups: list[list[str]]):
    """Each group of kinds judged by a net trained without it, the threshold fitted on all
    groups' episodes together (so on every training kind); the net written is trained on every
    kind."""
    episodes = []
    for f, group in enumerate(groups):
        net, _ = play.separation_net(group, f"without{f}")
        episodes += separation_episodes(net, play.group_episodes(f, group), play.config.window)
    net, trained = play.separation_net([])
    return episodes, net, trained


def calibrate(checkpoint, out, config: StopFitConfig = StopFitConfig(), png=None,
              command: str = "", push_net=None, parts: Path | None = None) -> dict:
    """Fit the stop of ``checkpoint``'s Action-PNet as ``config`` says (module docstring) and
    write the checkpoint with it to ``out``; returns the fit, which the checkpoint records as
    ``stop_fit`` (with ``command``, the command line that ran it). ``push_net``: take
    Action-PNet from this other checkpoint of the same run instead (e.g. the push phase's last
    checkpoint, when the run's later ones push worse on held-out scenes); the fit records which.
    ``png``: where the plot of the fit goes. ``parts``: a folder
    (:func:`chid.files.resume_parts`) that keeps every finished episode and trained net, and
    from which a resumed fit takes them (:func:`policy.learning.stop_episodes.stop_samples`,
    :func:`policy.learning.separation_fit.train_on_episodes`).

    In the "held-kinds" mode (the default) the net trains on scenes without
    :func:`~policy.learning.separation_fit.held_out_kinds` (K) and the fit records those kinds;
    in "folds" it records the groups. A "refit" keeps ``checkpoint``'s SeparationNet and its
    held-out kinds, and records the fit it replaces as ``refit_of``; a checkpoint whose stop
    reads Q has no net to re-fit, and one fitted in folds no single net: both are a
    ValueError."""
    from chid.catalogue import load_catalogue
    from chid.sim import Simulation
    from policy.agents.learned import DQNPolicy
    from policy.nets.checkpoint import (KINDS, load_nets, load_separation, read_checkpoint,
                                        save_checkpoint)
    from policy.nets.separation_net import separation_net_state
    from policy.task.env import EnvConfig

    state = read_checkpoint(checkpoint)
    run, nets = load_nets(checkpoint, state=state)
    old = state.get("stop_fit") or {}     # the fit this one replaces, if any
    source = None
    if push_net is not None:
        other_state = read_checkpoint(push_net)
        other, other_nets = load_nets(push_net, state=other_state)
        if other != run:
            raise ValueError(f"--push-net {push_net} is not a checkpoint of the run of "
                             f"{checkpoint} (its config differs)")
        nets = {**nets, PUSH: other_nets[PUSH]}
        source = {"checkpoint": Path(push_net).name,
                  "step": other_state.get("run", {}).get("step")}
    seed = run.seed if config.seed is None else config.seed
    env_config = EnvConfig(split="train", difficulty="difficult",
                           max_actions=run.objects[1] * run.pushes_per_object + 2)
    catalogue = load_catalogue(env_config.catalogue)
    mode = config.mode
    groups = ([held_out_kinds(catalogue, config.held_kinds, f)
               for f in range(config.held_kinds if mode == "folds" else 1)]
              if mode in ("held-kinds", "folds") else [])
    kept, trained = None, {}
    if mode == "refit":
        kept = load_separation(checkpoint, state=state)
        if kept is None:
            raise ValueError(f"{checkpoint}: its stop does not read SeparationNet; nothing to "
                             f"re-fit")
        if old.get("folds"):
            raise ValueError(f"{checkpoint}: its threshold was fitted in folds, by several nets; "
                             f"it cannot be re-fitted with one")
        groups = [old["held_kinds"]] if old.get("held_kinds") else []
        trained = {k: v for k, v in state["separation_net"].items()
                   if k not in ("config", "weights", "stop_p", "window")}
    sim = Simulation()
    try:
        policy = DQNPolicy(env_config, sim.workspace, nets=nets, config=run, stop=False)
        play = FitScenes(sim, catalogue, env_config, policy, run, config, seed, parts)
        if mode == "q":
            episodes, net, trained = fit_on_q(play)
        elif mode == "refit":
            episodes, net, trained = refit_kept_net(play, kept.net, groups, trained)
        elif mode == "all-kinds":
            episodes, net, trained = fit_on_all_kinds(play)
        elif mode == "held-kinds":
            episodes, net, trained = fit_on_held_kinds(play, groups[0])
        else:
            episodes, net, trained = fit_in_folds(play, groups)
    finally:
        sim.close()
    folds = mode == "folds"
    fit = {**fit_threshold(episodes, run.pushes_per_object), "scenes": config.scenes, "seed": seed,
           "command": command, "push_net": source,
           "held_kinds": groups[0] if groups and not folds else [],
           "folds": groups if folds else None,
           "random_kinds": (old.get("random_kinds", 0) if kept is not None
                            else config.random_kinds if config.nets_trained else 0),
           "statistic": "q" if net is None else "1 - p(separated)",
           "window": config.window if net is not None else None, "refit": kept is not None}
    if kept is not None:                  # the fit that trained the net, for the card
        fit["refit_of"] = {"command": old.get("command", ""), "threshold": old["threshold"],
                           "window": old.get("window") or 1,
                           **({"refit_of": old["refit_of"]} if old.get("refit_of") else {})}
    # a re-fit of an exported checkpoint (the shipped one) keeps its run's training summary
    extra = {k: v for k, v in state.items() if k == "training"}
    if net is None:
        dqn = dataclasses.replace(run.preset.dqn, stop_q=fit["threshold"])
        run = dataclasses.replace(run, preset=dataclasses.replace(run.preset, dqn=dqn))
    else:
        extra["separation_net"] = separation_net_state(net, stop_p=1 - fit["threshold"],
                                                       window=config.window, **trained)
    save_checkpoint(out, run, {k: nets[k] for k in KINDS}, stop_fit=fit, **extra)
    if png is not None:
        plot_fit(episodes, fit, Path(png), run.pushes_per_object,
                 "Q of the chosen push" if net is None else "1 - p(separated), SeparationNet")
    return fit
