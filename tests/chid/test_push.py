import numpy as np
import pytest

from chid.config import PushConfig
from chid.push import direction_angle, direction_index, push_band_mask, push_candidates
from chid.workspace import Workspace


def test_direction_round_trip():
    k = np.arange(16)
    assert np.array_equal(direction_index(direction_angle(k)), k)
    assert direction_angle(4) == pytest.approx(np.pi / 2)
    assert direction_index(np.pi / 16 - 1e-6) == 0 and direction_index(np.pi / 16 + 1e-6) == 1
    assert direction_index(-0.1) == 0 and direction_index(2 * np.pi - 0.1) == 0


def test_push_band_is_between_the_two_dilations():
    mask = np.zeros((60, 60), bool)
    mask[25:35, 25:35] = True
    band = push_band_mask(mask, 7, 15)
    # dilate 7x7 grows the square by 3 px, 15x15 by 7 px: the band is 4..7 px outside it.
    row = band[30]
    assert np.array_equal(np.nonzero(row)[0], np.r_[18:22, 38:42])
    assert not (band & mask).any()


def test_candidates_start_in_the_band_and_aim_at_the_target():
    ws = Workspace()
    seg = np.zeros((ws.size, ws.size), np.uint8)
    seg[100:120, 100:120] = 1
    band = push_band_mask(seg > 0, 7, 15)
    rng = np.random.default_rng(0)
    pushes = list(push_candidates(rng, seg, ws, PushConfig(aim_share=1.0)))
    assert len(pushes) == PushConfig().start_tries
    for p in pushes:
        r, c = ws.world_to_pixel(p.start)
        assert band[r, c] and p.target == 0 and p.length == 0.15
        to_center = ws.pixel_to_world(109.5, 109.5) - np.asarray(p.start)
        heading = direction_angle(p.direction)
        cos = np.dot(to_center, [np.cos(heading), np.sin(heading)]) / np.linalg.norm(to_center)
        assert cos > 0.5  # within about 60 degrees of the object


def test_no_objects_no_candidates():
    ws = Workspace()
    rng = np.random.default_rng(0)
    assert list(push_candidates(rng, np.zeros((224, 224), np.uint8), ws, PushConfig())) == []
