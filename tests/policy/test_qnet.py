import numpy as np
import pytest
import torch
from torch import nn
from torchvision import models

from chid.push import NUM_DIRECTIONS, direction_angle
from policy.config import PRESETS, QNetConfig
from policy.nets.qnet import (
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


@pytest.mark.parametrize("strides, cells, field", [((2, 2, 2), 12, 17), ((2, 2, 1), 23, 25),
                                                   ((2, 1, 1), 46, 21)])
def test_compact_strides_set_the_q_cell_and_dilation_keeps_the_receptive_field(strides, cells, field):
    config = QNetConfig(trunk="compact", input_size=64, compact_channels=(4, 4, 4),
                        compact_strides=strides)
    assert config.stride == int(np.prod(strides))
    assert config.padded_size % config.stride == 0 and config.padded_size >= 64 * np.sqrt(2)
    fcn = QNet(config).fcn.eval()
    p = config.padded_size
    out = fcn(torch.zeros(1, 3, p, p), torch.zeros(1, 1, p, p))
    assert out.shape[-2:] == (p // config.stride,) * 2 == (cells,) * 2
    # Positive weights on a positive input: every ReLU passes, and the input pixels that reach
    # one output cell are exactly its receptive field. The stride-8 trunk's 5x5 / 3x3 / 3x3
    # stages see 5 + 2 * 2 + 2 * 4 = 17 px; a dilated stride-1 stage sees no less.
    for m in fcn.trunk.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.constant_(m.weight, 0.01)
    x = torch.rand(1, 4, p, p, requires_grad=True)
    fcn.trunk(x + 0.1)[0, :, cells // 2, cells // 2].sum().backward()
    rows = torch.nonzero(x.grad[0].abs().sum(0).sum(1)).flatten()
    assert int(rows.max() - rows.min()) + 1 == field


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

