"""The flat action indices of the Gymnasium environments (policy.task.action_codec)."""
import numpy as np
import pytest

from chid.push import NUM_DIRECTIONS
from policy.task.action_codec import ActionCodec
from policy.task.actions import GRASP, PUSH, Action


def test_codec_is_exact_both_ways_at_the_map_grid():
    codec = ActionCodec((PUSH, GRASP), 224, 224)
    assert codec.shape == (2, NUM_DIRECTIONS, 224, 224) and codec.n == 2 * 16 * 224 * 224
    rng = np.random.default_rng(0)
    for index in rng.integers(codec.n, size=200):
        assert codec.encode(codec.decode(index)) == index
    a = Action(GRASP, (17, 200), 5)
    assert codec.decode(codec.encode(a)) == a
    # (kind, heading, row, col), row-major: the Q-map layout
    assert codec.encode(a) == ((1 * 16 + 5) * 224 + 17) * 224 + 200
    assert codec.unravel(codec.encode(a)) == (GRASP, 5, 17, 200)


def test_a_coarse_cell_runs_the_valid_pixel_nearest_its_centre():
    codec = ActionCodec((PUSH,), 10, 3)              # cells of rows/cols [0, 3), [3, 6), [6, 10)
    assert codec.edges.tolist() == [0, 3, 6, 10]
    assert codec.cell((9, 3)) == (2, 1) and codec.cell((2, 5)) == (0, 1)
    index = codec.encode(Action(PUSH, (4, 4), 7))    # the middle cell, heading 7
    assert codec.decode(index) == Action(PUSH, (4, 4), 7)            # its centre, no mask
    mask = np.zeros((10, 10), bool)
    mask[3, 5] = mask[5, 3] = True          # two valid pixels equally near: the row-major first
    assert codec.decode(index, mask) == Action(PUSH, (3, 5), 7)
    mask[5, 3] = False
    mask[4, 5] = True                                # nearer the centre (4, 4)
    assert codec.decode(index, mask) == Action(PUSH, (4, 5), 7)
    # the last cell is 4 px wide: centre (7.5, 7.5), the first of the four nearest pixels
    corner = codec.encode(Action(PUSH, (9, 9), 0))
    assert codec.decode(corner) == Action(PUSH, (7, 7), 0)
    cells = codec.cell_mask(mask)
    assert cells.tolist() == [[False] * 3, [False, True, False], [False] * 3]
    flat = codec.flat_mask({PUSH: mask}).reshape(codec.shape)
    assert flat.dtype == np.int8 and (flat[0] == cells).all()   # every heading alike
    rng = np.random.default_rng(1)
    for index in rng.integers(codec.n, size=100):  # a decoded pixel lies in its own cell
        assert codec.encode(codec.decode(index, rng.random((10, 10)) < 0.3)) == index


def test_codec_refuses_what_it_cannot_encode():
    codec = ActionCodec((PUSH,), 64, 16)
    with pytest.raises(ValueError, match="not in this action space"):
        codec.encode(Action(GRASP, (0, 0), 0))
    with pytest.raises(ValueError, match="off the 64 x 64 map"):
        codec.encode(Action(PUSH, (64, 0), 0))
    with pytest.raises(ValueError, match="outside"):
        codec.decode(codec.n)
    with pytest.raises(ValueError, match="action grid"):
        ActionCodec((PUSH,), 64, 65)
