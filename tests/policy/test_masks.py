"""Dynamic action masks M(s_t, type) (eq. 1) and the edge guard, on hand-made heightmaps with
known answers (policy/task/masks.py)."""
import cv2
import numpy as np
import pytest

from chid.config import PhysicsConfig, PushConfig
from chid.push import direction_angle
from chid.workspace import Workspace
from policy.task.masks import (blob_contacts, contour_centres, grasp_mask, jaw_axis, object_mask, principal_angle,
                               push_corridor_mask, push_edge_mask, push_mask, pusher_band_px)
from tests.policy.heightmaps import WS, S, heightmap


def test_object_mask_threshold_and_opening():
    d = heightmap((100, 120, 100, 120))
    d[10, 10] = 0.05          # a one-pixel speck is opened away
    d[50:60, 50:60] = 0.012   # below the 1.3 cm threshold
    m = object_mask(d)
    # the 3 x 3 ellipse (a cross) trims the four corner pixels only
    assert m[100:120, 100:120].sum() == 396 and m.sum() == 396


def test_push_mask_starts_where_the_pusher_fits():
    m = push_mask(heightmap((100, 120, 100, 120)))
    # the pusher's half-diagonal is 1.6 cm = 4.6 px (+ 0.5): dilate(19) - dilate(11), 6..9 px out
    assert pusher_band_px() == (11, 19)
    assert m[110, 100 - 6] and m[110, 100 - 9] and not m[110, 100 - 5] and not m[110, 100 - 10]
    assert not m[100:120, 100:120].any()
    assert m.sum() == 38 ** 2 - 30 ** 2
    # the band keeps chid's push config's width: (5, 11) is 3 px wide, 6..8 px out
    narrow = push_mask(heightmap((100, 120, 100, 120)), push=PushConfig(band_inner_px=5,
                                                                        band_outer_px=11))
    assert narrow.sum() == 36 ** 2 - 30 ** 2
    # a bigger pusher starts farther out; a finer map counts more pixels
    assert pusher_band_px(physics=PhysicsConfig(pusher_half_extents=(0.02, 0.02, 0.03))) == (17, 25)
    assert pusher_band_px(workspace=Workspace(size=448)) == (19, 27)
    # the dataset's band is chid's and stays the released one
    assert PushConfig().band_inner_px == 7 and PushConfig().band_outer_px == 15


def test_grasp_mask_circles_at_contour_centres():
    d = heightmap((100, 120, 100, 130), (30, 32, 30, 34))   # the second blob is 8 px < 10: no point
    centres = contour_centres(d)
    np.testing.assert_allclose(centres, [[109.5, 114.5]], atol=0.5)
    m = grasp_mask(d)
    assert m.sum() == 13 and m[110, 114]     # a filled r = 2 circle


def test_principal_angle_is_the_short_axis():
    long_x = np.zeros((S, S), bool)
    long_x[100:110, 80:140] = True           # long along +x (cols): the jaw closes along +y
    assert principal_angle(long_x) == pytest.approx(90.0, abs=1)
    assert principal_angle(long_x.T) == pytest.approx(0.0, abs=1) or \
        principal_angle(long_x.T) == pytest.approx(180.0, abs=1)
    disc = np.hypot(*np.mgrid[-50:50, -50:50]) < 20
    assert principal_angle(disc) is None


def test_vessel_insides_are_part_of_the_object_mask():
    depth = np.zeros((40, 40), np.float32)
    rr, cc = np.ogrid[:40, :40]
    r2 = (rr - 20) ** 2 + (cc - 20) ** 2
    depth[r2 <= 100] = 0.005                         # a tumbler's floor, 5 mm up ...
    depth[(r2 <= 100) & (r2 > 81)] = 0.1             # ... inside a 1 px wall, 10 cm tall
    mask = object_mask(depth)
    assert mask[20, 20] and mask.sum() == np.count_nonzero(r2 <= 100)
    assert len(contour_centres(depth)) == 1 and np.allclose(contour_centres(depth)[0], 20, atol=0.5)


def test_jaw_axis_crosses_a_square_at_its_faces():
    square = np.zeros((60, 60), bool)
    square[20:40, 20:40] = True                      # PCA finds no axis in a square
    assert principal_angle(square) is None and jaw_axis(square) % 90 == pytest.approx(0)
    bar = np.zeros((60, 60), bool)
    bar[25:35, 10:50] = True                         # long along x: the jaw closes along y
    assert jaw_axis(bar) == pytest.approx(principal_angle(bar)) == pytest.approx(90)


def test_push_edge_mask_keeps_pushes_whose_pusher_ends_inside_the_margin():
    ws = WS
    mask = np.zeros((ws.size, ws.size), bool)
    mask[112, 200] = mask[112, 112] = True            # near the +x edge, and the centre
    guarded = push_edge_mask(mask, 0.15, 0.05, ws)
    assert guarded.shape == (16, ws.size, ws.size)
    assert guarded[:, 112, 112].all()                 # 43 px from the centre stays 14 px inside
    travel, edge = 0.15 / ws.resolution, 0.05 / ws.resolution
    theta = direction_angle(np.arange(16))
    end_col = 200 + travel * np.cos(theta)
    np.testing.assert_array_equal(guarded[:, 112, 200], end_col <= ws.size - 1 - edge)
    assert not guarded[0, 112, 200] and guarded[8, 112, 200]     # +x out, -x back in
    assert not (guarded & ~mask[None]).any()          # never adds a start


def test_push_corridor_mask_drops_the_pushes_that_carry_a_blob_off_the_map():
    ws = WS
    objects = np.zeros((ws.size, ws.size), bool)
    objects[100:120, 190:210] = True                  # a 7 cm box 14 px from the +x edge
    mask = np.zeros((ws.size, ws.size), bool)
    mask[110, 175] = mask[110, 40] = mask[30, 30] = True
    reach = 0.016                                     # the pusher's half-diagonal, 4.6 px
    guarded = push_corridor_mask(mask, objects, 0.15, 0.01, reach, ws)
    assert guarded.shape == (16, ws.size, ws.size) and not (guarded & ~mask[None]).any()
    # +x from (110, 175): met at once, the box rides on 43 px less the few to reach it and ends
    # past the edge; -x pushes away from it and meets nothing
    assert not guarded[0, 110, 175] and guarded[8, 110, 175]
    # pushes that meet nothing are kept whatever their direction (the box is far from (110, 40))
    assert guarded[:, 110, 40].all() and guarded[:, 30, 30].all()
    # the same box 40 px from the edge rides 43 - 10 px and stays 1 cm inside
    moved = np.zeros_like(objects)
    moved[100:120, 150:170] = True
    start = np.zeros_like(mask)
    start[110, 140] = True
    carried = push_corridor_mask(start, moved, 0.15, 0.01, reach, ws)[0, 110, 140]
    travel, first_hit = 0.15 / ws.resolution, 150 - 140 - reach / ws.resolution
    assert carried == (169 + travel - np.floor(first_hit / 2) * 2 <= ws.size - 1 - 0.01 / ws.resolution)
    # an empty table keeps every start
    assert push_corridor_mask(mask, np.zeros_like(objects), 0.15, 0.01, reach, ws)[:, mask].all()


def test_blob_contacts_measure_the_gap_ahead_along_the_push():
    objects = np.zeros((60, 60), np.uint8)
    objects[20:30, 10:20] = 1                         # blob a
    objects[22:28, 27:33] = 1                         # blob b: 7 free px ahead of a along +col
    objects[45:50, 10:20] = 1                         # blob c, beside a's path
    count, blobs = cv2.connectedComponents(objects, connectivity=8)
    a, b, c = blobs[25, 15], blobs[25, 30], blobs[47, 15]
    east = blob_contacts(blobs, count, np.array([0.0, 1.0]))
    assert east[a, b] == 7 and np.isinf(east[b, a]) and np.isinf(east[a, c])
    assert east[a, a] == 0 and np.isinf(east[0, a])
    west = blob_contacts(blobs, count, np.array([0.0, -1.0]))
    assert west[b, a] == 7 and np.isinf(west[a, b])
    south = blob_contacts(blobs, count, np.array([1.0, 0.0]))
    assert south[a, c] == 45 - 29 - 1 and np.isinf(south[b, c])    # b's columns miss c's


def test_push_corridor_mask_carries_the_blobs_a_carried_blob_meets():
    ws = WS
    assert ws.size == 224
    objects = np.zeros((ws.size, ws.size), bool)
    objects[100:120, 150:170] = True                  # a box ...
    objects[104:116, 182:194] = True                  # ... and one 12 px ahead of it along +x
    start = np.zeros_like(objects)
    start[110, 140] = True
    reach, margin = 0.016, 0.03                       # 4.6 px, 8.6 px
    alone = push_corridor_mask(start, objects, 0.15, margin, reach, ws, chain=False)
    chained = push_corridor_mask(start, objects, 0.15, margin, reach, ws)
    # the pusher meets the first box after 6 px (2 px steps) and it rides 42.9 - 6 px to col 206,
    # 8.5 px inside the limit; the second, met after 12 px of that, rides 24.9 px to col 218,
    # 3.6 px past it
    assert alone[0, 110, 140] and not chained[0, 110, 140]
    assert chained[8, 110, 140] and chained[4, 110, 140]          # -x and +y meet nothing ahead
    far = objects.copy()
    far[104:116, 182:194] = False
    far[104:116, 208:214] = True                      # 38 px ahead: the ride ends before it
    assert push_corridor_mask(start, far, 0.15, margin, reach, ws)[0, 110, 140]
