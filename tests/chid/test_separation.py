import numpy as np
import pytest

from chid.config import LabelConfig
from chid.separation import (clearance_map, contact_map, nearest_clearance, push_label,
                             separation_score)


def test_nearest_clearance_exact():
    d = np.array([[9.0, 0.004, 0.03],
                  [0.004, 9.0, -0.001],
                  [0.03, -0.001, 9.0]])
    assert np.allclose(nearest_clearance(d, cap=0.02), [0.004, 0.0, 0.0])
    assert np.allclose(nearest_clearance(np.array([[0.0]]), cap=0.02), [0.02])  # alone: capped


def test_separation_score_exact():
    assert separation_score([0.0, 0.0, 0.0], 0.02) == 0.0
    assert separation_score([0.02, 0.05, 0.1], 0.02) == 1.0
    assert separation_score([0.01, 0.0, 0.02, 0.005], 0.02) == pytest.approx((0.5 + 0 + 1 + 0.25) / 4)
    assert separation_score([], 0.02) == 1.0


def test_label_rule():
    margin = LabelConfig().margin
    assert push_label(0.2, 0.2 + margin + 1e-6, False, margin) == 1
    assert push_label(0.2, 0.2 + margin, False, margin) == 0   # must exceed the margin
    assert push_label(0.5, 0.1, False, margin) == 0
    assert push_label(0.1, 0.9, True, margin) == 0            # pushed out: always aggregation
    labels = push_label([0.1, 0.1, 0.1], [0.5, 0.5, 0.1], [False, True, False], margin)
    assert labels.tolist() == [1, 0, 0] and labels.dtype == np.uint8


def test_label_config_validation():
    with pytest.raises(ValueError):
        LabelConfig(clearance_cap=0)


def test_clearance_map_paints_each_objects_capped_clearance():
    seg = np.array([[0, 1, 1],
                    [2, 2, 0],
                    [0, 3, 3]])
    m = clearance_map(seg, np.array([0.01, 0.0, 0.05, np.nan]), cap=0.02)
    assert m.shape == (2, 3, 3) and m.dtype == np.float32
    np.testing.assert_array_equal(m[0], seg > 0)
    np.testing.assert_allclose(m[1], [[0, 0.5, 0.5], [0, 0, 0], [0, 1, 1]])


def test_the_contact_map_marks_where_objects_short_of_room_meet():
    seg = np.zeros((40, 40), np.uint8)
    seg[10:20, 5:15], seg[10:20, 15:25] = 1, 2         # touching along column 14 | 15
    seg[30:35, 31:36] = 3                              # 11+ px from the others: clear
    cap, res = 0.02, 0.0035                            # 2 cm = 5.7 px
    m = contact_map(seg, np.array([0.0, 0.0, 0.05]), cap, res)
    cols = np.flatnonzero(m.any(0))
    assert list(cols) == list(range(10, 20))           # 5 px either side of the seam
    assert m[10:20].all(1).sum() == 0 and m[10:20, 10:20].all() and not m[30:].any()
    # an object with its room is never marked, nor one not seen (NaN), and a map of clear
    # objects is empty
    assert not contact_map(seg, np.array([0.03, 0.03, 0.05]), cap, res).any()
    assert not contact_map(seg, np.array([np.nan, np.nan, 0.05]), cap, res)[10:20].any()
    one = contact_map(seg, np.array([0.0, 0.03, 0.05]), cap, res)
    assert one[10:20, 10:15].all() and not one[:, 15:].any()
    # short of room in 3-D while its footprint is further off: still its nearest pixels
    far = contact_map(seg, np.array([0.05, 0.05, 0.01]), cap, res)
    assert far.any() and far[seg == 3].any() and not far[seg != 3].any()
