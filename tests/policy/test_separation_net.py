import dataclasses

import numpy as np
import pytest
import torch

from policy.stop_config import SeparationNetConfig
from policy.nets.separation_net import (
    SeparationNet,
    _dihedral,
    prepare,
    separated_probability,
    separation_net_from_state,
    separation_net_state,
    train_separation_net,
)

SMALL = SeparationNetConfig(input_size=32, channels=(8, 16), strides=(2, 2), epochs=12,
                            batch_size=16, lr=3e-3, weight_decay=0.0)


def two_boxes(gap_px: int, rng, size: int = 32, with_seg: bool = False):
    """Two 6 x 6 px boxes of random heights and colours side by side, ``gap_px`` of table
    between them, somewhere on a ``size`` map, in a random orientation (``with_seg``: and
    the segmentation map, 1 and 2 on the boxes)."""
    depth = np.zeros((size, size), np.float32)
    color = np.zeros((size, size, 3), np.uint8)
    seg = np.zeros((size, size), np.uint8)
    r, c = rng.integers(4, size - 18, size=2)
    for i, c0 in enumerate((c, c + 6 + gap_px)):
        depth[r:r + 6, c0:c0 + 6] = rng.uniform(0.05, 0.15)
        color[r:r + 6, c0:c0 + 6] = rng.integers(60, 255, size=3)
        seg[r:r + 6, c0:c0 + 6] = i + 1
    k = int(rng.integers(4))
    maps = (np.rot90(color, k).copy(), np.rot90(depth, k).copy())
    return (*maps, np.rot90(seg, k).copy()) if with_seg else maps


def test_prepare_scales_both_maps_into_minus_one_to_one_and_resizes():
    color = np.full((2, 64, 64, 3), 255, np.uint8)
    depth = np.zeros((2, 64, 64), np.float32)
    depth[:, :, :32] = 1.0                       # above depth_range_m: clipped to 1
    x = prepare(color, depth, SMALL)
    assert x.shape == (2, 4, 32, 32) and x.dtype == torch.float32
    assert torch.all(x[:, :3] == 1)
    assert torch.all(x[:, 3, :, :16] == 1) and torch.all(x[:, 3, :, 16:] == -1)   # table: -1
    depth_only = dataclasses.replace(SMALL, color=False)
    d = prepare(color, depth, depth_only)
    assert d.shape == (2, 1, 32, 32) and torch.equal(d[:, 0], x[:, 3])
    assert SeparationNet(depth_only)(d).shape == (2,)


def test_the_eight_dihedral_maps_are_distinct_and_keep_the_values():
    x = torch.arange(16.0).reshape(1, 1, 4, 4)
    maps = [_dihedral(x, k) for k in range(8)]
    assert len({tuple(m.flatten().tolist()) for m in maps}) == 8
    assert all(torch.equal(m.flatten().sort().values, x.flatten()) for m in maps)


@pytest.mark.parametrize("color, head", [(True, "pool"), (False, "pool"), (True, "contact")],
                         ids=["color+depth", "depth", "contact"])
def test_the_net_learns_whether_two_boxes_have_a_gap(color, head):
    config = dataclasses.replace(SMALL, color=color, head=head)
    rng = np.random.default_rng(0)
    gaps = rng.integers(0, 2, size=240) * 6           # touching, or 6 px apart
    maps, depth, seg = map(np.stack, zip(*[two_boxes(int(g), rng, with_seg=True) for g in gaps]))
    separated = gaps > 0
    episode = np.arange(len(gaps)) // 4               # 60 "episodes" of 4 states
    contact = None
    if head == "contact":    # 2 px either side of the seam where the boxes touch; none else
        from chid.separation import contact_map
        contact = np.stack([contact_map(m, np.full(2, 2.0 * g), 2.0, 1.0)
                            for m, g in zip(seg, separated)])
        assert contact[~separated].any((1, 2)).all() and not contact[separated].any()
    net, history = train_separation_net(maps, depth, separated, episode, config, seed=0,
                                        progress=False, contact=contact)
    assert len(history) == config.epochs
    assert history[-1]["train_loss"] < history[0]["train_loss"]
    test_gaps = rng.integers(0, 2, size=60) * 6
    tc, td = map(np.stack, zip(*[two_boxes(int(g), rng) for g in test_gaps]))
    p = separated_probability(net, tc, td)
    assert p.shape == (60,) and np.all((p >= 0) & (p <= 1))
    assert np.mean((p > 0.5) == (test_gaps > 0)) >= 0.9


def test_the_state_round_trips_and_a_damaged_one_is_refused():
    torch.manual_seed(0)
    net = SeparationNet(SMALL).eval()
    rng = np.random.default_rng(1)
    color, depth = map(np.stack, zip(*[two_boxes(3, rng) for _ in range(3)]))
    state = separation_net_state(net, stop_p=0.7)
    again = separation_net_from_state(state, "here")
    assert again.config == SMALL and state["stop_p"] == 0.7
    np.testing.assert_array_equal(separated_probability(net, color, depth),
                                  separated_probability(again, color, depth))
    del state["weights"]["head.bias"]
    with pytest.raises(ValueError, match="here: damaged SeparationNet"):
        separation_net_from_state(state, "here")


def test_training_needs_more_than_one_episode():
    rng = np.random.default_rng(2)
    color, depth = map(np.stack, zip(*[two_boxes(0, rng) for _ in range(4)]))
    with pytest.raises(ValueError, match="both the training and validation"):
        train_separation_net(color, depth, np.zeros(4, bool), np.zeros(4, int), SMALL,
                             progress=False)


def test_a_bad_config_is_refused():
    with pytest.raises(ValueError, match="one stride"):
        SeparationNetConfig(channels=(8, 16), strides=(2,))
    with pytest.raises(ValueError, match="multiple of 8"):
        SeparationNetConfig(input_size=30)
    with pytest.raises(ValueError, match="needs the colour input"):
        SeparationNetConfig(color=False, color_augment=True)
    with pytest.raises(ValueError, match="head must be"):
        SeparationNetConfig(head="mean")


def test_only_the_contact_head_trains_on_contact_maps():
    rng = np.random.default_rng(4)
    color, depth = map(np.stack, zip(*[two_boxes(0, rng) for _ in range(4)]))
    labels, episode = np.zeros(4, bool), np.arange(4)
    with pytest.raises(ValueError, match="only it does"):
        train_separation_net(color, depth, labels, episode, SMALL, progress=False,
                             contact=np.zeros((4, 32, 32), bool))
    with pytest.raises(ValueError, match="only it does"):
        train_separation_net(color, depth, labels, episode,
                             dataclasses.replace(SMALL, head="contact"), progress=False)


def test_colour_augmentation_permutes_and_scales_colour_and_keeps_depth():
    from policy.nets.separation_net import _color_augment

    rng = np.random.default_rng(3)
    color = np.zeros((2, 16, 16, 3), np.uint8)
    color[..., 0] = 255                                   # pure red
    depth = np.full((2, 16, 16), 0.1, np.float32)
    x = prepare(color, depth, SeparationNetConfig(input_size=16))
    seen = set()
    for _ in range(30):
        y = _color_augment(x, rng, 0.3)
        assert torch.equal(y[:, 3], x[:, 3])              # depth untouched
        assert torch.all(y[:, :3] >= -1) and torch.all(y[:, :3] <= 1)
        lit = (y[0, :3, 0, 0] > -1).nonzero().flatten().tolist()
        assert len(lit) == 1                              # one channel carries the red
        seen.add(lit[0])
        level = float(y[0, lit[0], 0, 0] + 1) / 2
        assert 0.7 - 1e-6 <= level <= 1.0                 # gain 0.7 .. 1.3, clipped at 1
    assert seen == {0, 1, 2}


def test_eight_views_average_the_flips_and_turns_and_are_invariant_to_them():
    rng = np.random.default_rng(3)
    torch.manual_seed(0)
    net = SeparationNet(SMALL).eval()
    color, depth = two_boxes(2, rng)
    color, depth = color[None], depth[None]
    one = separated_probability(net, color, depth)
    eight = separated_probability(net, color, depth, views=8)
    x = prepare(color, depth, SMALL)
    with torch.no_grad():
        each = [float(torch.sigmoid(net(_dihedral(x, k)))[0]) for k in range(8)]
    assert one[0] == pytest.approx(each[0], abs=1e-6)
    assert eight[0] == pytest.approx(np.mean(each), abs=1e-6)
    assert np.ptp(each) > 1e-4           # an untrained net is not invariant by itself
    turned = separated_probability(net, np.rot90(color, 1, (1, 2)).copy(),
                                   np.rot90(depth, 1, (1, 2)).copy(), views=8)
    assert turned[0] == pytest.approx(eight[0], abs=1e-5)
    with pytest.raises(ValueError, match="views must be 1 or 8"):
        separated_probability(net, color, depth, views=4)
