"""Serving CHID to PyTorch: :class:`PushPairs` (its metadata table is :mod:`chid.metadata`).

The HDF5 handle is opened lazily, once per process, on first item access; a ``DataLoader`` with
``num_workers > 0`` therefore gives every worker its own handle. Reading an item reads only that
pair's chunks. A ``DataLoader`` reads each batch through :meth:`PushPairs.__getitems__`, one h5py
call per run of consecutive pairs and field: with :class:`chid.sampler.BlockShuffleSampler`
a batch is a few such runs.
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
        self._file, self._pid, self._ds, self._scratch = None, None, {}, {}

    def __len__(self) -> int:
        return len(self.indices)

    def _dataset(self, name: str):
        """Dataset ``name`` of this process's own file handle (opened on first use)."""
        if self._pid != os.getpid():
            self._file, self._pid, self._ds = schema.open_pairs(self.path), os.getpid(), {}
            self._scratch = {}
        ds = self._ds.get(name)
        if ds is None:
            ds = self._ds[name] = self._file[name]
        return ds

    def _read_rows(self, name: str, rows: np.ndarray, runs: list[tuple[int, int]],
                   scratch: bool = False) -> np.ndarray:
        """Rows ``rows`` of dataset ``name`` stacked in that order, one h5py call per run of
        consecutive rows (``runs``: (start, stop) positions in ``rows``). With ``scratch`` the
        rows land in a buffer of this process that the next call overwrites (for data that is
        converted at once): fresh pages cost more than the copy."""
        ds = self._dataset(name)
        shape = (len(rows), *ds.shape[1:])
        if scratch:
            buf = self._scratch.get(name)
            if buf is None or len(buf) < len(rows):
                buf = self._scratch[name] = np.empty(shape, ds.dtype)
            out = buf[:len(rows)]
        else:
            out = np.empty(shape, ds.dtype)
        for a, b in runs:
            ds.read_direct(out, np.s_[int(rows[a]):int(rows[a]) + b - a], np.s_[a:b])
        return out

    def __getstate__(self):
        state = self.__dict__.copy()
        # Never ship an open handle to a DataLoader worker: each process opens its own.
        state["_file"], state["_pid"], state["_ds"], state["_scratch"] = None, None, {}, {}
        return state

    def __getitem__(self, i: int) -> dict:
        return self._items([i])[0]

    def __getitems__(self, positions) -> list[dict]:
        """The items at ``positions``, in that order, equal to ``[self[i] for i in positions]``.

        Runs of consecutive pairs in the file are read with one h5py call per field, so a batch
        of a few runs (:class:`chid.sampler.BlockShuffleSampler`) costs a few calls instead of
        one per pair; ``DataLoader`` calls this with each batch's indices.
        """
        return self._items(positions)

    def _items(self, positions) -> list[dict]:
        n = len(self)
        pos = np.asarray(positions, dtype=np.int64).reshape(-1)
        if not len(pos):
            return []
        bad = pos[(pos < -n) | (pos >= n)]
        if len(bad):
            raise IndexError(f"pair {int(bad[0])} out of range for {n} pairs")
        pos = pos % n
        rows = self.indices[pos]
        cut = np.flatnonzero(np.diff(rows) != 1) + 1
        runs = list(zip([0, *cut.tolist()], [*cut.tolist(), len(rows)]))
        scale = np.float32(self.scale_m)

        def depth(name):   # uint16 units -> float32 meters, (K, 1, S, S)
            return torch.from_numpy(np.multiply(self._read_rows(name, rows, runs, scratch=True),
                                                scale, dtype=np.float32))[:, None]

        before, after = depth("before/depth"), depth("after/depth")
        extra = {}   # the optional fields, (K, ...) each, in the per-item order of the docstring
        for when in ("before", "after") if self.color else ():
            extra[f"{when}_color"] = torch.from_numpy(
                self._read_rows(f"{when}/color", rows, runs)).permute(0, 3, 1, 2)
        for when in ("before", "after") if self.seg else ():
            extra[f"{when}_seg"] = torch.from_numpy(
                self._read_rows(f"{when}/seg", rows, runs, scratch=True).astype(np.int64))
        for when in ("before", "after") if self.clearance else ():
            extra[f"{when}_clearance"] = torch.from_numpy(
                self._read_rows(f"objects/clearance_{when}", rows, runs))
        items = []
        for k, (i, j) in enumerate(zip(pos.tolist(), rows.tolist())):
            item = {"before": before[k], "after": after[k], "label": self._labels[i], "index": j,
                    **{name: values[k] for name, values in extra.items()}}
            if self.metadata:
                item["meta"] = self.frame.iloc[i].to_dict()
            items.append(self.transform(item) if self.transform else item)
        return items

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
        self._file, self._pid, self._ds, self._scratch = None, None, {}, {}


def _as_list(x) -> list:
    return [x] if isinstance(x, (str, int, np.integer)) else list(x)
