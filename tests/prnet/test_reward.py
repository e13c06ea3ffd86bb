"""PushReward's options: its torch threads, flip test-time augmentation and averaged checkpoints."""
import numpy as np
import pytest
import torch

from prnet.checkpoint import save_checkpoint
from prnet.model import PRNet, PRNetConfig
from prnet.reward import FLIPS, SMALL_BATCH, PushReward, torch_threads

# whole maps (no window), so that a flip of the map is a flip of the network's input
WHOLE = PRNetConfig(backbone="compact", fusion="early", input_size=96, head_channels=16,
                    fc=(32, 16), input_channels=1)


def _checkpoint(path, seed):
    torch.manual_seed(seed)
    save_checkpoint(path, PRNet(WHOLE).eval())
    return path


@pytest.fixture
def maps():
    rng = np.random.default_rng(0)
    before = np.zeros((3, 224, 224), np.float32)
    after = np.zeros_like(before)
    for i in range(3):   # blocks of objects, off the centre so that the flips differ
        r, c = rng.integers(20, 140, size=2)
        before[i, r:r + 40, c:c + 25] = 0.05
        after[i, r:r + 40, c:c + 10] = 0.05
        after[i, r + 5:r + 35, c + 18:c + 30] = 0.08
    return before, after


def test_threads_follow_the_batch_size_unless_given(tmp_path):
    path = _checkpoint(tmp_path / "a.pt", 0)
    auto, two = PushReward(path, "cpu"), PushReward(path, "cpu", threads=2)
    assert auto.threads_for(1) == auto.threads_for(SMALL_BATCH) == 1
    assert auto.threads_for(SMALL_BATCH + 1) is None
    assert two.threads_for(1) == two.threads_for(1000) == 2
    with pytest.raises(ValueError, match="threads must be at least 1"):
        PushReward(path, "cpu", threads=0)


def test_a_call_leaves_the_process_threads_as_they_were(tmp_path, maps):
    path = _checkpoint(tmp_path / "a.pt", 0)
    before = torch.get_num_threads()
    seen = []
    reward = PushReward(path, "cpu", threads=1 if before > 1 else 2)
    net = reward.nets[0]
    reward.nets[0] = lambda b, a: (seen.append(torch.get_num_threads()), net(b, a))[1]
    reward(*maps)
    assert seen == [reward.threads] and torch.get_num_threads() == before
    with pytest.raises(RuntimeError), torch_threads(reward.threads):
        raise RuntimeError
    assert torch.get_num_threads() == before


def _slanted(before, after):
    """Logits of a stand-in net that weighs each pixel by its row and column, so that every flip
    of its input changes its output (an untrained PR-Net's P hardly moves from its bias)."""
    side = before.shape[-1]
    ramp = torch.linspace(0, 1, side)
    weight = ramp[:, None] + 2 * ramp[None, :] ** 2
    s = ((before - after) * weight).mean((1, 2, 3))
    return torch.stack([torch.zeros_like(s), 3 * s], dim=1)


def test_flip_tta_is_the_mean_over_the_four_flips(tmp_path, maps):
    path = _checkpoint(tmp_path / "a.pt", 0)
    plain, tta = PushReward(path, "cpu"), PushReward(path, "cpu", flips=True)
    plain.nets[0] = tta.nets[0] = _slanted
    b, a = (torch.as_tensor(m) for m in maps)
    each = [plain.probability(b.flip(d) if d else b, a.flip(d) if d else a) for d in FLIPS]
    assert not np.allclose(each[0], each[3], atol=1e-3)     # the flips do see different inputs
    # the resize to 96 px commutes with the flips (its windows are symmetric) to float rounding
    np.testing.assert_allclose(tta.probability(b, a), np.mean(each, axis=0), atol=1e-5)
    assert tta(b, a).reward.shape == (3,)


def test_several_checkpoints_average_their_probabilities(tmp_path, maps):
    paths = [_checkpoint(tmp_path / f"{k}.pt", k) for k in range(2)]
    both = PushReward(paths, "cpu")
    assert both.checkpoint == paths[0] and both.checkpoints == tuple(paths)
    assert len(both.models) == len(both.nets) == 2
    nets = [_slanted, lambda b, a: _slanted(a, b)]    # two models that disagree
    both.nets = nets
    one = []
    for path, net in zip(paths, nets):
        single = PushReward(path, "cpu")
        single.nets[0] = net
        one.append(single.probability(*maps))
    assert not np.allclose(one[0], one[1], atol=1e-3)
    np.testing.assert_allclose(both.probability(*maps), (one[0] + one[1]) / 2, atol=1e-6)
    with pytest.raises(ValueError, match="needs a checkpoint"):
        PushReward([], "cpu")


def test_delta_is_the_heads_prediction_per_pair_and_none_without_the_head(tmp_path, maps):
    import dataclasses

    from prnet.model import frame, prepare

    plain_path = _checkpoint(tmp_path / "plain.pt", 0)
    torch.manual_seed(1)
    model = PRNet(dataclasses.replace(WHOLE, delta_weight=1.0)).eval()
    with torch.no_grad():                 # a bias that moves dS off 0, as a trained head's would
        model.delta.bias.fill_(0.3)
    save_checkpoint(tmp_path / "delta.pt", model)
    plain, head = PushReward(plain_path, "cpu"), PushReward(tmp_path / "delta.pt", "cpu")
    assert plain(*maps).delta is None
    r = head(*maps)
    assert r.delta.shape == r.probability.shape == (3,) and r.delta.dtype == np.float32
    assert set(np.unique(r.reward)) <= {-0.5, 0.5}
    b, a = (torch.as_tensor(m)[:, None] for m in maps)
    b, a = frame(b, a, model.config)
    with torch.no_grad():
        logits, expected = model.forward_delta(prepare(b, model.config), prepare(a, model.config))
    # the reward's BatchNorm is folded into the convolutions: equal to float rounding
    np.testing.assert_allclose(r.delta, expected.numpy(), atol=1e-4)
    np.testing.assert_allclose(r.probability, torch.softmax(logits, 1)[:, 1].numpy(), atol=1e-4)
    assert np.abs(r.delta - 0.3).max() > 1e-3      # per pair, not the bias alone
    one = head(maps[0][1], maps[1][1])             # one pair as (H, W)
    assert one.delta.shape == (1,) and one.delta[0] == pytest.approx(r.delta[1], abs=1e-5)
    # several checkpoints: the mean of the heads' predictions, a model without one left out
    mixed = PushReward([plain_path, tmp_path / "delta.pt"], "cpu")
    np.testing.assert_allclose(mixed(*maps).delta, r.delta, atol=1e-6)
    tta = PushReward(tmp_path / "delta.pt", "cpu", flips=True)
    each = [head(m0[..., ::s0, ::s1], m1[..., ::s0, ::s1]).delta
            for m0, m1 in [maps] for s0, s1 in ((1, 1), (1, -1), (-1, 1), (-1, -1))]
    assert not np.allclose(each[0], each[3], atol=1e-5)     # the flips do see different inputs
    np.testing.assert_allclose(tta(*maps).delta, np.mean(each, axis=0), atol=1e-5)
