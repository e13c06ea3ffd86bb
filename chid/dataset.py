"""Serving CHID to PyTorch: :class:`PushPairs` (its metadata table is :mod:`chid.metadata`) and
:class:`PairBatches`, its batches read by threads.

The HDF5 handle is opened lazily, once per process, on first item access; a ``DataLoader`` with
``num_workers > 0`` therefore gives every worker its own handle. Reading an item reads only that
pair's chunks: the maps' chunks as stored, at their place in the file, decompressed outside the
GIL; the per-pair scalars through h5py. A ``DataLoader`` reads each batch through
:meth:`PushPairs.__getitems__`, with one h5py call per run of consecutive pairs and scalar field.
"""
from __future__ import annotations

import json
import os
import threading
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Iterable

import blosc
import numpy as np
import torch
from torch.utils.data import BatchSampler, Dataset, Subset, default_collate, get_worker_info

from chid import schema
from chid.config import DIFFICULTIES
from chid.metadata import pair_metadata, separation_change
from chid.sampler import BlockShuffleSampler

WHEN = ("before", "after")
# hdf5-blosc's compressor codes (the filter's 7th option)
BLOSC_CODECS = {0: "blosclz", 1: "lz4", 2: "lz4hc", 3: "snappy", 4: "zlib", 5: "zstd"}
# python-blosc then decompresses without holding the GIL, so threads decompress in parallel;
# one blosc thread per call, since it would start and stop its own threads on every call
blosc.set_releasegil(True)
blosc.set_nthreads(1)


class PushPairs(Dataset):
    """Before/after push pairs of a CHID file as a ``torch.utils.data.Dataset``.

    Each item is a dict with ``before`` and ``after`` (1 x S x S float32 tensors, heights above
    the table in meters), ``label`` (int64 tensor, 1 = separation) and ``index`` (the pair's row
    in the file); with ``color=True`` also ``before_color``/``after_color`` (3 x S x S uint8),
    with ``seg=True`` ``before_seg``/``after_seg`` (S x S int64), with ``clearance=True``
    ``before_clearance``/``after_clearance`` (M float32, meters, NaN = no object; object i is
    ``seg`` value i + 1), with ``delta=True`` ``delta`` (float32 tensor, the change of the
    separation score S after - S before, computed in float32 from ``separation/after`` and
    ``separation/before``), with ``metadata=True`` a ``meta`` dict of the pair's scalar fields.

    With ``depth_units=True``, ``before`` and ``after`` are the depth as stored instead: uint16
    units of ``scale_m`` (0.1 mm), half the bytes of float32 through a DataLoader's shared memory
    and on the way to a GPU; :meth:`meters` turns them into the float32 meters of the default
    items, exactly, wherever they are.

    Filters select pairs by ``num_objects`` (an int or iterable of ints), ``difficulty``
    ("easy"/"difficult" or an iterable) and ``kinds`` (pairs whose scene holds any of these
    object kinds). ``transform`` is applied to the item dict and returns a dict.
    """

    def __init__(self, path: str | os.PathLike, *, color: bool = False, seg: bool = False,
                 clearance: bool = False, delta: bool = False, metadata: bool = False,
                 depth_units: bool = False,
                 transform: Callable[[dict], dict] | None = None,
                 num_objects: int | Iterable[int] | None = None,
                 difficulty: str | Iterable[str] | None = None,
                 kinds: str | Iterable[str] | None = None):
        self.path = os.fspath(path)
        self.color, self.seg, self.clearance, self.delta = color, seg, clearance, delta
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
        self._deltas = torch.from_numpy(separation_change(self.frame))
        self._file, self._raw, self._pid, self._ds = None, None, None, {}
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self.indices)

    def meters(self, units: torch.Tensor) -> torch.Tensor:
        """Depth units (the items of ``depth_units=True``, any shape, on any device) -> float32
        heights in meters, equal to the default items' (one float32 multiplication)."""
        return units.to(torch.float32) * torch.tensor(self.scale_m, dtype=torch.float32,
                                                      device=units.device)

    def _dataset(self, name: str):
        """Dataset ``name`` of this process's own file handle (opened on first use)."""
        return self._entry(name)[0]

    def _entry(self, name: str):
        """(dataset ``name`` of this process's handle, the byte ranges of its chunks in the file
        when they are read as stored and decompressed here, else None: see :meth:`_read_rows`)."""
        if self._pid != os.getpid() or name not in self._ds:
            with self._lock:        # threads of one process open the file and datasets once
                if self._pid != os.getpid():
                    self.close()
                    raw = open(self.path, "rb", buffering=0)   # the chunks' bytes (os.pread)
                    self._file, self._raw = schema.open_pairs(self.path), raw
                    self._pid = os.getpid()
                if name not in self._ds:
                    ds = self._file[name]
                    self._ds[name] = (ds, _chunk_ranges(ds))
        return self._ds[name]

    def _read_rows(self, name: str, rows: np.ndarray, runs: list[tuple[int, int]],
                   out: np.ndarray | None = None) -> np.ndarray:
        """Rows ``rows`` of dataset ``name`` stacked in that order into ``out`` (default: a new
        array, or h5py's own for one run).

        The maps (one row per chunk, the schema's Blosc filter) are read chunk by chunk as
        stored, with ``os.pread`` at the chunk's place in the file, and decompressed by
        python-blosc; both release the GIL, so threads of one process read in parallel
        (:class:`PairBatches`). Other datasets are read through h5py, one call per run of
        consecutive rows (``runs``: (start, stop) in ``rows``).
        """
        ds, ranges = self._entry(name)
        if out is None and len(runs) == 1 and ranges is None:   # h5py's own array, no copy
            return ds[int(rows[0]):int(rows[0]) + len(rows)]
        if out is None:
            out = np.empty((len(rows), *ds.shape[1:]), ds.dtype)
        if ranges is not None and out.flags.c_contiguous:
            _decompress_rows(self._raw.fileno(), ranges, rows, out, f"{self.path}: {name}")
            return out
        for a, b in runs:   # a slice and a copy: faster than read_direct's selections
            out[a:b] = ds[int(rows[a]):int(rows[a]) + b - a]
        return out

    def __getstate__(self):
        state = self.__dict__.copy()
        # Never ship an open handle to a DataLoader worker: each process opens its own.
        state["_file"], state["_raw"], state["_pid"], state["_ds"] = None, None, None, {}
        del state["_lock"]
        return state

    def __setstate__(self, state):
        self.__dict__.update(state, _lock=threading.Lock())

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
        return self._batch(pos, rows, self._columns(rows, runs,
                                                    shared=get_worker_info() is not None))

    def _batch(self, pos: np.ndarray, rows: np.ndarray, columns: dict[str, torch.Tensor],
               **extra: torch.Tensor) -> dict[str, torch.Tensor]:
        """A batch's dict from its positions, file rows and map columns (:meth:`_columns`), in
        the items' key order, with ``extra`` fields after ``index``."""
        return {"before": columns.pop("before"), "after": columns.pop("after"),
                "label": self._labels[pos], "index": torch.from_numpy(rows.astype(np.int64)),
                **extra, **self._scalars(pos), **columns}

    def _scalars(self, pos) -> dict[str, torch.Tensor]:
        """The optional per-pair scalars of the pairs at positions ``pos`` (an int or an
        array): ``delta`` with ``delta=True``, else nothing."""
        return {"delta": self._deltas[pos]} if self.delta else {}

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
        return pos, rows, _runs(rows)

    def _fields(self) -> list[tuple[str, str, torch.dtype]]:
        """(item key, dataset, item dtype) of the map fields these items carry, in key order."""
        depth = torch.uint16 if self.depth_units else torch.float32
        fields = [(w, f"{w}/depth", depth) for w in WHEN]
        fields += [(f"{w}_color", f"{w}/color", torch.uint8) for w in WHEN if self.color]
        fields += [(f"{w}_seg", f"{w}/seg", torch.int64) for w in WHEN if self.seg]
        fields += [(f"{w}_clearance", f"objects/clearance_{w}", torch.float32)
                   for w in WHEN if self.clearance]
        return fields

    def _empty(self, k: int, shared: bool, pinned: bool = False) -> dict[str, torch.Tensor]:
        """Uninitialised (K, *stored row shape) tensors of every field, in the items' dtypes;
        with ``shared`` in shared memory, as ``default_collate`` allocates in a worker, so that
        the file's rows land where the loader sends them from; with ``pinned`` in page-locked
        memory, for asynchronous copies to a GPU."""
        buffers = {}
        for key, name, dtype in self._fields():
            shape = (k, *self._dataset(name).shape[1:])
            if pinned:
                buffers[key] = torch.empty(shape, dtype=dtype, pin_memory=True)
                continue
            if not shared:   # numpy's memory: freed pages come back without new page faults
                buffers[key] = torch.from_numpy(np.empty(shape, _NUMPY[dtype]))
                continue
            t = torch.empty(0, dtype=dtype)   # default_collate's way to a shared tensor
            buffers[key] = t.new(t._typed_storage()._new_shared(int(np.prod(shape)))).resize_(shape)
        return buffers

    def _fill(self, rows: np.ndarray, runs, buffers: dict[str, torch.Tensor]) -> None:
        """Read the fields of file rows ``rows`` into ``buffers`` (of :meth:`_empty`)."""
        for key, name, dtype in self._fields():
            out = buffers[key].numpy()
            if out.dtype == self._dataset(name).dtype:     # as stored, read in place
                self._read_rows(name, rows, runs, out=out)
            elif key in WHEN:                              # float32 meters: one multiplication
                np.multiply(self._read_rows(name, rows, runs), np.float32(self.scale_m),
                            out=out, dtype=np.float32)
            else:
                np.copyto(out, self._read_rows(name, rows, runs))

    @staticmethod
    def _layout(buffers: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The buffers of :meth:`_empty` in the items' layout: depth (K, 1, S, S), color
        (K, 3, S, S) views of the stored (K, S, S, 3)."""
        return {key: (values[:, None] if key in WHEN else
                      values.permute(0, 3, 1, 2) if key.endswith("_color") else values)
                for key, values in buffers.items()}

    def _columns(self, rows: np.ndarray, runs, shared: bool) -> dict[str, torch.Tensor]:
        """The map fields of ``rows`` as (K, ...) tensors in the items' key order and layout;
        with ``shared`` in shared memory (:meth:`_empty`)."""
        buffers = self._empty(len(rows), shared)
        self._fill(rows, runs, buffers)
        return self._layout(buffers)

    def _items(self, positions) -> list[dict]:
        pos, rows, runs = self._locate(positions)
        if not len(pos):
            return []
        columns = self._columns(rows, runs, shared=False)
        items = []
        for k, (i, j) in enumerate(zip(pos.tolist(), rows.tolist())):
            item = {"before": columns["before"][k], "after": columns["after"][k],
                    "label": self._labels[i], "index": j, **self._scalars(i),
                    **{name: values[k] for name, values in columns.items()
                       if name not in ("before", "after")}}
            if self.metadata:
                item["meta"] = self.frame.iloc[i].to_dict()
            items.append(self.transform(item) if self.transform else item)
        return items

    def close(self) -> None:
        if self._file is not None and self._pid == os.getpid():
            self._file.close()
            self._raw.close()
        self._file, self._raw, self._pid, self._ds = None, None, None, {}


_NUMPY = {torch.uint16: np.uint16, torch.float32: np.float32, torch.uint8: np.uint8,
          torch.int64: np.int64}


def _runs(rows: np.ndarray) -> list[tuple[int, int]]:
    """The runs of consecutive values in ``rows`` as (start, stop) positions in it."""
    if len(rows) < 2:
        return [(0, len(rows))] if len(rows) else []
    cut = (np.flatnonzero(np.diff(rows) != 1) + 1).tolist()
    return list(zip([0, *cut], [*cut, len(rows)]))


def _chunk_ranges(ds) -> np.ndarray | None:
    """(N, 3) int64 (byte offset, stored size, HDF5 filter mask) of each row's chunk of ``ds``
    when its rows can be read as stored and decompressed here: one row per chunk, every chunk
    written, the schema's Blosc filter alone, a plain file without a user block; else None."""
    plist, f = ds.id.get_create_plist(), ds.file
    if (ds.chunks != (1, *ds.shape[1:]) or plist.get_nfilters() != 1
            or plist.get_filter(0)[0] != schema.BLOSC_FILTER_ID or f.driver != "sec2"
            or f.userblock_size != 0 or not hasattr(ds.id, "chunk_iter")):
        return None
    options = plist.get_filter(0)[2]     # hdf5-blosc: (..., clevel, shuffle, compressor code)
    codec = BLOSC_CODECS.get(options[6] if len(options) > 6 else 0)
    if codec not in blosc.compressor_list():      # e.g. snappy, absent from python-blosc's wheel
        return None
    ranges = np.full((ds.shape[0], 3), -1, np.int64)

    def visit(info):
        ranges[info.chunk_offset[0]] = (info.byte_offset, info.size, info.filter_mask)

    ds.id.chunk_iter(visit)
    return ranges if (ranges[:, 0] >= 0).all() else None


def _decompress_rows(fd: int, ranges: np.ndarray, rows: np.ndarray, out: np.ndarray,
                     what: str) -> None:
    """File rows ``rows`` into the C-contiguous ``out``: each row's chunk read as stored from
    the file ``fd`` at its ``ranges`` entry (:func:`_chunk_ranges`) and decompressed by
    python-blosc straight into its row of ``out``, both outside the GIL. A chunk whose header
    (its first 16 bytes) does not describe exactly one row is refused before anything is
    written."""
    size, stride = (out[0].nbytes, out.strides[0]) if len(out) else (0, 0)
    address = out.ctypes.data
    for k, (offset, stored, mask) in enumerate(ranges[rows].tolist()):
        raw = os.pread(fd, stored, offset)
        if mask & 1:          # HDF5 stored this chunk unfiltered (the filter is optional)
            if len(raw) != size:
                raise OSError(f"{what}: chunk {int(rows[k])} holds {len(raw)} bytes, not one "
                              f"row of {size}")
            out[k] = np.frombuffer(raw, out.dtype).reshape(out.shape[1:])
            continue
        nbytes, cbytes, _ = blosc.get_cbuffer_sizes(raw) if len(raw) >= 16 else (-1, -1, -1)
        if nbytes != size or cbytes != len(raw):
            raise OSError(f"{what}: chunk {int(rows[k])} is not one Blosc-compressed row of "
                          f"{size} bytes")
        blosc.decompress_ptr(raw, address + k * stride)


def _as_list(x) -> list:
    return [x] if isinstance(x, (str, int, np.integer)) else list(x)


class PairBatches:
    """Batches of a :class:`PushPairs` (or a ``Subset`` of one) read by threads of this
    process: the loader that keeps a GPU fed (docs/benchmarks.md#loading).

    Each batch is ``pairs[positions]`` for the next ``batch_size`` positions of ``sampler``,
    with ``position`` (int64) beside ``index``: the positions in ``pairs``
    (default: a plain shuffle, :class:`chid.sampler.BlockShuffleSampler` of blocks of 1 with
    ``seed``, which also splits the epoch between the ranks of an initialised process group).
    The batch's pairs are shared out among ``threads`` threads, which read the maps' chunks as
    stored and decompress them outside the GIL straight into the batch's tensors; up to
    ``prefetch`` batches are read ahead while the caller works on the last. With ``pin_memory``
    (needs CUDA) the batches are read straight into page-locked memory, as a DataLoader's
    ``pin_memory`` would copy them, so that ``.to(device, non_blocking=True)`` is asynchronous.

    Unlike ``DataLoader(num_workers=W)``, nothing crosses a process boundary: a worker process
    writes every batch into fresh shared memory, whose pages cost this machine about as much as
    the read itself. Since a pair costs one read per map however the batch is drawn, a plain
    shuffle costs nothing here, where runs of consecutive pairs helped the workers a little.
    Items with per-item work (``transform``, ``metadata``) need a ``DataLoader``.
    """

    def __init__(self, pairs, batch_size: int = 64, *, sampler=None, shuffle: bool = True,
                 seed: int = 0, drop_last: bool = False, threads: int = 2, prefetch: int = 2,
                 pin_memory: bool = False):
        self.base, self.positions = _base_pairs(pairs)
        if self.base.transform is not None or self.base.metadata:
            raise ValueError("PairBatches reads whole batches; items with a transform or "
                             "metadata need a DataLoader")
        if batch_size < 1 or threads < 1 or prefetch < 1:
            raise ValueError(f"batch_size, threads and prefetch must be at least 1, got "
                             f"{batch_size}, {threads}, {prefetch}")
        self.sampler = sampler if sampler is not None else BlockShuffleSampler(
            range(len(self.positions)), 1, shuffle=shuffle, seed=seed)
        self.batch_size, self.drop_last = batch_size, drop_last
        self.threads, self.prefetch, self.pin_memory = threads, prefetch, pin_memory

    def __len__(self) -> int:
        return len(BatchSampler(self.sampler, self.batch_size, self.drop_last))

    def set_epoch(self, epoch: int) -> None:
        """The epoch whose order the sampler serves next (as ``DistributedSampler.set_epoch``)."""
        if hasattr(self.sampler, "set_epoch"):
            self.sampler.set_epoch(epoch)

    def __iter__(self):
        batches = iter(BatchSampler(self.sampler, self.batch_size, self.drop_last))
        pool = ThreadPoolExecutor(self.threads, thread_name_prefix="chid-read")
        try:
            pending = deque()
            for positions in batches:
                pending.append(self._submit(pool, positions))
                if len(pending) > self.prefetch:
                    yield self._finish(*pending.popleft())
            while pending:
                yield self._finish(*pending.popleft())
        finally:      # a loop left early: drop the batches not yet begun, wait for the rest
            pool.shutdown(wait=True, cancel_futures=True)

    def _submit(self, pool: ThreadPoolExecutor, positions):
        positions = np.asarray(positions, np.int64)
        pos, rows, _ = self.base._locate(self.positions[positions])
        buffers = self.base._empty(len(rows), shared=False, pinned=self.pin_memory)
        futures = []
        for part in np.array_split(np.arange(len(rows)), min(self.threads, len(rows))):
            a, b = int(part[0]), int(part[-1]) + 1
            futures.append(pool.submit(self.base._fill, rows[a:b], _runs(rows[a:b]),
                                       {key: values[a:b] for key, values in buffers.items()}))
        return positions, pos, rows, buffers, futures

    def _finish(self, positions, pos, rows, buffers, futures) -> dict[str, torch.Tensor]:
        for future in futures:
            future.result()
        return self.base._batch(pos, rows, self.base._layout(buffers),
                                position=torch.from_numpy(positions))


def _base_pairs(pairs) -> tuple[PushPairs, np.ndarray]:
    """(the PushPairs under ``pairs``, the positions in it of ``pairs``' items), through any
    nesting of ``Subset``."""
    if isinstance(pairs, PushPairs):
        return pairs, np.arange(len(pairs))
    if isinstance(pairs, Subset):
        base, positions = _base_pairs(pairs.dataset)
        return base, positions[np.asarray(pairs.indices, np.int64)]
    raise TypeError(f"PairBatches reads a chid.PushPairs or a Subset of one, not "
                    f"{type(pairs).__name__}")
