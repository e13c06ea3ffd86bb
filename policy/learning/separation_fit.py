"""SeparationNet trained for the learned stop on a policy's greedy push episodes
(:mod:`policy.learning.stop_episodes`), and those episodes read through it
(:mod:`policy.learning.stop_fit` fits the threshold). Not in the paper (docs/differences.md).

Every state of the episodes is a training sample, labelled by the simulator (separated or not,
and for the contact head where objects short of room touch). The kinds a net is kept from
(:func:`held_out_kinds`) are those its threshold is then fitted on, as the test split's kinds
are unseen. A fit keeps each trained net in its parts folder (``net-TAG.pt``), so that an
interrupted fit never trains it again.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from chid.files import PartsError
from policy.learning.stop_episodes import StopEpisode, stop_samples

KEPT_NET = "policy-stop-kept-separation-net"     # the format of a net an interrupted fit keeps


def train_on_episodes(env, policy, seed: int, scenes: int, objects: tuple[int, int],
                      pushes_per_object: int, config, parts: Path | None = None,
                      tag: str = "net"):
    """SeparationNet trained (:func:`policy.nets.separation_net.train_separation_net`, ``config``)
    on every state of ``policy``'s greedy push episodes (:func:`stop_samples`, maps kept) on
    ``scenes`` scenes from :data:`policy.stop_config.SEPARATION_SCENES`, and the entries
    the checkpoint records of it (history, scenes, state counts); the maps are let go here.
    ``parts``: the episodes are kept there as :func:`stop_samples` says, and the trained net as
    ``net-TAG.pt`` (then its episodes are removed); a net already there is read instead."""
    from policy.stop_config import SEPARATION_SCENES
    from policy.nets.checkpoint import save_state
    from policy.nets.separation_net import separation_net_from_state, separation_net_state
    from prnet.checkpoint import read_plain_checkpoint

    kept = None if parts is None else parts / f"net-{tag}.pt"
    if kept is not None and kept.exists():
        state = read_plain_checkpoint(kept, KEPT_NET, 1, "SeparationNet kept by a stop fit",
                                      "policy-fit-stop", PartsError)
        if not isinstance(state.get("net"), dict) or not isinstance(state.get("trained"), dict):
            raise PartsError(f"{kept}: a damaged SeparationNet (no net or no training record)")
        return separation_net_from_state(state["net"], str(kept)), state["trained"]
    episodes = stop_samples(env, policy, seed, scenes, objects, pushes_per_object,
                            first=SEPARATION_SCENES, keep_maps=True,
                            keep_contact=config.head == "contact",
                            progress="SeparationNet's episodes", parts=parts, tag=tag)
    net, trained = fit_separation_net(episodes, config, seed)
    if kept is not None:
        save_state(kept, {"format": KEPT_NET, "version": 1, "net": separation_net_state(net),
                          "trained": trained})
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
