import os

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

import chid
from chid.metadata import pair_metadata
from chid.schema import DEPTH_SCALE_M, open_pairs


def test_items_are_depth_pairs_in_meters(small_file):
    ds = chid.PushPairs(small_file)
    assert len(ds) == 24
    item = ds[5]
    assert item["before"].shape == (1, 224, 224) and item["before"].dtype == torch.float32
    with open_pairs(small_file) as f:
        raw = f["after/depth"][5]
        label = int(f["label"][5])
    assert torch.allclose(item["after"], torch.from_numpy(raw * np.float32(DEPTH_SCALE_M))[None])
    assert item["label"].item() == label and item["index"] == 5
    assert 0.0 <= float(item["before"].min()) and float(item["before"].max()) < 0.4
    with pytest.raises(IndexError):
        ds[24]


def test_optional_color_seg_metadata_and_transform(small_file):
    def flip(item):
        item["before"] = item["before"].flip(-1)
        return item

    ds = chid.PushPairs(small_file, color=True, seg=True, clearance=True, metadata=True,
                        transform=flip)
    item = ds[0]
    plain = chid.PushPairs(small_file)[0]
    assert torch.equal(item["before"], plain["before"].flip(-1))
    assert item["before_color"].shape == (3, 224, 224) and item["before_color"].dtype == torch.uint8
    assert item["after_seg"].shape == (224, 224)
    assert int(item["after_seg"].max()) <= item["meta"]["scene_num_objects"]
    assert set(item["meta"]) >= {"label", "scene_id", "difficulty", "kinds"}
    n = item["meta"]["scene_num_objects"]
    clearance = item["after_clearance"].numpy()
    assert np.isfinite(clearance[:n]).all() and np.isnan(clearance[n:]).all()


def test_dataloader_with_workers_sees_every_pair_once(small_file):
    ds = chid.PushPairs(small_file)
    loader = DataLoader(ds, batch_size=5, num_workers=2, shuffle=True,
                        generator=torch.Generator().manual_seed(0))
    seen = torch.cat([batch["index"] for batch in loader])
    assert sorted(seen.tolist()) == list(range(24))
    assert ds._file is None  # the parent never opened a handle the workers could inherit


def test_filters(small_file):
    meta = pair_metadata(small_file)
    assert list(meta["pair"]) == list(range(24))
    n = int(meta["scene_num_objects"].iloc[0])
    by_n = chid.PushPairs(small_file, num_objects=n)
    assert len(by_n) == (meta["scene_num_objects"] == n).sum() > 0
    assert all(by_n[i]["index"] in set(meta.index[meta["scene_num_objects"] == n])
               for i in range(len(by_n)))
    for level in ("easy", "difficult"):
        assert len(chid.PushPairs(small_file, difficulty=level)) == (meta["difficulty"] == level).sum()
    kind = meta["kinds"].iloc[0][0]
    with_kind = chid.PushPairs(small_file, kinds=kind)
    assert len(with_kind) == sum(kind in k for k in meta["kinds"]) > 0
    with pytest.raises(ValueError, match="unknown object kinds"):
        chid.PushPairs(small_file, kinds="teapot")
    with pytest.raises(ValueError, match="unknown difficulty"):
        chid.PushPairs(small_file, difficulty="medium")


def _read_bytes() -> int:
    with open("/proc/self/io") as f:
        return int(next(line for line in f if line.startswith("rchar")).split()[1])


@pytest.mark.skipif(not os.path.exists("/proc/self/io"), reason="needs Linux /proc")
def test_reading_a_few_pairs_reads_a_small_part_of_the_file(small_file):
    ds = chid.PushPairs(small_file)
    before = _read_bytes()
    for i in (0, 7, 13):
        ds[i]
    read = _read_bytes() - before
    assert read < 0.25 * os.path.getsize(small_file)


def _identical(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Same dtype, shape and values, NaN where the other has NaN."""
    return a.dtype == b.dtype and a.shape == b.shape and torch.equal(
        torch.nan_to_num(a, nan=-1.0) if a.is_floating_point() else a,
        torch.nan_to_num(b, nan=-1.0) if b.is_floating_point() else b)


def _runs(order) -> int:
    """Number of runs of consecutive indices in ``order``."""
    return 1 + sum(b != a + 1 for a, b in zip(order, order[1:]))


@pytest.mark.parametrize("n, block", [(24, 8), (103, 8), (50, 1), (5, 16)])
def test_block_sampler_covers_every_index_once_per_epoch_in_runs(n, block):
    from chid.sampler import BlockShuffleSampler

    sampler = BlockShuffleSampler(range(n), block, seed=4)
    epochs = [list(sampler) for _ in range(3)]        # each pass moves on to the next epoch
    for order in epochs:
        assert sorted(order) == list(range(n)) and len(sampler) == n
        assert _runs(order) <= -(-n // block) + 1     # whole blocks, one cut by the offset
    if n > block:
        assert epochs[0] != epochs[1] != epochs[2]
    again = BlockShuffleSampler(range(n), block, seed=4)
    assert [list(again) for _ in range(3)] == epochs            # seeded: the same epochs
    again.set_epoch(1)
    assert list(again) == epochs[1] == sampler.epoch_order(1)   # an epoch on its own
    if n > 2 * block:
        assert list(BlockShuffleSampler(range(n), block, seed=5)) != epochs[0]
    assert list(BlockShuffleSampler(range(n), block, shuffle=False)) == list(range(n))


def test_block_sampler_splits_ranks_like_distributed_sampler():
    from torch.utils.data import DistributedSampler

    from chid.sampler import BlockShuffleSampler

    n, world = 103, 3
    for drop_last in (False, True):
        parts = [BlockShuffleSampler(range(n), 8, seed=1, num_replicas=world, rank=r,
                                     drop_last=drop_last) for r in range(world)]
        reference = DistributedSampler(range(n), num_replicas=world, rank=0, drop_last=drop_last)
        orders = [list(p) for p in parts]
        assert {len(o) for o in orders} == {len(reference)} == {len(parts[0])}
        order = parts[0].epoch_order(0)
        assert sum(orders, []) == (order + order)[:world * len(reference)]   # contiguous stretches
        if drop_last:
            assert len(set(sum(orders, []))) == world * len(reference) == 102    # disjoint
        else:
            assert set(sum(orders, [])) == set(range(n))                          # all, 2 padded
    with pytest.raises(ValueError, match="block_size"):
        BlockShuffleSampler(range(n), 0)


def test_batched_reads_equal_per_item_reads_and_the_file(small_file):
    meta = pair_metadata(small_file)
    ds = chid.PushPairs(small_file, color=True, seg=True, clearance=True, metadata=True,
                        difficulty="easy")      # a filter: the file rows have gaps
    assert 4 <= len(ds) < 24 and (np.diff(ds.indices) > 1).any()
    positions = [0, 1, 2, 3, len(ds) - 1, 2, -1, 1, 0]   # runs, a gap, back, repeats, negative
    batch = ds.__getitems__(positions)
    assert len(batch) == len(positions)
    with open_pairs(small_file) as f:
        for pos, item in zip(positions, batch):
            single = ds[pos]
            assert list(item) == list(single)
            for key, value in single.items():
                if isinstance(value, torch.Tensor):
                    assert _identical(value, item[key]), key
                else:
                    assert value == item[key], key
            j = int(ds.indices[pos])
            assert item["index"] == j and item["meta"]["pair"] == j
            raw = f["before/depth"][j].astype(np.float32) * np.float32(DEPTH_SCALE_M)
            assert torch.equal(item["before"], torch.from_numpy(raw)[None])
            assert torch.equal(item["after_color"], torch.from_numpy(f["after/color"][j]).permute(2, 0, 1))
            assert torch.equal(item["before_seg"], torch.from_numpy(f["before/seg"][j].astype(np.int64)))
            np.testing.assert_array_equal(item["after_clearance"].numpy(), f["objects/clearance_after"][j])
            assert item["label"].item() == int(f["label"][j]) == meta["label"][j]
    assert ds.__getitems__([]) == []
    with pytest.raises(IndexError, match="out of range"):
        ds.__getitems__([0, len(ds)])


def test_maps_are_read_as_stored_chunks_and_the_rest_one_h5py_call_per_run(small_file,
                                                                            monkeypatch):
    import h5py

    ds = chid.PushPairs(small_file, color=True, seg=True, clearance=True)
    assert all(ds._entry(f"{w}/{m}")[1] is not None for w in ("before", "after")
               for m in ("depth", "color", "seg"))
    calls = []
    getitem = h5py.Dataset.__getitem__
    monkeypatch.setattr(h5py.Dataset, "__getitem__",
                        lambda self, *a, **k: calls.append(self.name) or getitem(self, *a, **k))
    assert len(ds.__getitems__(list(range(4, 20)))) == 16
    assert sorted(calls) == ["/objects/clearance_after", "/objects/clearance_before"]
    calls.clear()
    ds.__getitems__([3, 4, 5, 10, 11, 0])                    # three runs
    assert len(calls) == 6


def _copy_with_depth_filter(src, dst, **filter) -> None:
    import h5py

    with h5py.File(src, "r") as f, h5py.File(dst, "w") as g:
        for key in f:
            f.copy(key, g)
        g.attrs.update(f.attrs)
        depth = f["before/depth"]
        del g["before/depth"]
        out = g.create_dataset("before/depth", data=depth[:], chunks=depth.chunks, **filter)
        out.attrs.update(depth.attrs)


@pytest.mark.parametrize("how", ["gzip", "blosc-snappy"])
def test_maps_of_another_filter_or_codec_read_through_h5py_alike(small_file, tmp_path, how):
    import hdf5plugin

    other = tmp_path / "other.h5"
    _copy_with_depth_filter(small_file, other, **(dict(compression="gzip") if how == "gzip" else
                                                  hdf5plugin.Blosc(cname="snappy")))
    ds, ref = chid.PushPairs(other), chid.PushPairs(small_file)
    assert ds._entry("before/depth")[1] is None and ds._entry("after/depth")[1] is not None
    positions = [7, 8, 9, 2, 0]
    got, expected = ds[positions], ref[positions]
    assert all(_identical(got[key], expected[key]) for key in expected)


def test_chunk_reads_check_sizes_and_copy_unfiltered_chunks(tmp_path):
    from chid.dataset import _decompress_rows

    row = np.arange(12, dtype=np.uint16).reshape(3, 4)
    path = tmp_path / "bytes"
    path.write_bytes(b"\x02\x01\x00\x02" + row.tobytes())
    out = np.zeros((1, 3, 4), np.uint16)
    with open(path, "rb") as f:
        _decompress_rows(f.fileno(), np.array([[4, 24, 1]]), np.array([0]), out, "x")  # unfiltered
        assert (out[0] == row).all()
        out[:] = 7
        for ranges in ([[4, 20, 1]], [[0, 4, 0]], [[0, 28, 0]]):   # short, <16 bytes, not Blosc
            with pytest.raises(OSError, match="x: chunk 0"):
                _decompress_rows(f.fileno(), np.array(ranges), np.array([0]), out, "x")
            assert (out == 7).all()


def test_threads_opening_a_fresh_reader_at_once_share_one_handle(small_file):
    from concurrent.futures import ThreadPoolExecutor

    expected = chid.PushPairs(small_file)[[3, 4, 20]]
    for _ in range(10):
        ds = chid.PushPairs(small_file, color=True)
        with ThreadPoolExecutor(3) as pool:
            batches = list(pool.map(lambda _: ds[[3, 4, 20]], range(3)))
        assert all(torch.equal(b["before"], expected["before"]) for b in batches)


def test_a_chunk_whose_header_lies_is_refused_before_it_is_written(small_file, tmp_path):
    import shutil

    bad = tmp_path / "bad.h5"
    shutil.copy(small_file, bad)
    ranges = chid.PushPairs(small_file)._entry("after/depth")[1]
    offset = int(ranges[2, 0])
    with open(bad, "r+b") as f:           # Blosc header bytes 4-7: the uncompressed size
        f.seek(offset + 4)
        f.write((2 * 224 * 224 * 2).to_bytes(4, "little"))
    ds = chid.PushPairs(bad)
    ds[1]
    with pytest.raises(OSError, match=r"after/depth: chunk 2 is not one Blosc-compressed row"):
        ds[2]


@pytest.mark.parametrize("options", [{}, dict(color=True, seg=True, clearance=True, depth_units=True,
                                              delta=True)])
def test_pair_batches_are_the_batched_reads_and_cover_the_epoch_once(small_file, options):
    from torch.utils.data import Subset

    ds = chid.PushPairs(small_file, **options)
    rows = np.random.default_rng(0).permutation(24)[:19]
    pairs = Subset(Subset(ds, rows), range(1, 19))             # 18 pairs, nested subsets
    batches = chid.PairBatches(pairs, 5, threads=3, seed=4, prefetch=1)
    assert len(batches) == 4
    epoch = list(batches)
    positions = torch.cat([b["position"] for b in epoch]).tolist()
    assert sorted(positions) == list(range(18)) and positions != list(range(18))
    for b in epoch:
        expected = ds[rows[1:][b["position"].numpy()].tolist()]
        assert list(b) == ["before", "after", "label", "index", "position", *list(expected)[4:]]
        assert all(_identical(b[key], expected[key]) for key in expected)
    again = torch.cat([b["position"] for b in batches]).tolist()
    assert sorted(again) == list(range(18)) and again != positions    # the next epoch's order
    batches.set_epoch(0)
    assert torch.cat([b["position"] for b in batches]).tolist() == positions
    dropped = chid.PairBatches(pairs, 5, shuffle=False, drop_last=True, threads=1)
    assert [b["position"].tolist() for b in dropped] == [list(range(k, k + 5)) for k in (0, 5, 10)]


@pytest.mark.skipif(not torch.cuda.is_available(), reason="pinned memory needs CUDA")
def test_pinned_pair_batches_are_the_same_batches_in_page_locked_memory(small_file):
    ds = chid.PushPairs(small_file, color=True, depth_units=True)
    batch = next(iter(chid.PairBatches(ds, 6, pin_memory=True, shuffle=False)))
    assert batch["before"].is_pinned() and batch["before_color"].is_pinned()
    expected = ds[list(range(6))]
    assert all(_identical(batch[key], expected[key]) for key in expected)


def test_leaving_a_pair_batches_loop_early_stops_its_threads(small_file):
    import threading

    for batch in chid.PairBatches(chid.PushPairs(small_file), 2, threads=2, prefetch=3):
        break
    assert not [t for t in threading.enumerate() if t.name.startswith("chid-read")]


def test_pair_batches_refuse_what_they_cannot_read(small_file):
    with pytest.raises(ValueError, match="need a DataLoader"):
        chid.PairBatches(chid.PushPairs(small_file, metadata=True))
    with pytest.raises(ValueError, match="at least 1"):
        chid.PairBatches(chid.PushPairs(small_file), threads=0)
    with pytest.raises(TypeError, match="PushPairs or a Subset"):
        chid.PairBatches(list(range(4)))


def test_block_shuffled_dataloader_with_workers_sees_every_pair_once(small_file):
    from chid.sampler import BlockShuffleSampler

    ds = chid.PushPairs(small_file)
    sampler = BlockShuffleSampler(ds, 4, seed=2)
    loader = DataLoader(ds, batch_size=8, num_workers=2, sampler=sampler)
    batches = list(loader)
    assert ds._file is None  # the parent never opened a handle the workers could inherit
    seen = torch.cat([b["index"] for b in batches])
    assert sorted(seen.tolist()) == list(range(24)) and seen.tolist() == sampler.epoch_order(0)
    for b in batches[:2]:
        k = int(b["index"][3])
        assert torch.equal(b["after"][3], ds[k]["after"]) and b["label"][3] == ds[k]["label"]


def test_depth_units_are_the_stored_depth_and_convert_to_the_same_meters(small_file):
    units = chid.PushPairs(small_file, depth_units=True)
    meters = chid.PushPairs(small_file)
    with open_pairs(small_file) as f:
        stored = f["after/depth"][3:9]
    batch = units.__getitems__(list(range(3, 9)))
    assert batch[0]["before"].dtype == torch.uint16 and batch[0]["before"].shape == (1, 224, 224)
    assert np.array_equal(torch.stack([b["after"] for b in batch]).numpy()[:, 0], stored)
    for item, ref in zip(batch, meters.__getitems__(list(range(3, 9)))):
        assert torch.equal(units.meters(item["before"]), ref["before"])
        assert torch.equal(units.meters(item["after"]), ref["after"])


@pytest.mark.parametrize("options", [{}, dict(color=True, seg=True, clearance=True, depth_units=True,
                                              delta=True)])
def test_a_list_of_positions_gives_the_collated_batch_also_from_workers(small_file, options):
    from torch.utils.data import BatchSampler, default_collate

    from chid.sampler import BlockShuffleSampler

    ds = chid.PushPairs(small_file, **options)
    positions = [5, 6, 7, 0, 23, 6]
    expected = default_collate(ds.__getitems__(positions))
    got = ds[positions]
    assert list(got) == list(expected)
    for key in expected:
        assert _identical(got[key], expected[key]), key
    blocks = BlockShuffleSampler(ds, 4, seed=1)
    sampler = BatchSampler(blocks, batch_size=8, drop_last=False)
    loader = DataLoader(ds, batch_size=None, sampler=sampler, num_workers=2)
    orders = list(sampler)
    blocks.set_epoch(0)                                   # the loader serves the same epoch
    seen = []
    for indices, batch in zip(orders, loader):
        reference = default_collate([ds[i] for i in indices])
        assert all(_identical(batch[key], reference[key]) for key in reference)
        seen += batch["index"].tolist()
    assert len(seen) == 24


def test_delta_is_the_change_of_the_separation_score_in_items_and_batches(small_file):
    from torch.utils.data import Subset

    with open_pairs(small_file) as f:
        change = f["separation/after"][...] - f["separation/before"][...]   # float32, as stored
    assert change.dtype == np.float32 and np.abs(change).max() > 0
    assert "delta" not in chid.PushPairs(small_file)[0]                   # opt-in
    ds = chid.PushPairs(small_file, delta=True, seg=True, difficulty="easy")
    item = ds[1]
    assert list(item)[:5] == ["before", "after", "label", "index", "delta"]
    assert item["delta"].dtype == torch.float32 and item["delta"].shape == ()
    assert item["delta"].item() == change[item["index"]]
    batch = ds[[3, 0, 2]]
    assert torch.equal(batch["delta"], torch.from_numpy(change[ds.indices[[3, 0, 2]]]))
    rows = np.random.default_rng(1).permutation(len(ds))
    seen = list(chid.PairBatches(Subset(ds, rows), 4, threads=2, seed=0))
    for b in seen:
        assert b["delta"].dtype == torch.float32
        assert torch.equal(b["delta"], torch.from_numpy(change[b["index"].numpy()]))
    assert sum(len(b["delta"]) for b in seen) == len(ds)
