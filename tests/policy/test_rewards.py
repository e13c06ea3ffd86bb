"""Reward values on constructed cases."""
import numpy as np
import pytest

from policy.env import Observation
from policy.rewards import (RewardConfig, angle_difference, grasp_reward, ground_truth_reward,
                            local_reward, make_push_reward, push_reward, ring_occupancy,
                            scene_changed)

S = 224


def obs(score=0.0, out=False, seg=None, depth=None):
    seg = np.zeros((S, S), np.uint8) if seg is None else seg
    depth = np.zeros((S, S), np.float32) if depth is None else depth
    return Observation(np.zeros((S, S, 3), np.uint8), depth, seg, np.zeros(0), score, out,
                       int(seg.max()))


def test_change_detection_is_the_released_rule():
    before = np.zeros((S, S), np.float32)
    after = before.copy()
    after.flat[:580] = 0.05
    assert not scene_changed(before, after)          # more than 580 px are needed
    after.flat[580] = 0.05
    assert scene_changed(before, after)
    small = before.copy()
    small.flat[:2000] = 0.01                         # below the 2 cm band: noise
    assert not scene_changed(before, small)
    huge = before.copy()
    huge.flat[:2000] = 0.5                           # above 0.3 m: not a push's change
    assert not scene_changed(before, huge)


def test_grasp_reward_is_equation_9():
    assert grasp_reward(True, 0.0) == 1.5
    assert grasp_reward(True, 10.0) == pytest.approx(1.3)
    assert grasp_reward(False, 45.0) == pytest.approx(-0.9)
    assert angle_difference(170.0, 10.0) == pytest.approx(20.0)
    assert angle_difference(0.0, 90.0) == 90.0 and angle_difference(45.0, 225.0) == 0.0


def test_push_reward_cases():
    cfg, gt = RewardConfig(), ground_truth_reward
    assert push_reward(gt, obs(0.2), obs(0.9, out=True), True, 0, cfg) == -5.0
    assert push_reward(gt, obs(0.2), obs(0.9), False, 0, cfg) == -0.1
    assert push_reward(gt, obs(0.2), obs(0.5), True, 0, cfg) == 0.5
    assert push_reward(gt, obs(0.5), obs(0.51), True, 0, cfg) == -0.5   # within chid's 0.02 margin


def test_local_reward_rings():
    seg = np.zeros((S, S), np.uint8)
    seg[100:120, 100:120] = 1
    seg[100:120, 120:140] = 2                        # touching neighbour
    apart = np.zeros((S, S), np.uint8)
    apart[100:120, 60:80] = 1
    apart[100:120, 120:140] = 2
    assert ring_occupancy(seg, 0, 6) > 0.2 and ring_occupancy(apart, 0, 6) == 0.0
    cfg = RewardConfig(push="local")
    assert local_reward(obs(seg=seg), obs(seg=apart), 0, cfg) == 0.5
    assert local_reward(obs(seg=apart), obs(seg=seg), 0, cfg) == -0.5
    assert local_reward(obs(seg=seg), obs(seg=apart), None, cfg) == -0.5


def test_prnet_push_reward_from_a_tiny_checkpoint(tmp_path):
    from prnet.checkpoint import save_checkpoint
    from prnet.model import PRNet, PRNetConfig

    path = tmp_path / "tiny.pt"
    save_checkpoint(path, PRNet(PRNetConfig(backbone="compact", input_size=128, head_channels=32,
                                            fc=(64, 32))))
    fn = make_push_reward("prnet", path)
    r = fn(obs(), obs(), 0, RewardConfig(push="prnet"))
    assert r in (0.5, -0.5)
    with pytest.raises(ValueError, match="checkpoint"):
        make_push_reward("prnet")
    with pytest.raises(ValueError, match="choose from"):
        RewardConfig(push="nope")
