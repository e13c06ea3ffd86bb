"""PR-Net's training data: CHID depth pairs as a dataset, decoded into memory, augmented.

:class:`PairDataset` serves (before, after, label, reversed, dense target) items from CHID pairs,
with the time-reversed copies, and :class:`ThreadedBatches` the same batches read by threads;
:class:`InMemoryBatches` serves the same batches from pairs
decoded into memory once; :func:`augment` applies the reversal and the paper's random flips to
whole batches; :func:`scene_split` holds out whole scenes for validation. With ``delta=True``
each of them adds a sixth element, the pair's change of the separation score dS as stored (the
dS head's target, ``PRNetConfig.delta_weight``), which :func:`reverse_delta` negates for the
time-reversed copies.
"""
from __future__ import annotations

import json

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import (DataLoader, Dataset, DistributedSampler, SequentialSampler,
                              Subset)

from chid.separation import clearance_map
from prnet.model import WINDOW_STEP, PRNetConfig, area_resize, crop_windows, object_windows

NO_TARGET = torch.zeros(0)   # the dense target of a batch item when there is no dense head
# dense targets are kept at 1/4 of the map size: the grid of the crop windows' corners
TARGET_POOL = WINDOW_STEP


def state_maps(item: dict, when: str, color: bool) -> torch.Tensor:
    """One state of a :class:`chid.PushPairs` item as PR-Net's map channels
    (:func:`prnet.model.prepare`): (1, S, S) heights in meters, with ``color`` followed by the
    color-state-map's RGB in [0, 1] ((4, S, S); the item needs ``{when}_color``)."""
    depth = item[when]
    if not color:
        return depth
    return torch.cat([depth, item[f"{when}_color"].float() / 255.0], dim=-3)   # also batches


class PairDataset(Dataset):
    """(before, after, label, reversed, target) state-map pairs (:func:`state_maps`: depth in
    meters, and the color-state-map with ``color``, which the pairs then need); items from
    ``len(pairs)`` on are the time-reversed copies when ``reverse_negatives`` is on. ``target`` is the pair's dense
    target (4, S/4, S/4), the before then after clearance maps (chid.separation.clearance_map) at
    1/4 resolution, when ``clearance_cap`` is given (``pairs`` then need ``seg`` and
    ``clearance``), else :data:`NO_TARGET`. With ``delta`` a sixth element, the pair's dS
    (float32, S_after - S_before as stored, also for a reversed copy: ``pairs`` then need
    ``delta``). Flips, reversal and normalisation happen on whole
    batches in the training process (:func:`augment`, :func:`prnet.train.forward`), where they
    are cheaper than per pair in loader workers."""

    def __init__(self, pairs, reverse_negatives: bool = False, clearance_cap: float | None = None,
                 color: bool = False, delta: bool = False):
        self.pairs, self.reverse, self.cap, self.color = pairs, reverse_negatives, clearance_cap, color
        self.delta = delta

    def __len__(self):
        return len(self.pairs) * (2 if self.reverse else 1)

    def __getitem__(self, i):
        return self._sample(self.pairs[i % len(self.pairs)], i)

    def __getitems__(self, indices) -> list:
        """The samples at ``indices``, through the pairs' batched reads where they have them
        (:meth:`chid.PushPairs.__getitems__`, also behind a ``Subset``)."""
        n = len(self.pairs)
        keys = [int(i) % n for i in indices]
        fetch = getattr(self.pairs, "__getitems__", None)
        items = fetch(keys) if callable(fetch) else [self.pairs[k] for k in keys]
        return [self._sample(item, int(i)) for item, i in zip(items, indices)]

    def _sample(self, item: dict, i: int):
        target = NO_TARGET
        if self.cap is not None:
            maps = [clearance_map(item[f"{w}_seg"].numpy(), item[f"{w}_clearance"].numpy(), self.cap)
                    for w in ("before", "after")]
            target = F.avg_pool2d(torch.from_numpy(np.concatenate(maps)), TARGET_POOL)
        sample = (state_maps(item, "before", self.color), state_maps(item, "after", self.color),
                  item["label"], torch.tensor(i >= len(self.pairs)), target)
        return (*sample, item["delta"]) if self.delta else sample


def frame_with_target(before, after, target, config: PRNetConfig):
    """:func:`prnet.model.frame` of a batch of pairs, and their dense targets (:data:`NO_TARGET`
    when there are none) cut to the same windows."""
    corners = object_windows(before, after, config)
    if corners is None:
        return before, after, target
    before, after = (crop_windows(m, corners, config.crop) for m in (before, after))
    if target.numel():
        target = crop_windows(target, corners // TARGET_POOL, config.crop // TARGET_POOL)
    return before, after, target


def augment(before, after, label, reversed_, target, flips: bool, generator: torch.Generator):
    """A batch's time-reversed pairs swapped and labelled 0 (undoing a push is aggregation), and
    random horizontal and vertical flips per pair, the same for its two maps and its dense target
    (channels 0-1 before, 2-3 after; empty when there is none)."""
    r = reversed_.view(-1, 1, 1, 1)
    before, after = torch.where(r, after, before), torch.where(r, before, after)
    label = torch.where(reversed_, torch.zeros_like(label), label)
    dense = target.numel() > 0
    if dense:
        target = torch.where(r, target.roll(2, dims=1), target)
    if flips:
        for dim in (-1, -2):
            flip = (torch.rand(len(label), generator=generator) < 0.5).view(-1, 1, 1, 1)
            before = torch.where(flip, before.flip(dim), before)
            after = torch.where(flip, after.flip(dim), after)
            if dense:
                target = torch.where(flip, target.flip(dim), target)
    return before, after, label, target


def reverse_delta(delta: torch.Tensor, reversed_: torch.Tensor) -> torch.Tensor:
    """A batch's dS targets with the time-reversed pairs' negated: (after, before) swaps S_before
    and S_after. Flips keep S, and so dS."""
    return torch.where(reversed_, -delta, delta)


class ThreadedBatches:
    """:class:`PairDataset`'s (before, after, label, reversed, target) batches, without dense
    targets, read by ``threads`` threads of this process (:class:`chid.PairBatches`) instead of
    DataLoader worker processes, which pay for fresh shared memory on every batch
    (docs/benchmarks.md#loading); ``threads=0`` reads with one. ``sampler`` orders the positions
    of the pairs, then of their time-reversed copies with ``reverse_negatives``, as it would a
    PairDataset's (default: in order). With ``delta``, the pairs' dS as a sixth element, as
    :class:`PairDataset` gives it (``pairs`` then need ``delta``)."""

    def __init__(self, pairs, batch_size: int, threads: int, *, sampler=None,
                 drop_last: bool = False, reverse_negatives: bool = False, color: bool = False,
                 delta: bool = False):
        import chid

        self.n, self.color, self.delta = len(pairs), color, delta
        both = Subset(pairs, np.tile(np.arange(self.n), 2)) if reverse_negatives else pairs
        self.sampler = sampler if sampler is not None else SequentialSampler(range(len(both)))
        self.batches = chid.PairBatches(both, batch_size, sampler=self.sampler,
                                        drop_last=drop_last, threads=max(threads, 1),
                                        pin_memory=torch.cuda.is_available())
        # as a DataLoader's
        self.dataset = PairDataset(pairs, reverse_negatives, color=color, delta=delta)

    def __len__(self) -> int:
        return len(self.batches)

    def __iter__(self):
        for b in self.batches:
            batch = (state_maps(b, "before", self.color), state_maps(b, "after", self.color),
                     b["label"], b["position"] >= self.n, NO_TARGET)
            yield (*batch, b["delta"]) if self.delta else batch


class InMemoryBatches:
    """Batches of (before, after, label, reversed, target) from pairs decoded once into memory.

    The maps are read through a DataLoader once, cut to their crop windows and resized to the
    network's input size (``config``'s, as :func:`prnet.model.frame` and
    :func:`prnet.model.prepare` do; area averaging) and kept as float16 meters: 31,628 pairs at 128 px
    take 2 GB; dense targets (``clearance_cap``, see :class:`PairDataset`) another 0.8 GB at
    224 px maps; the color-state-maps (``color``) 3.1 GB more as uint8. Training then costs no decoding at all, which on a 2-core machine is the
    difference between the loader competing with the model for the cores and not.

    With ``num_replicas`` > 1 (a distributed run) each epoch's order comes from a
    :class:`~torch.utils.data.DistributedSampler` (``seed``, :meth:`set_epoch`) and this process
    serves its ``rank``'s part of it; every process holds all pairs, since every epoch deals
    them out anew.

    With ``delta`` each batch has the pairs' dS (float32) as a sixth element, as
    :class:`PairDataset` gives it (``pairs`` then need ``delta``).
    """

    def __init__(self, pairs, config: PRNetConfig, batch_size: int, shuffle: bool, drop_last: bool,
                 reverse_negatives: bool, generator: torch.Generator | None, workers: int,
                 progress: bool = False, desc: str = "loading", clearance_cap: float | None = None,
                 color: bool = False, num_replicas: int = 1, rank: int = 0, seed: int = 0,
                 delta: bool = False):
        from tqdm import tqdm

        n, s = len(pairs), config.input_size
        self.before = torch.empty(n, 1, s, s, dtype=torch.float16)
        self.after = torch.empty_like(self.before)
        self.before_color = torch.empty(n, 3, s, s, dtype=torch.uint8) if color else None
        self.after_color = torch.empty_like(self.before_color) if color else None
        self.label = torch.empty(n, dtype=torch.int64)
        self.delta = torch.empty(n, dtype=torch.float32) if delta else None
        self.target = None
        loader = DataLoader(PairDataset(pairs, clearance_cap=clearance_cap, color=color,
                                        delta=delta), batch_size=256, num_workers=workers)
        i = 0
        for before, after, label, _, target, *change in tqdm(loader, desc=desc, unit="batch",
                                                             disable=not progress, leave=False):
            k = len(label)
            before, after, target = frame_with_target(before, after, target, config)
            if target.numel():
                if self.target is None:
                    self.target = torch.empty((n, *target.shape[1:]), dtype=torch.float16)
                self.target[i:i + k] = target.half()
            for src, depth, rgb in ((before, self.before, self.before_color),
                                    (after, self.after, self.after_color)):
                src = area_resize(src, s)
                depth[i:i + k] = src[:, :1].half()
                if color:
                    rgb[i:i + k] = (src[:, 1:] * 255.0).round().to(torch.uint8)
            self.label[i:i + k] = label
            if delta:
                self.delta[i:i + k] = change[0]
            i += k
        self.batch_size, self.shuffle, self.drop_last = batch_size, shuffle, drop_last
        self.reverse, self.generator = reverse_negatives, generator
        # what a DataLoader would serve
        self.dataset = PairDataset(pairs, reverse_negatives, clearance_cap, color, delta)
        self.sampler = (DistributedSampler(range(self._count()), num_replicas, rank, shuffle=shuffle,
                                           seed=seed) if num_replicas > 1 else None)

    def _count(self) -> int:
        return len(self.label) * (2 if self.reverse else 1)

    def set_epoch(self, epoch: int) -> None:
        """The epoch whose order a distributed run serves next (DistributedSampler.set_epoch)."""
        if self.sampler is not None:
            self.sampler.set_epoch(epoch)

    def __len__(self) -> int:
        n = self._count() if self.sampler is None else len(self.sampler)
        b = self.batch_size
        return n // b if self.drop_last and n > b else -(-n // b)

    def __iter__(self):
        n = len(self.label)
        if self.sampler is not None:
            order = torch.tensor(list(self.sampler))
        elif self.shuffle:
            order = torch.randperm(self._count(), generator=self.generator)
        else:
            order = torch.arange(self._count())
        for k in range(len(self)):
            chunk = order[k * self.batch_size:(k + 1) * self.batch_size]
            idx = chunk % n
            target = NO_TARGET.expand(len(idx), 0) if self.target is None else self.target[idx].float()
            batch = (self._maps(self.before, self.before_color, idx),
                     self._maps(self.after, self.after_color, idx), self.label[idx], chunk >= n,
                     target)
            yield batch if self.delta is None else (*batch, self.delta[idx])

    @staticmethod
    def _maps(depth, rgb, idx) -> torch.Tensor:
        if rgb is None:
            return depth[idx].float()
        return torch.cat([depth[idx].float(), rgb[idx].float() / 255.0], dim=1)


def scene_split(frame, fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Row positions of (train, val) with whole scenes on one side: never split by pair."""
    scenes = np.unique(frame["scene_id"].to_numpy())
    rng = np.random.default_rng(seed)
    val_scenes = rng.choice(scenes, size=max(1, int(round(len(scenes) * fraction))), replace=False)
    is_val = frame["scene_id"].isin(val_scenes).to_numpy()
    return np.nonzero(~is_val)[0], np.nonzero(is_val)[0]


def clearance_cap(path) -> float:
    """The clearance cap (m) a CHID file's labels were computed with (its generator config)."""
    from chid.schema import open_pairs

    with open_pairs(path) as f:
        return float(json.loads(f.attrs["config"])["label"]["clearance_cap"])
