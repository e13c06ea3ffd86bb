"""Block-shuffled sampling: an epoch order made of runs of consecutive pairs, for fast reads.

A CHID file stores pair i's maps in chunk i, and every h5py call has a cost of its own; a
shuffled DataLoader pays it once per pair and field. :class:`BlockShuffleSampler` shuffles
*blocks* of ``block_size`` consecutive indices instead of single indices, so a batch of
``batch_size`` pairs is about ``batch_size / block_size`` runs that
:meth:`chid.PushPairs.__getitems__` reads with one call per run and field. Since the maps are
read chunk by chunk without h5py (:mod:`chid.dataset`), blocks now save only the calls of the
per-pair scalars, little (docs/benchmarks.md#loading); ``block_size=1`` is a plain shuffle,
with the epoch seeding and rank split below, which :class:`chid.PairBatches` uses by default.

The cost is randomness. A batch holds ``batch_size / block_size`` blocks (one more when a block
straddles two batches) instead of ``batch_size`` independent draws, and consecutive pairs are
consecutive pushes of one scene: up to ``pushes_per_scene`` (5) pairs share a scene, and pair
i's after map is pair i + 1's before map. Block boundaries move by a random offset every epoch,
so the same pairs are not grouped together every epoch.

The sampler is :class:`torch.utils.data.DistributedSampler` with the block order: the same
``num_replicas``/``rank`` split into equal parts (padded or, with ``drop_last``, truncated the
same way), ``seed`` and ``set_epoch``. Each rank's part is a contiguous stretch of the epoch's
block order, so its runs stay whole. Unlike DistributedSampler it also moves on to the next
epoch's order by itself after every pass, so a single process needs no ``set_epoch`` calls.
"""
from __future__ import annotations

import math
from typing import Iterator, Sized

import torch
import torch.distributed as dist
from torch.utils.data import DistributedSampler


class BlockShuffleSampler(DistributedSampler):
    """Indices 0..len(dataset)-1 (this rank's part of them) in an order of shuffled blocks of
    ``block_size`` consecutive indices; see the module docstring for what that costs.

    ``num_replicas`` and ``rank`` default to the initialised process group's, else 1 and 0 (no
    process group is needed). Every epoch's order depends only on ``seed`` and the epoch:
    :meth:`set_epoch` chooses the epoch, and each pass advances it by one.
    """

    def __init__(self, dataset: Sized, block_size: int = 8, *, shuffle: bool = True,
                 seed: int = 0, num_replicas: int | None = None, rank: int | None = None,
                 drop_last: bool = False):
        if block_size < 1:
            raise ValueError(f"block_size must be at least 1, got {block_size}")
        if len(dataset) < 1:
            raise ValueError("cannot sample from an empty dataset")
        grouped = dist.is_available() and dist.is_initialized()
        num_replicas = num_replicas if num_replicas is not None else (
            dist.get_world_size() if grouped else 1)
        rank = rank if rank is not None else (dist.get_rank() if grouped else 0)
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=shuffle,
                         seed=seed, drop_last=drop_last)
        self.block_size = block_size

    def epoch_order(self, epoch: int) -> list[int]:
        """All ranks' indices of ``epoch`` in block order, before the split (length len(dataset))."""
        n, b = len(self.dataset), self.block_size
        if not self.shuffle:
            return list(range(n))
        g = torch.Generator().manual_seed(self.seed + epoch)   # as DistributedSampler seeds
        offset = int(torch.randint(b, (1,), generator=g))      # moves the block boundaries
        starts = [0] + list(range(offset or b, n, b))
        ends = starts[1:] + [n]
        order = torch.randperm(len(starts), generator=g).tolist()
        return [i for k in order for i in range(starts[k], ends[k])]

    def __iter__(self) -> Iterator[int]:
        indices = self.epoch_order(self.epoch)
        self.epoch += 1
        if not self.drop_last:      # pad with the order's first indices, as DistributedSampler
            indices += (indices * math.ceil(self.total_size / len(indices)))[:self.total_size - len(indices)]
        indices = indices[:self.total_size]
        # a contiguous stretch per rank (DistributedSampler interleaves, which would cut the runs)
        return iter(indices[self.rank * self.num_samples:(self.rank + 1) * self.num_samples])
