"""The greedy push episodes that the learned stop is fitted to (:mod:`policy.learning.stop_fit`)
and SeparationNet trained on (:mod:`policy.learning.separation_fit`).

Each is one episode of a trained Action-PNet acting greedily with no stop, for the whole budget
of 2n pushes (past separation too), recorded state by state: the Q of the push eq. (2) chooses,
whether the state is separated, and where asked its state maps and contact map. A fit keeps each
finished episode in its parts folder (:func:`chid.files.resume_parts`), so that an interrupted
fit plays only the missing ones.
"""
from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

from chid.files import atomic_path, part_path, read_parts
from policy.stop_config import STOP_SCENES
from policy.task.actions import PUSH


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
