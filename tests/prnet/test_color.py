"""The color input end to end: dataset -> model -> checkpoint -> reward."""
import numpy as np
import pytest
import torch

import chid
from prnet.checkpoint import load_model, save_checkpoint
from prnet.data import InMemoryBatches, PairDataset
from prnet.model import IMAGENET_MEAN, PRNet, PRNetConfig, input_channels, prepare
from prnet.reward import PushReward
from prnet.config import TrainConfig
from prnet.train import main

COLOR = PRNetConfig(backbone="compact", fusion="early", input_size=96, head_channels=32, fc=(64, 32),
                    dropout=0.1, input_channels=1, color=True)


def test_items_carry_depth_then_rgb(color_toy_file):
    pairs = chid.PushPairs(color_toy_file, color=True)
    before, after, label, _, _ = PairDataset(pairs, color=True)[1]
    item = pairs[1]
    assert before.shape == (4, 224, 224) and label == 1
    assert torch.equal(before[0], item["before"][0])
    assert torch.equal(after[1:], item["after_color"].float() / 255)
    memory = InMemoryBatches(pairs, PRNetConfig(input_size=96), batch_size=4, shuffle=False, drop_last=False,
                             reverse_negatives=False, generator=None, workers=0, color=True)
    b, a, y, _, _ = next(iter(memory))
    assert b.shape == (4, 4, 96, 96) and torch.equal(y, torch.tensor([0, 1, 0, 1]))
    # uint8 storage of the area-resized colour: within half a level of the float resize
    ref = torch.nn.functional.interpolate(torch.stack([PairDataset(pairs, color=True)[i][1]
                                                       for i in range(4)]), size=96, mode="area")
    assert (a - ref).abs().max() <= 0.5 / 255 + 1e-6


def test_prepare_standardises_the_colour_with_the_configs_values():
    maps = torch.zeros(2, 4, 96, 96)
    maps[:, 1:] = 0.5
    x = prepare(maps, COLOR)
    assert x.shape == (2, input_channels(COLOR), 96, 96) == (2, 4, 96, 96)
    expected = (0.5 - np.array(IMAGENET_MEAN)) / np.array(COLOR.color_std)
    assert np.allclose(x[0, 1:, 0, 0].numpy(), expected, atol=1e-6)
    with pytest.raises(ValueError, match="4 map channels"):
        prepare(maps[:, :1], COLOR)
    with pytest.raises(ValueError, match="compact trunk"):
        PRNetConfig(color=True)


def test_checkpoint_keeps_the_colour_normalisation_and_the_reward_uses_it(tmp_path):
    cfg = PRNetConfig(**{**COLOR.__dict__, "color_mean": (0.1, 0.2, 0.3)})
    torch.manual_seed(0)
    net = PRNet(cfg).eval()
    path = tmp_path / "color.pt"
    save_checkpoint(path, net)
    assert load_model(path).config == cfg
    rng = np.random.default_rng(0)
    depth = rng.uniform(0, 0.05, (3, 224, 224)).astype(np.float32)
    color = rng.integers(0, 256, (3, 224, 224, 3), dtype=np.uint8)
    reward = PushReward(path, device="cpu")
    r = reward(depth, depth[::-1].copy(), color, color[::-1].copy())
    maps = [torch.cat([torch.from_numpy(d.copy())[:, None],
                       torch.from_numpy(c.copy()).permute(0, 3, 1, 2).float() / 255], dim=1)
            for d, c in ((depth, color), (depth[::-1], color[::-1]))]
    with torch.no_grad():
        p = torch.softmax(net(prepare(maps[0], cfg), prepare(maps[1], cfg)), 1)[:, 1].numpy()
    assert np.allclose(r.probability, p, atol=1e-5)
    with pytest.raises(ValueError, match="color input"):
        reward(depth, depth)


@pytest.mark.slow
def test_a_colour_model_learns_what_depth_cannot_show(color_toy_file, tmp_path):
    cfg = TrainConfig(train=str(color_toy_file), out=str(tmp_path / "run"), model=COLOR, epochs=4,
                      batch_size=16, optimizer="adam", lr=3e-3, weight_decay=1e-4,
                      schedule="cosine", workers=0, val_fraction=0.25, in_memory=True)
    assert main(cfg, progress=False)["best_val_acc"] >= 0.9
