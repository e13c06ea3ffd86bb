"""The PR-Net weights that ship with the package: safe to load, reproduce their recorded outputs,
and serve as the default push reward."""
import numpy as np
import pytest
import torch

import prnet.shipped
from prnet.checkpoint import CheckpointError, load_model, read_checkpoint, save_checkpoint
from prnet.model import PRNet, PRNetConfig
from prnet.reward import PushReward
from prnet.shipped import (CHECK_DATA, check_probabilities, export, recorded_check,
                           shipped_checkpoint)

TINY = PRNetConfig(backbone="compact", input_size=128, head_channels=32, fc=(64, 32))


def test_the_shipped_file_is_small_plain_and_complete():
    path = shipped_checkpoint()
    assert path.stat().st_size < 5e6
    state = torch.load(path, map_location="cpu", weights_only=True)   # no code runs
    assert state["format"] == "prnet-checkpoint"
    assert not {"optimizer", "scheduler", "rng_cpu", "rng_loader"} & set(state)
    metrics = state["test_metrics"]
    assert metrics["n"] > 1000 and 0.5 < metrics["accuracy"] <= 1
    assert 0 <= metrics["ece"] <= 1 and 1 <= state["epoch"] <= state["train_config"]["epochs"]
    assert len(state["check"]["probability"]) == CHECK_DATA.pairs


def test_the_shipped_weights_reproduce_their_recorded_outputs(small_config, small_file):
    config, recorded, accuracy = recorded_check()
    # the self-check's file is the suite's small file, regenerated from its config
    assert config == small_config == CHECK_DATA
    p, labels = check_probabilities(load_model(shipped_checkpoint()), small_file)
    assert p.shape == recorded.shape
    assert np.max(np.abs(p - recorded)) < 1e-3
    # accuracy as recorded, up to pairs that sit on the decision threshold
    on_edge = np.count_nonzero(np.abs(recorded - 0.5) < 1e-3)
    assert abs(np.mean((p >= 0.5) == labels) - accuracy) <= on_edge / len(p)


def test_push_reward_without_a_path_is_the_shipped_model(small_file):
    import chid

    reward = PushReward(device="cpu")
    assert reward.checkpoint == shipped_checkpoint()
    pairs = chid.PushPairs(small_file, color=True)
    items = [pairs[i] for i in range(len(pairs))]
    before = np.stack([it["before"][0].numpy() for it in items])
    after = np.stack([it["after"][0].numpy() for it in items])
    colors = [np.stack([it[k].permute(1, 2, 0).numpy() for it in items])
              for k in ("before_color", "after_color")]
    r = reward(before, after, *colors)
    assert r.reward.shape == (len(items),) and set(np.unique(r.reward)) <= {-0.5, 0.5}
    np.testing.assert_allclose(r.probability, recorded_check()[1], atol=1e-3)


def test_push_reward_scores_with_batchnorm_folded_into_the_convolutions(small_file):
    import chid
    from prnet.model import frame, prepare

    reward = PushReward(device="cpu")
    has_bn = [any(isinstance(m, torch.nn.BatchNorm2d) for m in net.modules())
              for net in (reward.model, reward.net)]
    assert has_bn == [True, False]
    pairs = chid.PushPairs(small_file)
    before = torch.stack([pairs[i]["before"] for i in range(len(pairs))])
    after = torch.stack([pairs[i]["after"] for i in range(len(pairs))])
    cfg = reward.model.config
    b, a = frame(before, after, cfg)              # the object window, where the model has one
    with torch.no_grad():
        unfolded = torch.softmax(reward.model(prepare(b, cfg), prepare(a, cfg)), 1)[:, 1]
    np.testing.assert_allclose(reward.probability(before, after), unfolded.numpy(), atol=1e-3)


def test_the_policy_push_reward_defaults_to_the_shipped_model():
    from policy.task.rewards import PRNetPushReward, RewardConfig, make_push_reward

    assert RewardConfig().push == "prnet"
    fn = make_push_reward("prnet")
    assert isinstance(fn, PRNetPushReward) and fn.net.checkpoint == shipped_checkpoint()


def test_a_missing_shipped_file_is_one_clear_error(monkeypatch):
    monkeypatch.setattr(prnet.shipped, "SHIPPED_NAME", "absent.pt")
    with pytest.raises(CheckpointError, match="shipped PR-Net weights are missing"):
        PushReward()


def test_export_keeps_the_model_and_drops_the_training_state(tmp_path, small_file):
    net = PRNet(TINY).eval()
    src, dst = tmp_path / "best.pt", tmp_path / "shipped.pt"
    save_checkpoint(src, net, optimizer=torch.optim.SGD(net.parameters(), lr=0.1).state_dict(),
                    rng_cpu=torch.get_rng_state(), train_config={"epochs": 2}, epoch=2,
                    history=[{"epoch": 1}, {"epoch": 2}], val_acc=0.75)
    metrics = {"n": 10, "accuracy": 0.8, "ece": 0.02, "data": "/x/chid-test.h5", "breakdown": {}}
    check = export(src, dst, metrics, small_file)
    state = read_checkpoint(dst)
    assert {"optimizer", "rng_cpu", "breakdown"}.isdisjoint(state)
    assert state["test_metrics"] == {"n": 10, "accuracy": 0.8, "ece": 0.02}
    assert state["test_data"] == "chid-test.h5" and state["val_acc"] == 0.75
    p, labels = check_probabilities(load_model(src), small_file)
    np.testing.assert_allclose(check["probability"], p, atol=1e-6)
    assert check["accuracy"] == pytest.approx(np.mean((p >= 0.5) == labels))
    for k, v in net.state_dict().items():
        assert torch.equal(state["model"][k], v)
