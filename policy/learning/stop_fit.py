"""The learned switch from pushing to grasping: Action-PNet's stop threshold (paper section III-A).

The paper: "the pushing state-action value decreases to a low level when the objects are
already separated", and the policy stops pushing below a threshold; it gives no level. A fixed
level does not carry from one trained net to another (the largest of some 10^5 masked Q values
sits well above their mean), so the level is fitted to the trained net, on training scenes only:

1. play greedy push episodes with no stop on held-out difficult training scenes, n in [3, 6]
   (:data:`STOP_SCENES` on: neither policy-train's episodes nor its held-out evaluation), for
   the whole budget of 2n pushes (past separation too), recording in every state s before a
   push and after the last one q(s), the Q of the push that eq. (2) chooses there (the masked
   argmax of Q x pi_NMS), and whether s is separated with nothing pushed out;
2. replay the recorded episodes under each threshold t: an episode stops at its first state with
   q(s) < t (or at its end), and succeeds when the scene is separated there, within 2n pushes,
   as ``policy-eval`` counts it. t is the one with the best success less 0.01 per push
   (:data:`PUSH_COST`, the weight ``policy-train``'s checkpoint score gives a push).

The criterion is the episode's, not the state's: a stop in any of the unseparated states before
separation loses the episode, a late stop costs a push. And q(s) is the chosen push's Q, not the
largest masked one: on held-out training scenes it stops the shipped policy in a separated state
more often (docs/policy.md, The learned stop, gives both comparisons).

``python -m policy.learning.stop_fit --checkpoint best.pt --out stopped.pt`` writes a copy of the checkpoint
whose config carries t as ``DQNConfig.stop_q`` and whose ``stop_fit`` entry records the fit, and
a PNG of q(s) by class and of the success against t.

With ``--separation`` the statistic is 1 - p(s), p(s) SeparationNet's probability that s is
separated (:mod:`policy.nets.separation_net`, not in the paper): the net is trained first on the
policy's greedy push episodes of other held-out scenes, then the same replay fits its
threshold, and the copy carries both in its ``separation_net`` entry (``stop_p`` = 1 - t);
``stop_q`` stays as it was. That stop reads the mean p over the push phase's last
``--separation-window`` states (default 3), and the replay reads it so; ``--separation-refit``
fits the threshold of a checkpoint's SeparationNet again without training it. With ``--separation-held-kinds K`` the net never sees every K-th
training kind, and the threshold is fitted on scenes of those kinds alone: the threshold for
kinds the net never saw, as the test split's are (the shipped policy's stop, with
``--separation-head contact``; docs/policy.md, A threshold for unseen kinds). With
``--separation-folds`` as well, each of the K groups of kinds is held out in turn and the
threshold is fitted on all of them, so that it does not rest on one draw of kinds; the net
written then trains on every kind.

An interrupted fit resumes (``--resume``): every finished greedy episode is kept in
``OUT.parts`` (:func:`stop_samples`), and so is every trained SeparationNet (which lets go of its
training episodes there); the same command with ``--resume`` plays only the missing episodes and
trains only the missing nets. Episodes do not depend on each other, so the fit equals an
uninterrupted one's.
"""
from __future__ import annotations

import dataclasses
import shlex
import shutil
import sys
from pathlib import Path
from typing import NamedTuple

import numpy as np

from chid.files import PartsError, atomic_path, part_path, read_parts
from policy.task.actions import PUSH

STOP_SCENES = 2_000_000       # scene indices of the fit (policy.learning.trainer.HELD_OUT is 1_000_000)
PUSH_COST = 0.01              # success given up for one push fewer (policy.learning.trainer's best score)
KEPT_NET = "policy-stop-kept-separation-net"     # the format of a net an interrupted fit keeps


class StopEpisode(NamedTuple):
    """One recorded greedy push episode of n objects, its states s_0 .. s_P (before each of its
    P pushes and after the last): q[i], the Q of the push chosen in s_i (NaN where the push mask
    is empty, which ends a push phase), and separated[i], S = 1 with nothing pushed out; with
    ``keep_maps``, color[i] and depth[i], the state maps of s_i (the inputs of
    :mod:`policy.nets.separation_net`), and contact[i], where its objects short of room touch
    (:func:`chid.separation.contact_map` of the simulator's segmentation: a training target)."""
    n: int
    q: np.ndarray
    separated: np.ndarray
    color: np.ndarray | None = None     # (P + 1, S, S, 3) uint8
    depth: np.ndarray | None = None     # (P + 1, S, S) float32, m above the table
    contact: np.ndarray | None = None   # (P + 1, S, S) bool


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


def greedy_push_episode(env, policy, n: int, pushes_per_object: int = 2,
                        after_separation: int = 1):
    """The pushes of one greedy push episode from ``env``'s current scene of ``n`` objects, as
    (separated before the push, action, step result): at most ``pushes_per_object`` * n pushes,
    ``after_separation`` pushes past separation, ending early at an empty push mask or the
    environment's end. While a tuple is in hand, ``policy.last_q_max`` (and for a
    :class:`policy.agents.learned.DQNPolicy`, ``last_q_action``) describe the state it pushed in."""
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
                 pushes_per_object: int = 2, first: int = STOP_SCENES,
                 keep_maps: bool = False, keep_contact: bool = False,
                 progress: str | None = None, parts: Path | None = None,
                 tag: str = "fit") -> list[StopEpisode]:
    """The :class:`StopEpisode` of greedy push episodes on ``scenes`` scenes (indices ``first``
    + k, n drawn per scene from ``objects``), each for the whole budget of ``pushes_per_object``
    * n pushes, past separation too (:func:`greedy_push_episode`); ``keep_maps`` keeps every
    state's maps, and ``keep_contact`` (with them) its contact map; ``progress``: a progress
    bar's label. ``parts``: a folder (:func:`chid.files.resume_parts`) in which each finished
    episode k is kept as ``episode-K.TAG.npz`` (:func:`keep_stop_episode`), and from which those
    already there are taken instead of played again.

    ``policy`` is a :class:`policy.agents.learned.DQNPolicy` built without its stop
    (``stop=False``), so that only an empty push mask or a push-out ends an episode early."""
    from tqdm import tqdm

    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(first,)))
    ns = [int(rng.integers(objects[0], objects[1] + 1)) for _ in range(scenes)]
    kept = kept_stop_episodes(parts, tag, ns, keep_maps) if parts is not None else {}
    episodes = []
    for k, n in enumerate(tqdm(ns, desc=progress, unit="episode", disable=progress is None)):
        if k in kept:
            episodes.append(kept[k])
            continue
        first_maps = env.reset(seed, n, first + k)
        policy.reset(np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(n, k))))
        episodes.append(record_episode(env, policy, n, first_maps, pushes_per_object,
                                       keep_maps, keep_contact))
        if parts is not None:
            keep_stop_episode(parts, tag, k, episodes[-1])
    return episodes


def keep_stop_episode(parts: Path, tag: str, k: int, episode: StopEpisode) -> None:
    """Keep the finished ``episode`` k of the :func:`stop_samples` call ``tag`` in ``parts``, as
    ``episode-K.TAG.npz`` (its arrays, compressed), atomically."""
    arrays = {f: v for f, v in episode._asdict().items() if v is not None}
    with atomic_path(part_path(parts, k, f".{tag}.npz")) as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)


def kept_stop_episodes(parts: Path, tag: str, ns: list[int],
                       keep_maps: bool) -> dict[int, StopEpisode]:
    """The episodes :func:`keep_stop_episode` kept in ``parts`` for the call ``tag`` whose
    episode k has ``ns[k]`` objects (and maps where ``keep_maps``), by index, read without
    pickle; :class:`chid.files.PartsError` for a file that is not one of them."""
    def read(path, k):
        with np.load(path, allow_pickle=False) as f:
            episode = StopEpisode(**{name: f[name] for name in f.files})._replace(n=int(f["n"]))
        if episode.n != ns[k] or (episode.color is not None) != keep_maps:
            raise ValueError(f"it holds n = {episode.n}{' with maps' * (episode.color is not None)}, "
                             f"not n = {ns[k]}{' with maps' * keep_maps}")
        return episode

    return read_parts(parts, f".{tag}.npz", len(ns), read)


def record_episode(env, policy, n: int, observation, pushes_per_object: int = 2,
                   keep_maps: bool = False, keep_contact: bool = False) -> StopEpisode:
    """The :class:`StopEpisode` of one greedy push episode of ``policy`` (reset by the caller)
    from ``env``'s scene of ``n`` objects, just reset to ``observation``: the whole budget of
    ``pushes_per_object`` * n pushes, past separation too (:func:`greedy_push_episode`), its
    maps (and contact maps) kept as :func:`stop_samples` says."""
    from chid.separation import contact_map

    maps = [observation]
    q, separated = [], []
    for sep, _, result in greedy_push_episode(env, policy, n, pushes_per_object,
                                              after_separation=pushes_per_object * n):
        q.append(policy.last_q_action)
        separated.append(sep)
        maps.append(result.observation)
    # the state after the last push: the push phase ends there if the episode did (a
    # push-out) or the push mask is empty (NaN); else the policy must stop there to succeed
    last = None if env.done else policy.select(env.observation, PUSH)
    q.append(float("nan") if last is None else policy.last_q_action)
    separated.append(bool(env.separated()) and not env.observation.out)
    kept = ([np.stack([o.color for o in maps]), np.stack([o.depth for o in maps]),
             np.stack([contact_map(o.seg, o.clearance, env.config.label.clearance_cap,
                                   env.sim.workspace.resolution) for o in maps])
             if keep_contact else None]
            if keep_maps else [])
    return StopEpisode(n, np.array(q, float), np.array(separated, bool), *kept)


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


def train_on_episodes(env, policy, seed: int, scenes: int, objects: tuple[int, int],
                      pushes_per_object: int, config, parts: Path | None = None,
                      tag: str = "net"):
    """SeparationNet trained (:func:`policy.nets.separation_net.train_separation_net`, ``config``)
    on every state of ``policy``'s greedy push episodes (:func:`stop_samples`, maps kept) on
    ``scenes`` scenes from :data:`policy.config.SEPARATION_SCENES`, and the entries
    the checkpoint records of it (history, scenes, state counts); the maps are let go here.
    ``parts``: the episodes are kept there as :func:`stop_samples` says, and the trained net as
    ``net-TAG.pt`` (then its episodes are removed); a net already there is read instead."""
    import torch

    from policy.config import SEPARATION_SCENES
    from policy.nets.separation_net import separation_net_from_state, separation_net_state
    from prnet.checkpoint import read_plain_checkpoint

    kept = None if parts is None else parts / f"net-{tag}.pt"
    if kept is not None and kept.exists():
        state = read_plain_checkpoint(kept, KEPT_NET, 1, "SeparationNet kept by a stop fit",
                                      "python -m policy.learning.stop_fit", PartsError)
        if not isinstance(state.get("net"), dict) or not isinstance(state.get("trained"), dict):
            raise PartsError(f"{kept}: a damaged SeparationNet (no net or no training record)")
        return separation_net_from_state(state["net"], str(kept)), state["trained"]
    episodes = stop_samples(env, policy, seed, scenes, objects, pushes_per_object,
                            first=SEPARATION_SCENES, keep_maps=True,
                            keep_contact=config.head == "contact",
                            progress="SeparationNet's episodes", parts=parts, tag=tag)
    net, trained = fit_separation_net(episodes, config, seed)
    if kept is not None:
        with atomic_path(kept) as tmp:
            torch.save({"format": KEPT_NET, "version": 1, "net": separation_net_state(net),
                        "trained": trained}, tmp)
        for done in parts.glob(f"episode-*.{tag}.npz"):
            done.unlink()
    return net, trained


def fit_separation_net(episodes: list[StopEpisode], config, seed: int):
    """SeparationNet trained (:func:`policy.nets.separation_net.train_separation_net`, ``config``)
    on every state of ``episodes`` (maps kept; contact maps too for the contact head), and the
    entries the checkpoint records of it (history, scenes, state counts)."""
    from policy.nets.separation_net import train_separation_net

    separated = np.concatenate([e.separated for e in episodes])
    net, history = train_separation_net(
        np.concatenate([e.color for e in episodes]), np.concatenate([e.depth for e in episodes]),
        separated, np.concatenate([np.full(len(e.q), i) for i, e in enumerate(episodes)]),
        config, seed,
        contact=np.concatenate([e.contact for e in episodes]) if config.head == "contact" else None)
    return net, {"history": history, "scenes": len(episodes), "states": int(len(separated)),
                 "separated_states": int(separated.sum())}


def held_out_kinds(catalogue, every: int, fold: int = 0) -> list[str]:
    """Every ``every``-th training kind of ``catalogue`` by name from the ``fold``-th on (5 of
    chid's 15 at 3): the kinds a SeparationNet is kept from, to fit its threshold on kinds it
    never saw. Folds 0 .. ``every`` - 1 hold out each training kind once."""
    if not 0 <= fold < every:
        raise ValueError(f"fold {fold} of {every} does not exist")
    return sorted(k.name for k in catalogue.in_split("train"))[fold::every]


def separation_episodes(net, episodes: list[StopEpisode], window: int = 1) -> list[StopEpisode]:
    """``episodes`` with q(s) replaced by 1 - p(s), SeparationNet's chance that s is not
    separated, averaged over the last ``window`` states (:func:`policy.nets.separation_net.windowed_mean`,
    as the policy reads it), so that "stop below t" reads "stop once the mean p reaches 1 - t"
    (NaN, an empty push mask, kept); the maps dropped."""
    from policy.nets.separation_net import separated_probability, windowed_mean

    return [e._replace(q=np.where(np.isnan(e.q), np.nan,
                                  1 - windowed_mean(separated_probability(net, e.color, e.depth),
                                                    window)),
                       color=None, depth=None, contact=None) for e in episodes]


def calibrate(checkpoint, out, scenes: int = 120, png=None, seed: int | None = None,
              command: str = "", push_net=None, separation_scenes: int = 0,
              separation_config=None, held_kinds: int = 0, folds: bool = False,
              random_kinds: int = 0, window: int | None = None, refit: bool = False,
              parts: Path | None = None) -> dict:
    """Fit the stop threshold of ``checkpoint``'s Action-PNet (module docstring) and write the
    checkpoint with it to ``out``; returns the fit. ``push_net``: take Action-PNet from this
    other checkpoint of the same run instead (e.g. the push phase's last checkpoint, when the
    run's later ones push worse on held-out scenes); the fit records which.

    ``separation_scenes`` > 0: the stop reads SeparationNet (:mod:`policy.nets.separation_net`)
    instead of Q. The net is trained on the greedy push episodes of that many scenes from
    :data:`policy.config.SEPARATION_SCENES` (``separation_config``, default
    :class:`policy.config.SeparationNetConfig`), the threshold fitted on the usual
    episodes, and both written into the checkpoint's ``separation_net`` entry (``stop_p``: the
    policy declines a push once p(s) >= stop_p); ``stop_q`` is left as it was. ``held_kinds``
    K > 0: the net trains on scenes without :func:`held_out_kinds` (K), and the threshold is
    fitted on scenes of those kinds alone, so that it is the one for kinds the net never saw,
    as the test split's are; the fit records them. With ``folds`` as well, each of the K groups
    of :func:`held_out_kinds` is held out in turn: a net trained without the group judges
    ``scenes`` episodes of the group's kinds, the threshold is fitted on all K groups' episodes
    together (so on every training kind, each judged by a net that never saw it), and the net
    written is trained on scenes of every training kind; the fit records the groups.
    ``random_kinds`` R > 0: SeparationNet's training scenes also draw from R randomised kinds
    (:func:`chid.catalogue.random_catalogue`, seeded by the fit's seed; not in the paper), so
    that it learns the gap between objects on more shapes and colours than the training kinds'
    (docs/policy.md, Randomised kinds); the threshold is fitted on the training kinds as
    above. ``window``: the stop reads the mean p(s) over the last that many states
    (:class:`policy.nets.separation_net.SeparationStop`; default
    :data:`policy.config.STOP_WINDOW`); the fit replays it so. ``refit``: keep
    ``checkpoint``'s SeparationNet and fit its threshold again (say, for another ``window``), on
    the held-out kinds its fit recorded; the net's training options do not apply. ``parts``: a
    folder (:func:`chid.files.resume_parts`) that keeps every finished episode and trained net,
    and from which a resumed fit takes them (:func:`stop_samples`, :func:`train_on_episodes`)."""
    from chid.catalogue import load_catalogue, with_random_kinds
    from chid.sim import Simulation
    from policy.agents.learned import DQNPolicy
    from policy.nets.checkpoint import (KINDS, load_nets, load_separation, read_checkpoint,
                                   save_checkpoint)
    from policy.task.env import EnvConfig, PushGraspEnv
    from policy.task.rewards import make_push_reward
    from policy.config import STOP_WINDOW, SeparationNetConfig
    from policy.nets.separation_net import separation_net_state

    window = STOP_WINDOW if window is None else window
    if window < 1:
        raise ValueError(f"the stop's window must be at least 1 state, got {window}")
    config, nets = load_nets(checkpoint)
    state = read_checkpoint(checkpoint)
    old = state.get("stop_fit") or {}     # the fit this one replaces, if any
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
    if held_kinds and not separation_scenes:
        raise ValueError("held-out kinds fit SeparationNet's threshold: they need separation scenes")
    if folds and held_kinds < 2:
        raise ValueError(f"folds over the kinds need held_kinds >= 2, got {held_kinds}")
    if random_kinds and not separation_scenes:
        raise ValueError("randomised kinds train SeparationNet: they need separation scenes")
    catalogue = load_catalogue(env_config.catalogue)
    groups = ([held_out_kinds(catalogue, held_kinds, f) for f in range(held_kinds if folds else 1)]
              if held_kinds else [])
    kept = None
    if refit:
        kept = load_separation(checkpoint)
        if kept is None:
            raise ValueError(f"{checkpoint}: its stop does not read SeparationNet; nothing to re-fit")
        if old.get("folds"):
            raise ValueError(f"{checkpoint}: its threshold was fitted in folds, by several nets; "
                             f"it cannot be re-fitted with one")
        groups = [old["held_kinds"]] if old.get("held_kinds") else []
        folds = False
        trained = {k: v for k, v in state["separation_net"].items()
                   if k not in ("config", "weights", "stop_p", "window")}
    train_kinds = {k.name for k in catalogue.in_split("train")}
    net = None
    sim = Simulation()
    try:
        def environment(kinds):           # the reward plays no part here
            return PushGraspEnv(sim, kinds, env_config, make_push_reward("ground_truth"))

        def separation_net(without, tag="all"):
            kinds = with_random_kinds(catalogue.without(without), random_kinds, seed)
            return train_on_episodes(environment(kinds), policy, seed,
                                     separation_scenes, config.objects, config.pushes_per_object,
                                     separation_config or SeparationNetConfig(), parts, tag)

        def fit_episodes(kinds, first=STOP_SCENES, tag="fit"):
            return stop_samples(environment(kinds), policy, seed, scenes, config.objects,
                                config.pushes_per_object, first=first,
                                keep_maps=bool(separation_scenes), progress="stop fit's episodes",
                                parts=parts, tag=tag)

        def own_kinds(f, group):          # scenes of the group's kinds alone
            return fit_episodes(catalogue.without(train_kinds - set(group)), STOP_SCENES + f * scenes,
                                f"fit{f}")

        policy = DQNPolicy(env_config, sim.workspace, nets=nets, config=config, stop=False)
        if kept is not None:
            net = kept.net
            episodes = separation_episodes(net, own_kinds(0, groups[0]) if groups
                                           else fit_episodes(catalogue), window)
        elif not separation_scenes:
            episodes = fit_episodes(catalogue)
        elif not groups:
            net, trained = separation_net([])
            episodes = separation_episodes(net, fit_episodes(catalogue), window)
        else:                             # each group's kinds judged by a net without them
            episodes = []
            for f, group in enumerate(groups):
                net, trained = separation_net(group, f"without{f}")
                episodes += separation_episodes(net, own_kinds(f, group), window)
            if folds:                     # the net written sees every training kind
                net, trained = separation_net([])
    finally:
        sim.close()
    fit = {**fit_threshold(episodes, config.pushes_per_object), "scenes": scenes, "seed": seed,
           "command": command, "push_net": source,
           "held_kinds": groups[0] if groups and not folds else [],
           "folds": groups if folds else None,
           "random_kinds": old.get("random_kinds", 0) if kept is not None else random_kinds,
           "statistic": "q" if net is None else "1 - p(separated)",
           "window": window if net is not None else None, "refit": kept is not None}
    if kept is not None:                  # the fit that trained the net, for the card
        fit["refit_of"] = {"command": old.get("command", ""), "threshold": old["threshold"],
                           "window": old.get("window") or 1,
                           **({"refit_of": old["refit_of"]} if old.get("refit_of") else {})}
    # a re-fit of an exported checkpoint (the shipped one) keeps its run's training summary
    extra = {k: v for k, v in state.items() if k == "training"}
    if net is None:
        dqn = dataclasses.replace(config.preset.dqn, stop_q=fit["threshold"])
        config = dataclasses.replace(config, preset=dataclasses.replace(config.preset, dqn=dqn))
    else:
        extra["separation_net"] = separation_net_state(net, stop_p=1 - fit["threshold"],
                                                       window=window, **trained)
    save_checkpoint(out, config, {k: nets[k] for k in KINDS}, stop_fit=fit, **extra)
    if png is not None:
        plot_fit(episodes, fit, Path(png), config.pushes_per_object,
                 "Q of the chosen push" if net is None else "1 - p(separated), SeparationNet")
    return fit


def main(argv=None) -> int:
    from chid.card import file_sha256
    from chid.cli import OneLineParser, fail, stopped_keeping, usage_error
    from chid.files import resume_parts
    from policy.config import STOP_WINDOW, SeparationNetConfig

    prog = "python -m policy.learning.stop_fit"
    p = OneLineParser(prog=prog, description="Fit Action-PNet's stop threshold on held-out "
                                             "training scenes and write the checkpoint with it.")
    p.add_argument("--checkpoint", required=True, help="policy-train checkpoint (best.pt)")
    p.add_argument("--out", required=True, help="the checkpoint with the fitted stop_q")
    p.add_argument("--scenes", type=int, default=120, help="greedy push episodes (default 120)")
    p.add_argument("--png", help="plot of the fit (default: OUT with .png)")
    p.add_argument("--push-net", metavar="CHECKPOINT",
                   help="take Action-PNet from this checkpoint of the same run")
    p.add_argument("--separation", action="store_true",
                   help="stop on SeparationNet's p(separated) instead of Q: train it on the "
                        "greedy episodes of --separation-scenes scenes first")
    p.add_argument("--separation-scenes", type=int, default=400,
                   help="SeparationNet's training episodes (default 400)")
    p.add_argument("--separation-epochs", type=int, default=SeparationNetConfig().epochs,
                   help=f"SeparationNet's epochs (default {SeparationNetConfig().epochs})")
    p.add_argument("--separation-color-augment", action="store_true",
                   help="train SeparationNet with shuffled colour channels and colour gains")
    p.add_argument("--separation-held-kinds", type=int, default=0, metavar="K",
                   help="keep every K-th training kind from SeparationNet's training scenes and "
                        "fit its threshold on scenes of those kinds alone (default 0: none)")
    p.add_argument("--separation-folds", action="store_true",
                   help="with --separation-held-kinds K: hold out each of the K groups of kinds "
                        "in turn, fit the threshold on all their episodes, and train the net "
                        "written on every kind")
    p.add_argument("--separation-random-kinds", type=int, default=0, metavar="R",
                   help="add R randomised primitive kinds (chid.catalogue.random_catalogue) to "
                        "SeparationNet's training scenes (default 0: none)")
    p.add_argument("--separation-head", choices=("pool", "contact"),
                   default=SeparationNetConfig().head,
                   help="SeparationNet's judgement: pool (one logit from the pooled features) "
                        "or contact (a logit per cell of where objects touch, learnt from the "
                        f"simulator's segmentation); default {SeparationNetConfig().head}")
    p.add_argument("--separation-window", type=int, default=STOP_WINDOW, metavar="W",
                   help="the stop reads the mean p(separated) over the push phase's last W "
                        f"states (default {STOP_WINDOW}; 1: each state alone)")
    p.add_argument("--separation-refit", action="store_true",
                   help="keep the checkpoint's SeparationNet and fit its threshold again, on "
                        "the held-out kinds its fit recorded (say, for another "
                        "--separation-window)")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted fit: play only the episodes and train only the "
                        "nets missing from OUT.parts")
    args = p.parse_args(argv)
    if args.separation_refit:
        args.separation = True
    if args.scenes < 1:
        return usage_error(prog, f"--scenes must be at least 1, got {args.scenes}")
    if args.separation_scenes < 2:
        return usage_error(prog, f"--separation-scenes must be at least 2, "
                                 f"got {args.separation_scenes}")
    if args.separation_epochs < 1:
        return usage_error(prog, f"--separation-epochs must be at least 1, "
                                 f"got {args.separation_epochs}")
    if args.separation_held_kinds < 0 or (args.separation_held_kinds and not args.separation):
        return usage_error(prog, f"--separation-held-kinds needs --separation and K >= 1, got "
                                 f"{args.separation_held_kinds}")
    if args.separation_folds and args.separation_held_kinds < 2:
        return usage_error(prog, f"--separation-folds needs --separation-held-kinds K >= 2, got "
                                 f"{args.separation_held_kinds}")
    if args.separation_window < 1:
        return usage_error(prog, f"--separation-window must be at least 1, got "
                                 f"{args.separation_window}")
    if args.separation_refit and (args.separation_held_kinds or args.separation_folds
                                  or args.separation_random_kinds):
        return usage_error(prog, "--separation-refit keeps the checkpoint's net and its held-out "
                                 "kinds: no --separation-held-kinds, -folds or -random-kinds")
    if args.separation_random_kinds < 0 or (args.separation_random_kinds
                                            and not args.separation):
        return usage_error(prog, f"--separation-random-kinds needs --separation and R >= 1, "
                                 f"got {args.separation_random_kinds}")
    out = Path(args.out)
    if out.exists():
        return fail(prog, f"--out {out} exists; choose a new file name")
    # the job OUT.parts belongs to: its arguments (but where the plot goes) and its inputs' bytes
    plan = {"arguments": {k: v for k, v in vars(args).items() if k not in ("png", "resume")}}
    for flag, path in (("--checkpoint", args.checkpoint), ("--push-net", args.push_net)):
        if path is not None and not Path(path).is_file():
            return fail(prog, f"{flag} {path}: no such checkpoint")
    try:
        plan["checkpoint_sha256"] = file_sha256(args.checkpoint)
        if args.push_net is not None:
            plan["push_net_sha256"] = file_sha256(args.push_net)
        if not out.parent.is_dir():
            raise OSError(f"--out {out}: its folder does not exist")
        parts = resume_parts(out, plan, args.resume)
    except (OSError, ValueError) as e:        # PartsError is a ValueError
        return fail(prog, str(e))
    kept = ("episode-*.npz", "net-*.pt")
    if args.resume:
        print(f"{prog}: resuming {out}: {sum(1 for g in kept for _ in parts.glob(g))} finished "
              f"episodes and nets kept in {parts}", file=sys.stderr)
    command = [a for a in (sys.argv[1:] if argv is None else argv) if a != "--resume"]
    try:
        fit = calibrate(args.checkpoint, out, args.scenes, args.png or out.with_suffix(".png"),
                        command=f"{prog} {shlex.join(command)}",
                        push_net=args.push_net,
                        separation_scenes=args.separation_scenes if args.separation else 0,
                        separation_config=SeparationNetConfig(
                            epochs=args.separation_epochs,
                            color_augment=args.separation_color_augment,
                            head=args.separation_head),
                        held_kinds=args.separation_held_kinds, folds=args.separation_folds,
                        random_kinds=args.separation_random_kinds,
                        window=args.separation_window, refit=args.separation_refit,
                        parts=parts)
    except KeyboardInterrupt:
        return stopped_keeping(prog, parts, kept)
    except (OSError, ValueError) as e:        # CheckpointError is a ValueError
        return stopped_keeping(prog, parts, kept, str(e))
    shutil.rmtree(parts)
    rule = (f"q < {fit['threshold']:.4f}" if fit["statistic"] == "q"
            else f"p(separated) >= {1 - fit['threshold']:.4f}"
                 + (f" (mean of the last {fit['window']} states)" if fit["window"] > 1 else ""))
    print(f"stop at {rule}: {fit['success']:.1%} of {fit['episodes']} "
          f"greedy episodes separated within 2n pushes ({fit['pushes_mean']:.2f} pushes; oracle "
          f"stop {fit['oracle_success']:.1%}) "
          f"-> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
