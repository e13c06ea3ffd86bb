"""Serving CHID to PyTorch: :class:`PushPairs` (its metadata table is :mod:`chid.metadata`).

The HDF5 handle is opened lazily, once per process, on first item access; a ``DataLoader`` with
``num_workers > 0`` therefore gives every worker its own handle. Reading an item reads only that
pair's chunks.
"""
from __future__ import annotations

import json
import os
from typing import Callable, Iterable

import numpy as np
import torch
from torch.utils.data import Dataset

from chid import schema
from chid.config import DIFFICULTIES
from chid.metadata import pair_metadata


class PushPairs(Dataset):
    """Before/after push pairs of a CHID file as a ``torch.utils.data.Dataset``.

    Each item is a dict with ``before`` and ``after`` (1 x S x S float32 tensors, heights above
    the table in meters), ``label`` (int64 tensor, 1 = separation) and ``index`` (the pair's row
    in the file); with ``color=True`` also ``before_color``/``after_color`` (3 x S x S uint8),
    with ``seg=True`` ``before_seg``/``after_seg`` (S x S int64), with ``clearance=True``
    ``before_clearance``/``after_clearance`` (M float32, meters, NaN = no object; object i is
    ``seg`` value i + 1), with ``metadata=True`` a ``meta`` dict of the pair's scalar fields.

    Filters select pairs by ``num_objects`` (an int or iterable of ints), ``difficulty``
    ("easy"/"difficult" or an iterable) and ``kinds`` (pairs whose scene holds any of these
    object kinds). ``transform`` is applied to the item dict and returns a dict.
    """

    def __init__(self, path: str | os.PathLike, *, color: bool = False, seg: bool = False,
                 clearance: bool = False, metadata: bool = False,
                 transform: Callable[[dict], dict] | None = None,
                 num_objects: int | Iterable[int] | None = None,
                 difficulty: str | Iterable[str] | None = None,
                 kinds: str | Iterable[str] | None = None):
        self.path = os.fspath(path)
        self.color, self.seg, self.clearance = color, seg, clearance
        self.metadata, self.transform = metadata, transform
        self.frame = pair_metadata(self.path)
        with schema.open_pairs(self.path) as f:
            self.scale_m = float(f["before/depth"].attrs["scale_m"])
            self.kind_names = json.loads(f.attrs["kinds"])
        keep = np.ones(len(self.frame), bool)
        if num_objects is not None:
            keep &= self.frame["scene_num_objects"].isin(_as_list(num_objects)).to_numpy()
        if difficulty is not None:
            wanted = _as_list(difficulty)
            unknown = set(wanted) - set(DIFFICULTIES)
            if unknown:
                raise ValueError(f"unknown difficulty {sorted(unknown)}; choose from {DIFFICULTIES}")
            keep &= self.frame["difficulty"].isin(wanted).to_numpy()
        if kinds is not None:
            wanted = set(_as_list(kinds))
            unknown = wanted - set(self.kind_names)
            if unknown:
                raise ValueError(f"unknown object kinds {sorted(unknown)}; the file has "
                                 f"{', '.join(self.kind_names)}")
            keep &= np.array([bool(wanted.intersection(k)) for k in self.frame["kinds"]])
        self.frame = self.frame[keep].reset_index(drop=True)
        self.indices = self.frame["pair"].to_numpy()
        self._labels = torch.from_numpy(self.frame["label"].to_numpy().astype(np.int64))
        self._file, self._pid, self._ds = None, None, {}

    def __len__(self) -> int:
        return len(self.indices)

    def _read(self, name: str, j: int) -> np.ndarray:
        """Pair ``j`` of dataset ``name``, through this process's own file handle."""
        if self._pid != os.getpid():
            self._file, self._pid, self._ds = schema.open_pairs(self.path), os.getpid(), {}
        ds = self._ds.get(name)
        if ds is None:
            ds = self._ds[name] = self._file[name]
        return ds[j]

    def __getstate__(self):
        state = self.__dict__.copy()
        # Never ship an open handle to a DataLoader worker: each process opens its own.
        state["_file"], state["_pid"], state["_ds"] = None, None, {}
        return state

    def _depth(self, name: str, j: int) -> torch.Tensor:
        return torch.from_numpy(self._read(name, j).astype(np.float32) * np.float32(self.scale_m))[None]

    def __getitem__(self, i: int) -> dict:
        if not -len(self) <= i < len(self):
            raise IndexError(f"pair {i} out of range for {len(self)} pairs")
        j = int(self.indices[i])
        item = {"before": self._depth("before/depth", j), "after": self._depth("after/depth", j),
                "label": self._labels[i], "index": j}
        if self.color:
            for when in ("before", "after"):
                item[f"{when}_color"] = torch.from_numpy(self._read(f"{when}/color", j)).permute(2, 0, 1)
        if self.seg:
            for when in ("before", "after"):
                item[f"{when}_seg"] = torch.from_numpy(self._read(f"{when}/seg", j).astype(np.int64))
        if self.clearance:
            for when in ("before", "after"):
                item[f"{when}_clearance"] = torch.from_numpy(self._read(f"objects/clearance_{when}", j))
        if self.metadata:
            item["meta"] = self.frame.iloc[i].to_dict()
        return self.transform(item) if self.transform else item

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
        self._file, self._pid, self._ds = None, None, {}


def _as_list(x) -> list:
    return [x] if isinstance(x, (str, int, np.integer)) else list(x)
