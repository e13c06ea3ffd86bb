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
from torch.utils.data import Dataset, default_collate, get_worker_info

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

    With ``depth_units=True``, ``before`` and ``after`` are the depth as stored instead: uint16
    units of ``scale_m`` (0.1 mm), half the bytes of float32 through a DataLoader's shared memory
    and on the way to a GPU; :meth:`meters` turns them into the float32 meters of the default
    items, exactly, wherever they are.

    Filters select pairs by ``num_objects`` (an int or iterable of ints), ``difficulty``
    ("easy"/"difficult" or an iterable) and ``kinds`` (pairs whose scene holds any of these
    object kinds). ``transform`` is applied to the item dict and returns a dict.
    """

    def __init__(self, path: str | os.PathLike, *, color: bool = False, seg: bool = False,
                 clearance: bool = False, metadata: bool = False, depth_units: bool = False,
                 transform: Callable[[dict], dict] | None = None,
                 num_objects: int | Iterable[int] | None = None,
                 difficulty: str | Iterable[str] | None = None,
                 kinds: str | Iterable[str] | None = None):
        self.path = os.fspath(path)
        self.color, self.seg, self.clearance = color, seg, clearance
        self.metadata, self.transform, self.depth_units = metadata, transform, depth_units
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

    def meters(self, units: torch.Tensor) -> torch.Tensor:
        """Depth units (the items of ``depth_units=True``, any shape, on any device) -> float32
        heights in meters, equal to the default items' (one float32 multiplication)."""
        return units.to(torch.float32) * torch.tensor(self.scale_m, dtype=torch.float32,
                                                      device=units.device)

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
                   out: np.ndarray | None = None) -> np.ndarray:
        """Rows ``rows`` of dataset ``name`` stacked in that order into ``out`` (default: a
        buffer of this process that the next call overwrites, for data converted at once),
        with one h5py call per run of consecutive rows (``runs``: (start, stop) in ``rows``)."""
        ds = self._dataset(name)
        if out is None and len(runs) == 1:     # one run: h5py's own array, no copy
            return ds[int(rows[0]):int(rows[0]) + len(rows)]
        if out is None:
            out = self._scratch.get(name)
            if out is None or len(out) < len(rows):
                out = self._scratch[name] = np.empty((len(rows), *ds.shape[1:]), ds.dtype)
            out = out[:len(rows)]
        for a, b in runs:   # a slice and a copy: faster than read_direct's selections
            out[a:b] = ds[int(rows[a]):int(rows[a]) + b - a]
        return out

    def __getstate__(self):
        state = self.__dict__.copy()
        # Never ship an open handle to a DataLoader worker: each process opens its own.
        state["_file"], state["_pid"], state["_ds"], state["_scratch"] = None, None, {}, {}
        return state

    def __getitem__(self, i):
        """Item ``i``; or, for a list or array of positions, their batch: the items' fields
        stacked (``default_collate`` of :meth:`__getitems__`), read straight into shared memory
        inside a DataLoader worker. For ``DataLoader(pairs, batch_size=None,
        sampler=BatchSampler(...))``, the loader that copies the maps least."""
        if isinstance(i, torch.Tensor) and i.ndim == 0:
            i = int(i)
        if isinstance(i, (int, np.integer)):
            return self._items([i])[0]
        if self.transform is not None or self.metadata:   # per-item work: collate the items
            return default_collate(self._items(i))
        pos, rows, runs = self._locate(i)
        columns = self._columns(rows, runs, shared=get_worker_info() is not None)
        return {"before": columns.pop("before"), "after": columns.pop("after"),
                "label": self._labels[pos], "index": torch.from_numpy(rows.astype(np.int64)),
                **columns}

    def __getitems__(self, positions) -> list[dict]:
        """The items at ``positions``, in that order, equal to ``[self[i] for i in positions]``.

        Runs of consecutive pairs in the file are read with one h5py call per field, so a batch
        of a few runs (:class:`chid.sampler.BlockShuffleSampler`) costs a few calls instead of
        one per pair; ``DataLoader`` calls this with each batch's indices.
        """
        return self._items(positions)

    def _locate(self, positions) -> tuple[np.ndarray, np.ndarray, list[tuple[int, int]]]:
        """(positions in 0..len-1, their file rows, the runs of consecutive rows as (start,
        stop) positions in that list)."""
        n = len(self)
        pos = np.asarray(positions, dtype=np.int64).reshape(-1)
        if len(pos) and (pos.min() < -n or pos.max() >= n):
            bad = pos[(pos < -n) | (pos >= n)]
            raise IndexError(f"pair {int(bad[0])} out of range for {n} pairs")
        pos = pos % max(n, 1)
        rows = self.indices[pos]
        if len(rows) < 2:
            return pos, rows, [(0, len(rows))] if len(rows) else []
        cut = (np.flatnonzero(np.diff(rows) != 1) + 1).tolist()
        return pos, rows, list(zip([0, *cut], [*cut, len(rows)]))

    def _columns(self, rows: np.ndarray, runs, shared: bool) -> dict[str, torch.Tensor]:
        """The map fields of ``rows`` as (K, ...) tensors in the items' key order; with
        ``shared`` allocated in shared memory, as ``default_collate`` does in a worker, so that
        the file's rows land where the loader sends them from."""
        k = len(rows)

        def empty(name: str, dtype: torch.dtype, shape=None) -> torch.Tensor:
            shape = (k, *(shape or self._dataset(name).shape[1:]))
            if not shared:   # numpy's memory: freed pages come back without new page faults
                return torch.from_numpy(np.empty(shape, _NUMPY[dtype]))
            t = torch.empty(0, dtype=dtype)   # default_collate's way to a shared tensor
            return t.new(t._typed_storage()._new_shared(int(np.prod(shape)))).resize_(shape)

        columns = {}
        for when in ("before", "after"):
            name = f"{when}/depth"
            if self.depth_units:            # uint16 as stored, read in place
                depth = empty(name, torch.uint16)
                self._read_rows(name, rows, runs, out=depth.numpy())
            else:                           # float32 meters: one multiplication
                depth = empty(name, torch.float32)
                np.multiply(self._read_rows(name, rows, runs), np.float32(self.scale_m),
                            out=depth.numpy(), dtype=np.float32)
            columns[when] = depth[:, None]
        for when in ("before", "after") if self.color else ():
            color = empty(f"{when}/color", torch.uint8)
            self._read_rows(f"{when}/color", rows, runs, out=color.numpy())
            columns[f"{when}_color"] = color.permute(0, 3, 1, 2)
        for when in ("before", "after") if self.seg else ():
            seg = empty(f"{when}/seg", torch.int64)
            np.copyto(seg.numpy(), self._read_rows(f"{when}/seg", rows, runs))
            columns[f"{when}_seg"] = seg
        for when in ("before", "after") if self.clearance else ():
            name = f"objects/clearance_{when}"
            clearance = empty(name, torch.float32)
            self._read_rows(name, rows, runs, out=clearance.numpy())
            columns[f"{when}_clearance"] = clearance
        return columns

    def _items(self, positions) -> list[dict]:
        pos, rows, runs = self._locate(positions)
        if not len(pos):
            return []
        columns = self._columns(rows, runs, shared=False)
        items = []
        for k, (i, j) in enumerate(zip(pos.tolist(), rows.tolist())):
            item = {"before": columns["before"][k], "after": columns["after"][k],
                    "label": self._labels[i], "index": j,
                    **{name: values[k] for name, values in columns.items()
                       if name not in ("before", "after")}}
            if self.metadata:
                item["meta"] = self.frame.iloc[i].to_dict()
            items.append(self.transform(item) if self.transform else item)
        return items

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
        self._file, self._pid, self._ds, self._scratch = None, None, {}, {}


_NUMPY = {torch.uint16: np.uint16, torch.float32: np.float32, torch.uint8: np.uint8,
          torch.int64: np.int64}


def _as_list(x) -> list:
    return [x] if isinstance(x, (str, int, np.integer)) else list(x)
