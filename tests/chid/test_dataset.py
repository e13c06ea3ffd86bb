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
