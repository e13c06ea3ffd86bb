"""The label's observability ceiling (prnet.ceiling): pixel clearances on known shapes, the
resampling, the presets' sides, and a summary's round trip."""
import json

import numpy as np
import pytest
from scipy import ndimage

from chid.separation import separation_score
from prnet.ceiling import (RULES, ceiling_table, measure, model_side, nearest_resample,
                           pixel_score, preset_sides, read_summary, summary_of, write_summary)
from prnet.model import PRNetConfig


def _squares(gap: int) -> np.ndarray:
    m = np.zeros((40, 40), int)
    m[10:15, 5:10] = 1
    m[10:15, 10 + gap:15 + gap] = 2
    return m


def test_pixel_clearances_of_two_squares():
    assert pixel_score(_squares(0), 4.0) == (0.0, 2)          # adjacent pixels: touching
    assert pixel_score(_squares(2), 4.0) == (0.5, 2)          # two table pixels between them
    assert pixel_score(_squares(9), 4.0) == (1.0, 2)          # beyond the cap
    one = np.zeros((20, 20), int)
    one[3:6, 3:6] = 1
    assert pixel_score(one, 4.0) == (1.0, 1)


def test_the_windowed_distance_transform_is_the_whole_maps():
    rng = np.random.default_rng(0)
    for _ in range(20):
        m = np.zeros((64, 64), int)
        for k in range(1, rng.integers(2, 6)):
            r, c = rng.integers(0, 56, size=2)
            m[r:r + rng.integers(2, 9), c:c + rng.integers(2, 9)] = k
        ids = [k for k in np.unique(m) if k]
        cap = 5.7
        whole = []
        for k in ids:
            others = (m > 0) & (m != k)
            whole.append(min(ndimage.distance_transform_edt(~others)[m == k].min() - 1, cap)
                         if others.any() else cap)
        assert pixel_score(m, cap) == (separation_score(whole, cap), len(ids))


def test_nearest_resample_takes_the_pixel_under_each_centre():
    m = np.arange(16).reshape(4, 4)
    np.testing.assert_array_equal(nearest_resample(m, 2), [[5, 7], [13, 15]])
    np.testing.assert_array_equal(nearest_resample(m, 4), m)


def test_the_presets_sides():
    sides = preset_sides(224)
    assert sides["paper"] == 224                      # the whole map at 224 px
    assert sides["cpu"] == sides["quick"] == 179      # a 160 px window at 128 px
    assert model_side(PRNetConfig(backbone="compact", input_size=128)) == 128


def test_a_measured_summary_round_trips(small_file, tmp_path):
    m = measure(small_file, [224, 112], pairs=10, seed=0)
    assert len(m["label"]) == 10 and m["map_size"] == 224
    summary = summary_of(m, "python bench/label_ceiling.py ...", "small.h5", noise_ceiling=0.98)
    assert [r["side"] for r in summary["sides"]] == [224, 112]
    assert summary["sides"][0]["pixel_mm"] == pytest.approx(3.5)
    for row in summary["sides"]:
        for rule in RULES:
            r = row["rules"][rule]
            right = np.mean(m["predicted"][row["side"], rule] == m["label"])
            assert r["accuracy"] == pytest.approx(right)
            assert set(r["by_n"]) == {str(k) for k in np.unique(m["objects"])}
    path = tmp_path / "ceiling.json"
    write_summary(path, summary)
    assert read_summary(path) == json.loads(json.dumps(summary))
    header, rows = ceiling_table(summary)
    assert header[:4] == ["input side (whole map)", "pixel", "segmentation reader",
                          "depth components"] and len(rows) == 2
    (tmp_path / "bad.json").write_text('{"file": "x"}')
    with pytest.raises(ValueError, match="not a ceiling summary"):
        read_summary(tmp_path / "bad.json")
