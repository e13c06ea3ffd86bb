import dataclasses

import numpy as np
import pytest
import torch
from torch import nn
from torchvision import models

from chid.push import NUM_DIRECTIONS, direction_angle
from policy.config import PRESETS, QNetConfig
from policy.nets.qnet import (cell_offset, cells_to_pixels,
    QNet,
    load_pretrained,
    q_maps,
    rotate_from_axis,
    rotate_to_axis,
)

HEADINGS = torch.as_tensor(direction_angle(np.arange(NUM_DIRECTIONS)), dtype=torch.float32)


def blob(size, row, col, sigma):
    r, c = np.mgrid[:size, :size]
    return np.exp(-((r - row) ** 2 + (c - col) ** 2) / (2 * sigma ** 2)).astype(np.float32)


def test_rotating_and_rotating_back_keeps_a_map_within_interpolation_error():
    size = 64
    smooth = blob(size, 28, 37, 4.0) + 0.5 * blob(size, 40, 22, 6.0)
    maps = torch.as_tensor(smooth).expand(NUM_DIRECTIONS, 1, size, size).contiguous()
    back = rotate_from_axis(rotate_to_axis(maps, HEADINGS), HEADINGS)
    error = (back - maps).abs().amax(dim=(1, 2, 3))
    assert error[0] < 1e-5                      # heading 0 is the identity
    assert error.max() < 0.03                   # two bilinear resamplings of a 4 px blob


def test_the_cached_rotation_grids_are_affine_grid_of_the_headings_in_any_order():
    import torch.nn.functional as F

    from policy.nets.qnet import _rotation_grid

    def direct(angles, inverse):
        c, s = torch.cos(angles), torch.sin(angles)
        s = -s if inverse else s
        zero = torch.zeros_like(c)
        theta = torch.stack([torch.stack([c, -s, zero], -1), torch.stack([s, c, zero], -1)], -2)
        return F.affine_grid(theta, [len(angles), 1, 40, 40], align_corners=False)

    for angles in (HEADINGS, HEADINGS.flip(0), HEADINGS[[3, 3, 0]], torch.tensor([0.123])):
        for inverse in (False, True):
            assert torch.equal(_rotation_grid(angles, 40, inverse), direct(angles, inverse))
    assert _rotation_grid(HEADINGS.double(), 40, False).dtype == torch.float64


@pytest.mark.parametrize("k", [0, 1, 4, 7, 10, 13])
def test_rotation_k_brings_push_heading_k_onto_the_plus_x_axis(k):
    size, d, centre = 64, 15, 31.5              # pixel centres: the image centre is at 31.5
    theta = direction_angle(k)
    row, col = centre + d * np.sin(theta), centre + d * np.cos(theta)   # (d row, d col) = (sin, cos)
    maps = torch.as_tensor(blob(size, row, col, 1.5))[None, None]
    rotated = rotate_to_axis(maps, HEADINGS[k:k + 1])[0, 0].numpy()
    r, c = np.unravel_index(rotated.argmax(), rotated.shape)
    assert abs(r - centre) <= 1 and abs(c - (centre + d)) <= 1


class LookAhead(nn.Module):
    """A probe FCN: Q at each pixel is the (normalised) depth ``d`` pixels along +x, at full
    resolution, so heading k's Q at pixel p reads the depth d px from p along heading k."""

    def __init__(self, d):
        super().__init__()
        self.d = d

    def forward(self, color, depth):
        ahead = torch.full_like(depth[:, :1], float(depth.min()))
        ahead[..., :-self.d] = depth[:, :1, :, self.d:]
        return ahead


@pytest.mark.parametrize("k", [0, 3, 6, 9, 12, 15])
def test_q_stack_index_k_is_push_direction_k(k):
    size, d = 64, 12
    p0 = (20, 36)                                 # an off-centre pixel
    theta = direction_angle(k)
    depth = np.zeros((size, size), np.float32)
    r, c = np.mgrid[:size, :size]
    obstacle = (r - (p0[0] + d * np.sin(theta))) ** 2 + (c - (p0[1] + d * np.cos(theta))) ** 2 <= 9
    depth[obstacle] = 0.05                        # a 5 cm disc d px from p0 along heading k
    net = QNet(QNetConfig(trunk="compact", input_size=size)).eval()
    net.fcn = LookAhead(d)
    q = q_maps(net, np.zeros((size, size, 3), np.uint8), depth, HEADINGS)
    assert q.shape == (NUM_DIRECTIONS, size, size) and q.dtype == np.float32
    assert int(q[:, p0[0], p0[1]].argmax()) == k


@pytest.mark.parametrize("map_size", [64, 96])
def test_output_is_one_q_map_per_rotation_in_map_pixels(map_size):
    torch.manual_seed(0)
    net = QNet(QNetConfig(trunk="compact", input_size=64))
    color = torch.randint(0, 256, (2, map_size, map_size, 3), dtype=torch.uint8)
    depth = torch.rand(2, map_size, map_size) * 0.1
    q = net(color, depth, HEADINGS)
    assert q.shape == (2, NUM_DIRECTIONS, map_size, map_size)
    one = net(color, depth, HEADINGS[None, 3:4].expand(2, 1))    # (B, R) per-state headings
    net.eval()
    assert torch.allclose(net(color, depth, HEADINGS)[:, 3:4], net(color, depth, HEADINGS[3:4]),
                          atol=1e-5)
    assert one.shape == (2, 1, map_size, map_size)


def receptive_rows(fcn, cell: int) -> torch.Tensor:
    """The input rows that reach output cell (cell, cell) of a compact trunk. Positive weights on
    a positive input: every ReLU passes, and the input pixels that reach one output cell are
    exactly its receptive field."""
    for m in fcn.trunk.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.constant_(m.weight, 0.01)
    p = fcn.config.padded_size
    x = torch.rand(1, 4, p, p, requires_grad=True)
    fcn.trunk(x + 0.1)[0, :, cell, cell].sum().backward()
    return torch.nonzero(x.grad[0].abs().sum(0).sum(1)).flatten()


@pytest.mark.parametrize("strides, cells, field", [((2, 2, 2), 23, 17), ((2, 2, 1), 46, 25),
                                                   ((2, 1, 1), 91, 29), ((2, 2, 1, 1, 1), 46, 121)])
def test_compact_strides_set_the_q_cell_and_dilation_grows_the_receptive_field(strides, cells, field):
    config = QNetConfig(trunk="compact", input_size=128, compact_channels=(4,) * len(strides),
                        compact_strides=strides)
    assert config.stride == int(np.prod(strides))
    assert config.padded_size % config.stride == 0 and config.padded_size >= 128 * np.sqrt(2)
    fcn = QNet(config).fcn.eval()
    p = config.padded_size
    out = fcn(torch.zeros(1, 3, p, p), torch.zeros(1, 1, p, p))
    assert out.shape[-2:] == (p // config.stride,) * 2 == (cells,) * 2
    # The stride-8 trunk's 5x5 / 3x3 / 3x3 stages see 5 + 2 * 2 + 2 * 4 = 17 px; the k-th
    # stride-1 stage, dilated 2^k, adds 2 * 2^k times its input's stride.
    rows = receptive_rows(fcn, cells // 2)
    assert int(rows.max() - rows.min()) + 1 == field
    # cell j is centred on input pixel stride * j (policy.nets.qnet.cell_offset)
    assert int(rows.max() + rows.min()) == 2 * config.stride * (cells // 2) + 2 * cell_offset(config)


def test_cells_map_onto_the_pixels_they_are_centred_on():
    # one hot cell j of a stride-4 trunk peaks at pixel 4 j + offset after upsampling
    for offset in (0, 14):
        q = torch.zeros(1, 1, 10, 10)
        q[0, 0, 3, 6] = 1.0
        up = cells_to_pixels(q, 4, offset, 4 * 10 + 2 * offset)
        assert up.shape[-1] == 40 + 2 * offset
        assert up[0, 0, 4 * 3 + offset, 4 * 6 + offset] == 1.0
        assert float(up.sum()) == pytest.approx(16.0)       # a bilinear tent of 4 px a side


def test_the_shipped_presets_push_net_sees_the_corridor_of_its_push():
    """The field of a start pixel reaches the push's length, the largest object and the room it
    lands in ahead of the start (TrainConfig.preset of the shipped preset): metres at its
    input size."""
    from chid.catalogue import load_catalogue
    from chid.workspace import Workspace
    from policy.config import TRAIN_PRESETS
    from policy.task.env import EnvConfig

    config = TRAIN_PRESETS["dqn-cpu-field"].preset.qnet
    fcn = QNet(config).fcn.eval()
    cells = config.padded_size // config.stride
    rows = receptive_rows(fcn, cells // 2)
    ws = Workspace()
    metres_per_px = (ws.x_max - ws.x_min) / config.input_size
    ahead_m = float(rows.max() - config.stride * (cells // 2)) * metres_per_px
    largest_m = max(float(k.extents[:2].max()) * (1 + k.size_jitter)
                    for k in load_catalogue().kinds)
    assert ahead_m >= EnvConfig().push.length + largest_m + 0.05      # 5 cm to land in
    assert ahead_m < 0.5                                              # and not the whole table


def test_group_norm_scores_each_state_alone_whatever_the_batch_and_the_mode():
    torch.manual_seed(0)
    config = QNetConfig(trunk="compact", input_size=64, compact_channels=(16, 32, 64),
                        compact_strides=(2, 2, 1), head_channels=32, norm="group")
    net = QNet(config)
    assert not any(isinstance(m, nn.BatchNorm2d) for m in net.modules())
    color = torch.randint(0, 256, (3, 64, 64, 3), dtype=torch.uint8)
    depth = torch.rand(3, 64, 64) * 0.1
    batch = net.train()(color, depth, HEADINGS[:2])
    alone = net.eval()(color[:1], depth[:1], HEADINGS[:2])
    assert torch.allclose(batch[:1], alone, atol=1e-5)
    bn = QNet(dataclasses.replace(config, norm="batch")).train()
    assert not torch.allclose(bn(color, depth, HEADINGS[:2])[:1],
                              bn.eval()(color[:1], depth[:1], HEADINGS[:2]), atol=1e-3)
    with pytest.raises(ValueError, match="norm"):
        QNetConfig(trunk="compact", norm="layer")
    with pytest.raises(ValueError, match="divisible"):
        QNetConfig(trunk="compact", compact_channels=(12, 32, 64), norm="group")


def test_compact_strides_are_checked():
    with pytest.raises(ValueError, match="compact_strides"):
        QNetConfig(trunk="compact", compact_strides=(2, 3, 1))
    with pytest.raises(ValueError, match="compact_strides"):
        QNetConfig(trunk="compact", compact_strides=(2, 2))


def test_bad_map_shapes_are_refused():
    net = QNet(QNetConfig(trunk="compact", input_size=32))
    with pytest.raises(ValueError, match="square"):
        net(torch.zeros(1, 32, 40, 3), torch.zeros(1, 32, 40), HEADINGS)


def test_compact_trunk_has_no_imagenet_weights(tmp_path):
    with pytest.raises(ValueError, match="densenet121"):
        load_pretrained(QNet(QNetConfig(trunk="compact", input_size=32)), tmp_path / "w.pth")


@pytest.mark.slow
def test_densenet_trunks_load_a_local_torchvision_state_dict(tmp_path):
    torch.manual_seed(0)
    state = models.densenet121(weights=None).state_dict()
    # torchvision's released file spells "norm1" as "norm.1": both spellings must load
    old = {k if k.endswith("num_batches_tracked") else
           k.replace("denselayer1.norm1.", "denselayer1.norm.1."): v for k, v in state.items()}
    torch.save(old, tmp_path / "densenet121.pth")
    net = QNet(PRESETS["paper"].qnet)
    with pytest.raises(FileNotFoundError):
        load_pretrained(net, tmp_path / "missing.pth")
    load_pretrained(net, tmp_path / "densenet121.pth")
    for trunk in (net.fcn.color_trunk, net.fcn.depth_trunk):
        assert torch.equal(trunk.conv0.weight, state["features.conv0.weight"])
        assert torch.equal(trunk.denseblock1.denselayer1.norm1.weight,
                           state["features.denseblock1.denselayer1.norm1.weight"])
    torch.save({"conv.weight": torch.zeros(1)}, tmp_path / "other.pth")
    with pytest.raises(ValueError, match="DenseNet-121"):
        load_pretrained(net, tmp_path / "other.pth")



class Capture(nn.Module):
    """A probe FCN that keeps its normalised colour input and returns zeros of one cell a pixel."""

    def forward(self, color, depth):
        self.color = color
        return torch.zeros_like(depth[:, :1])


@pytest.mark.parametrize("table_frame", [False, True])
def test_the_padding_beyond_the_map_is_the_table_with_table_frame(table_frame):
    from chid.geometry import TABLE_COLOR

    config = QNetConfig(trunk="compact", input_size=32, compact_strides=(1, 1, 1),
                        table_frame=table_frame)
    net = QNet(config).eval()
    net.fcn = Capture()
    table = np.round(np.array(TABLE_COLOR) * 255).astype(np.uint8)
    q_maps(net, np.broadcast_to(table, (32, 32, 3)).copy(), np.zeros((32, 32), np.float32),
           direction_angle(np.array([3])))
    mean = torch.tensor(config.color_mean).view(1, 3, 1, 1)
    std = torch.tensor(config.color_std).view(1, 3, 1, 1)
    seen = net.fcn.color * std + mean                       # back to [0, 1]
    corner, centre = seen[0, :, 0, 0], seen[0, :, config.padded_size // 2, config.padded_size // 2]
    assert torch.allclose(centre, torch.tensor(table / 255.0, dtype=torch.float32), atol=1e-3)
    # VPG's zero padding is black beyond the map; the table frame carries the table on (within
    # the uint8 rounding of the map's colour)
    expected = torch.tensor(TABLE_COLOR if table_frame else (0.0, 0.0, 0.0), dtype=torch.float32)
    assert torch.allclose(corner, expected, atol=1e-5)
    assert torch.allclose(corner, centre, atol=1 / 255) == table_frame
