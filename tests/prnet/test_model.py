import dataclasses

import pytest
import torch
from torchvision import models

from prnet import PRNet, PRNetConfig, prepare
from prnet.backbones import BACKBONES, get_backbone, load_pretrained


def _count(module):
    return sum(p.numel() for p in module.parameters())


@pytest.mark.slow
def test_default_is_the_papers_architecture():
    net = PRNet()
    assert net.config.backbone == "vgg16" and not net.config.shared_trunk
    assert net.trunk_before is not net.trunk_after
    vgg = _count(models.vgg16().features)
    assert _count(net.trunk_before) == _count(net.trunk_after) == vgg == 14_714_688
    conv1, bn1, _, conv2, bn2, _ = net.fuse
    assert (conv1.in_channels, conv1.out_channels, conv1.kernel_size) == (1024, 512, (1, 1))
    assert (conv2.in_channels, conv2.out_channels, conv2.kernel_size, conv2.padding) == (512, 512, (3, 3), (0, 0))
    fcs = [m for m in net.classifier if isinstance(m, torch.nn.Linear)]
    assert [(f.in_features, f.out_features) for f in fcs] == [(12800, 2048), (2048, 512), (512, 2)]
    assert [m.p for m in net.classifier if isinstance(m, torch.nn.Dropout)] == [0.5, 0.5]
    head = (1024 * 512 + 512) + 2 * 512 + (512 * 512 * 9 + 512) + 2 * 512 \
        + (12800 * 2048 + 2048) + (2048 * 512 + 512) + (512 * 2 + 2)
    assert _count(net) == 2 * vgg + head == 59_582_594


@pytest.mark.slow
def test_feature_shapes_of_the_default():
    net = PRNet().eval()
    x = torch.zeros(1, 3, 224, 224)
    with torch.no_grad():
        f = net.trunk_before(x)
        assert f.shape == (1, 512, 7, 7)
        fused = net.fuse(torch.cat([f, f], 1))
        assert fused.shape == (1, 512, 5, 5)
        assert net(x, x).shape == (1, 2)


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n == "vgg16" else n
                                  for n in sorted(BACKBONES)])
def test_every_backbone_and_the_head_adapts(name):
    cfg = PRNetConfig(backbone=name, input_size=128, head_channels=64, fc=(64, 32))
    net = PRNet(cfg).eval()
    x = torch.randn(2, 3, 128, 128)
    with torch.no_grad():
        assert net.trunk_before(x).shape == (2, get_backbone(name).channels, 4, 4)
        assert net(x, x).shape == (2, 2)
    shared = PRNet(PRNetConfig(backbone=name, input_size=128, head_channels=64, fc=(64, 32),
                               shared_trunk=True))
    assert _count(net) - _count(shared) == _count(net.trunk_after)


def test_unknown_backbone_and_bad_sizes():
    with pytest.raises(ValueError, match="unknown backbone 'alexnet'"):
        PRNetConfig(backbone="alexnet")
    with pytest.raises(ValueError, match="multiple of 32"):
        PRNetConfig(input_size=100)


def test_prepare_normalises_heights_in_meters():
    cfg = PRNetConfig(input_size=224)
    depth = torch.zeros(2, 1, 224, 224)
    depth[:, :, :10] = 0.125           # half the height range
    depth[:, :, 10:20] = 1.0           # clipped at the range, no wrap-around
    x = prepare(depth, cfg)
    assert x.shape == (2, 3, 224, 224)
    mean, std = torch.tensor(cfg.mean), torch.tensor(cfg.std)
    assert torch.allclose(x[0, :, 0, 0], (0.5 - mean) / std)
    assert torch.allclose(x[0, :, 15, 0], (1.0 - mean) / std)
    assert torch.allclose(x[0, :, 100, 0], (0.0 - mean) / std)
    small = prepare(depth, PRNetConfig(input_size=128))
    assert small.shape == (2, 3, 128, 128)


@pytest.mark.slow
def test_pretrained_from_a_local_state_dict(tmp_path):
    ref = models.resnet18()
    path = tmp_path / "resnet18.pth"
    torch.save(ref.state_dict(), path)
    net = PRNet(PRNetConfig(backbone="resnet18", input_size=128, head_channels=64, fc=(64, 32)))
    load_pretrained(net.trunk_before, get_backbone("resnet18"), path)
    assert torch.equal(net.trunk_before[0].weight, ref.conv1.weight)
    assert torch.equal(net.trunk_before[7][1].conv2.weight, ref.layer4[1].conv2.weight)
    with pytest.raises(ValueError, match="does not hold vgg16 weights"):
        load_pretrained(PRNet().trunk_before, get_backbone("vgg16"), path)
    with pytest.raises(FileNotFoundError):
        load_pretrained(net.trunk_before, get_backbone("resnet18"), tmp_path / "none.pth")


def test_imagenet_offline_fails_clearly(monkeypatch):
    def offline(*a, **kw):
        raise OSError("network is unreachable")

    monkeypatch.setattr(models.ResNet18_Weights.DEFAULT.__class__, "get_state_dict", offline)
    net = PRNet(PRNetConfig(backbone="resnet18", input_size=128))
    with pytest.raises(RuntimeError, match="may be offline"):
        load_pretrained(net.trunk_before, get_backbone("resnet18"), "imagenet")


def test_early_fusion_stacks_both_maps_into_one_compact_trunk():
    cfg = PRNetConfig(backbone="compact", fusion="early", input_size=128, head_channels=64, fc=(64, 32))
    net = PRNet(cfg).eval()
    assert net.trunk_before is net.trunk_after and net.trunk_before[0].in_channels == 6
    x, y = torch.randn(2, 3, 128, 128), torch.randn(2, 3, 128, 128)
    with torch.no_grad():
        assert net(x, y).shape == (2, 2)
        assert not torch.equal(net(x, y), net(y, x))   # order matters: before, then after
    with pytest.raises(ValueError, match="early fusion needs the compact trunk"):
        PRNetConfig(backbone="vgg16", fusion="early")


def test_group_norm_has_no_running_statistics_so_eval_matches_train():
    cfg = PRNetConfig(backbone="compact", fusion="early", input_size=96, head_channels=32,
                      fc=(32, 16), dropout=0.0, norm="group")
    net = PRNet(cfg)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in net.modules())
    assert sum(isinstance(m, torch.nn.GroupNorm) for m in net.modules()) == 5 + 2
    x = torch.randn(4, 3, 96, 96)
    torch.testing.assert_close(net.train()(x, x), net.eval()(x, x))
    with pytest.raises(ValueError, match="compact"):
        PRNetConfig(backbone="resnet18", norm="group")
    with pytest.raises(ValueError, match="batch or group"):
        PRNetConfig(backbone="compact", norm="layer")


def test_dense_head_sees_the_stride_4_features_and_leaves_the_logits_alone():
    cfg = PRNetConfig(backbone="compact", fusion="early", input_size=128, head_channels=32,
                      fc=(64, 32), dense_head=True)
    model = PRNet(cfg).eval()
    before, after = torch.randn(2, 3, 128, 128), torch.randn(2, 3, 128, 128)
    logits, dense = model.forward_dense(before, after)
    assert logits.shape == (2, 2) and dense.shape == (2, 4, 32, 32)
    torch.testing.assert_close(model(before, after), logits)
    plain = PRNet(PRNetConfig(backbone="compact", fusion="early", input_size=128,
                              head_channels=32, fc=(64, 32)))
    assert set(model.state_dict()) - set(plain.state_dict()) == {
        k for k in model.state_dict() if k.startswith("dense.")}
    with pytest.raises(ValueError, match="early fusion"):
        PRNetConfig(backbone="compact", dense_head=True)
    with pytest.raises(ValueError, match="no dense head"):
        plain.forward_dense(before, after)


@pytest.mark.parametrize("shape, size", [((3, 1, 224, 224), 128), ((2, 4, 224, 224), 96),
                                         ((1, 1, 100, 80), 128), ((2, 1, 64, 64), 64)])
def test_area_resize_is_area_interpolation(shape, size):
    import torch.nn.functional as F

    from prnet.model import area_resize

    x = torch.rand(shape, generator=torch.Generator().manual_seed(0))
    expected = F.interpolate(x, size=(size, size), mode="area")
    got = area_resize(x, size)
    assert got.shape == expected.shape
    torch.testing.assert_close(got, expected, rtol=0, atol=1e-6)


def test_area_resize_stays_float32_under_autocast_and_after_inference_mode():
    import torch.nn.functional as F

    from prnet.model import area_resize

    x = torch.rand(2, 1, 60, 60, generator=torch.Generator().manual_seed(1))
    with torch.inference_mode():
        area_resize(x, 17)                     # the weights of (60, 17) cached in this mode
    w = torch.ones(1, requires_grad=True)
    y = area_resize(x * w, 17)
    y.sum().backward()                         # the cached weights work with autograd
    assert w.grad is not None
    with torch.autocast("cpu", dtype=torch.bfloat16):
        z = area_resize(x, 17)
    assert z.dtype == torch.float32
    torch.testing.assert_close(z, F.interpolate(x, size=(17, 17), mode="area"), rtol=0, atol=1e-6)


def test_object_windows_centre_on_the_objects_of_both_maps_and_frame_cuts_them():
    from prnet.model import crop_windows, frame, object_windows
    cfg = PRNetConfig(backbone="compact", fusion="early", input_size=96, input_channels=1, crop=128)
    before, after = torch.zeros(3, 1, 224, 224), torch.zeros(3, 1, 224, 224)
    before[0, 0, 60:80, 50:70] = 0.05        # an object that the push moves to rows 100-119
    after[0, 0, 100:120, 90:110] = 0.05      # union: rows 60-119, cols 50-109, centre (90, 80)
    before[1, 0, 200:224, 0:10] = after[1, 0, 200:224, 0:10] = 0.05    # in the map's corner
    after[1, 0, 100, 100] = 0.004            # below OBJECT_HEIGHT_M: not an object
    corners = object_windows(before, after, cfg)      # item 2 has no object: the map's centre
    # centre - 64, onto the 4 px grid and into [0, 224 - 128]
    assert corners.tolist() == [[24, 16], [96, 0], [48, 48]]
    assert torch.equal(object_windows(after, before, cfg), corners)    # the reversed pair's
    b, a = frame(before, after, cfg)
    assert b.shape == a.shape == (3, 1, 128, 128)
    assert torch.equal(b[0], before[0, :, 24:152, 16:144]) and torch.equal(a[1], after[1, :, 96:, :128])
    assert b.sum() == before.sum() and a[:2].sum() == after[:2].sum()   # every object pixel kept
    assert torch.equal(crop_windows(before, corners, 128), b)
    # maps at the window's side were cut already, maps at the input size cut and resized;
    # crop 0 is the whole map
    assert object_windows(b, a, cfg) is None and frame(b, a, cfg)[0] is b
    assert object_windows(b[..., :96, :96], a[..., :96, :96], cfg) is None
    assert frame(before, after, PRNetConfig())[0] is before
    with pytest.raises(ValueError, match="smaller than the crop window"):
        object_windows(before[..., :100, :100], after[..., :100, :100], cfg)
    for bad in (64, 130):             # below the input size; off the 4 px grid
        with pytest.raises(ValueError, match="crop must be 0 or a multiple of 4"):
            PRNetConfig(backbone="compact", input_size=96, crop=bad)


def test_a_deeper_compact_trunk_adds_stride_1_layers_and_keeps_the_dense_tap_at_stride_4():
    import dataclasses

    from prnet.config import PRESETS
    shipped = PRESETS["cpu"]["model"]
    assert shipped.compact_depth == 2
    base = dataclasses.replace(shipped, compact_depth=1)
    deep = PRNet(shipped).eval()
    convs = [m for m in deep.trunk_before if isinstance(m, torch.nn.Conv2d)]
    assert [c.stride[0] for c in convs] == [2, 1] * 5
    assert [c.out_channels for c in convs] == [16, 16, 32, 32, 64, 64, 128, 128, 128, 128]
    # the shipped model's, and the one shipped before it with one convolution per stage
    assert sum(p.numel() for p in deep.parameters()) == 923_574
    assert sum(p.numel() for p in PRNet(base).parameters()) == 579_542
    x = torch.zeros(2, 1, 128, 128)
    logits, dense = deep.forward_dense(x, x)
    assert logits.shape == (2, 2) and dense.shape == (2, 4, 32, 32)
    assert deep.dense[0].in_channels == 32
    with pytest.raises(ValueError, match="compact_depth"):
        PRNetConfig(compact_depth=2)                 # the VGG-16 trunk has no such setting
    with pytest.raises(ValueError, match="compact_depth"):
        dataclasses.replace(base, compact_depth=0)


def test_the_delta_head_exists_with_its_weight_and_leaves_the_logits_alone():
    small = dict(backbone="compact", fusion="early", input_size=96, head_channels=16, fc=(32, 8),
                 input_channels=1)
    plain = PRNet(PRNetConfig(**small))
    assert not PRNetConfig(**small).delta_head and not hasattr(plain, "delta")
    cfg = PRNetConfig(**small, delta_weight=1.0)
    torch.manual_seed(0)
    model = PRNet(cfg).eval()
    assert cfg.delta_head and isinstance(model.delta, torch.nn.Linear)
    assert set(model.state_dict()) - set(plain.state_dict()) == {"delta.weight", "delta.bias"}
    before, after = torch.randn(3, 1, 96, 96), torch.randn(3, 1, 96, 96)
    with torch.no_grad():
        logits, delta = model.forward_delta(before, after)
        heads = model.forward_heads(before, after)
        hidden = model.classifier[:-1](model.fuse(model.trunk_before(torch.cat([before, after], 1))))
    assert logits.shape == (3, 2) and delta.shape == (3,)
    torch.testing.assert_close(model(before, after), logits)
    torch.testing.assert_close(heads[0], logits)
    assert heads[1] is None and torch.equal(heads[2], delta)
    torch.testing.assert_close(delta, model.delta(hidden)[:, 0])     # on the last hidden layer
    # with the dense head too: one pass gives all three
    both = PRNet(dataclasses.replace(cfg, dense_head=True)).eval()
    with torch.no_grad():
        logits, dense, delta = both.forward_heads(before, after)
        torch.testing.assert_close(both.forward_dense(before, after)[1], dense)
        torch.testing.assert_close(both.forward_delta(before, after)[1], delta)
    assert dense.shape == (3, 4, 24, 24) and delta.shape == (3,)
    with pytest.raises(ValueError, match="no dS head"):
        plain.forward_delta(before, after)
    for bad in (-1.0, float("nan")):
        with pytest.raises(ValueError, match="delta_weight must be at least 0"):
            PRNetConfig(**small, delta_weight=bad)
