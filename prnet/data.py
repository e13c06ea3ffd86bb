"""PR-Net's training data: CHID depth pairs as a dataset, decoded into memory, augmented.

:class:`PairDataset` serves (before, after, label, reversed, dense target) items from CHID pairs,
with the time-reversed copies; :class:`InMemoryBatches` serves the same batches from pairs
decoded into memory once; :func:`augment` applies the reversal and the paper's random flips to
whole batches; :func:`scene_split` holds out whole scenes for validation.
"""
from __future__ import annotations

import json

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader, Dataset

from chid.separation import clearance_map

NO_TARGET = torch.zeros(0)   # the dense target of a batch item when there is no dense head
TARGET_POOL = 4              # dense targets are kept at 1/4 of the map size


class PairDataset(Dataset):
    """(before, after, label, reversed, target) depth pairs in meters; items from ``len(pairs)`` on
    are the time-reversed copies when ``reverse_negatives`` is on. ``target`` is the pair's dense
    target (4, S/4, S/4), the before then after clearance maps (chid.separation.clearance_map) at
    1/4 resolution, when ``clearance_cap`` is given (``pairs`` then need ``seg`` and
    ``clearance``), else :data:`NO_TARGET`. Flips, reversal and normalisation happen on whole
    batches in the training process (:func:`augment`, :func:`prnet.train.forward`), where they
    are cheaper than per pair in loader workers."""

    def __init__(self, pairs, reverse_negatives: bool = False, clearance_cap: float | None = None):
        self.pairs, self.reverse, self.cap = pairs, reverse_negatives, clearance_cap

    def __len__(self):
        return len(self.pairs) * (2 if self.reverse else 1)

    def __getitem__(self, i):
        item = self.pairs[i % len(self.pairs)]
        target = NO_TARGET
        if self.cap is not None:
            maps = [clearance_map(item[f"{w}_seg"].numpy(), item[f"{w}_clearance"].numpy(), self.cap)
                    for w in ("before", "after")]
            target = F.avg_pool2d(torch.from_numpy(np.concatenate(maps)), TARGET_POOL)
        return item["before"], item["after"], item["label"], torch.tensor(i >= len(self.pairs)), target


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


class InMemoryBatches:
    """Batches of (before, after, label, reversed, target) from pairs decoded once into memory.

    The maps are read through a DataLoader once, resized to the network's input size (area
    averaging, as :func:`prnet.model.prepare`) and kept as float16 meters: 31,628 pairs at 128 px
    take 2 GB; dense targets (``clearance_cap``, see :class:`PairDataset`) another 0.8 GB at
    224 px maps. Training then costs no decoding at all, which on a 2-core machine is the
    difference between the loader competing with the model for the cores and not.
    """

    def __init__(self, pairs, input_size: int, batch_size: int, shuffle: bool, drop_last: bool,
                 reverse_negatives: bool, generator: torch.Generator | None, workers: int,
                 progress: bool = False, desc: str = "loading", clearance_cap: float | None = None):
        from tqdm import tqdm

        n = len(pairs)
        self.before = torch.empty(n, 1, input_size, input_size, dtype=torch.float16)
        self.after = torch.empty_like(self.before)
        self.label = torch.empty(n, dtype=torch.int64)
        self.target = None
        loader = DataLoader(PairDataset(pairs, clearance_cap=clearance_cap), batch_size=256,
                            num_workers=workers)
        i = 0
        for before, after, label, _, target in tqdm(loader, desc=desc, unit="batch",
                                                    disable=not progress, leave=False):
            k = len(label)
            if target.numel():
                if self.target is None:
                    self.target = torch.empty((n, *target.shape[1:]), dtype=torch.float16)
                self.target[i:i + k] = target.half()
            for src, dst in ((before, self.before), (after, self.after)):
                if src.shape[-1] != input_size:
                    src = F.interpolate(src, size=(input_size, input_size), mode="area")
                dst[i:i + k] = src.half()
            self.label[i:i + k] = label
            i += k
        self.batch_size, self.shuffle, self.drop_last = batch_size, shuffle, drop_last
        self.reverse, self.generator = reverse_negatives, generator
        self.dataset = PairDataset(pairs, reverse_negatives, clearance_cap)   # what a DataLoader serves

    def _count(self) -> int:
        return len(self.label) * (2 if self.reverse else 1)

    def __len__(self) -> int:
        n, b = self._count(), self.batch_size
        return n // b if self.drop_last and n > b else -(-n // b)

    def __iter__(self):
        n = len(self.label)
        order = (torch.randperm(self._count(), generator=self.generator) if self.shuffle
                 else torch.arange(self._count()))
        for k in range(len(self)):
            chunk = order[k * self.batch_size:(k + 1) * self.batch_size]
            idx = chunk % n
            target = NO_TARGET.expand(len(idx), 0) if self.target is None else self.target[idx].float()
            yield self.before[idx].float(), self.after[idx].float(), self.label[idx], chunk >= n, target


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
