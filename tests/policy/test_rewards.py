"""Reward values on constructed cases."""
import numpy as np
import pytest

from chid.config import LabelConfig
from chid.workspace import Workspace
from policy.task.actions import PUSH, Action
from policy.task.env import Observation
from policy.task.rewards import (RewardConfig, angle_difference, change_pixels, grasp_reward,
                            ground_truth_reward, local_max_q, local_q_reward, local_radius_px,
                            make_push_reward, push_reward, ring_occupancy, ring_px, ring_reward,
                            scene_changed)

LABEL, WS = LabelConfig(), Workspace()
PUSH_ACTION = Action(PUSH, (112, 112), 0)    # the executed push; only the local reward reads it

S = 224


def obs(score=0.0, out=False, seg=None, depth=None):
    seg = np.zeros((S, S), np.uint8) if seg is None else seg
    depth = np.zeros((S, S), np.float32) if depth is None else depth
    return Observation(np.zeros((S, S, 3), np.uint8), depth, seg, np.zeros(0), score, out,
                       int(seg.max()))


def test_change_detection_counts_an_area_at_the_maps_resolution():
    before = np.zeros((S, S), np.float32)
    after = before.copy()
    assert change_pixels(RewardConfig(), WS) == pytest.approx(65.3, abs=0.1)   # 8 cm^2 / 3.5 mm^2
    after.flat[:65] = 0.05
    assert not scene_changed(before, after)          # more than 65 px are needed
    after.flat[65] = 0.05
    assert scene_changed(before, after)
    small = before.copy()
    small.flat[:2000] = 0.01                         # below the 2 cm band: noise
    assert not scene_changed(before, small)
    huge = before.copy()
    huge.flat[:2000] = 0.5                           # above 0.3 m: not a push's change
    assert not scene_changed(before, huge)
    # the same area at twice the resolution is four times the pixels
    fine = Workspace(size=448)
    assert change_pixels(RewardConfig(), fine) == pytest.approx(4 * change_pixels(RewardConfig(), WS))


def box(d, r, c, h, w, height):
    d[r:r + h, c:c + w] = height
    return d


def disc(d, r, c, diameter, height, floor=None):
    rr, cc = np.mgrid[:S, :S]
    radius = np.hypot(rr - r, cc - c)
    d[radius <= diameter / 2] = height
    if floor is not None:                            # a vessel: its inside is its floor
        d[radius <= diameter / 2 - 1] = floor
    return d


def test_change_detection_sees_small_objects_move_and_leave():
    px = WS.resolution
    empty = np.zeros((S, S), np.float32)
    # a juice box (6.3 x 4 cm, 10.5 cm high) pushed 42 px (0.147 m) along +x
    jb = (round(0.063 / px), round(0.04 / px))
    before = box(empty.copy(), 100, 60, *jb, 0.105)
    after = box(empty.copy(), 100, 60 + 42, *jb, 0.105)
    assert np.count_nonzero(np.abs(after - before) >= 0.02) < 580   # the released count missed it
    assert scene_changed(before, after)                              # the area rule sees it
    # a tumbler (7.5 cm, 10 cm high, a 5 mm floor inside a 3 mm wall) pushed 30 px
    t = round(0.075 / px)
    assert scene_changed(disc(empty.copy(), 112, 80, t, 0.1, 0.005),
                         disc(empty.copy(), 112, 110, t, 0.1, 0.005))
    # a salt shaker at -10% size (4 cm, 9 cm high) lifted away: the smallest footprint
    shaker = disc(empty.copy(), 60, 60, 0.9 * 0.044 / px, 0.09)
    assert scene_changed(box(shaker.copy(), 120, 120, *jb, 0.105), box(empty.copy(), 120, 120, *jb, 0.105))
    # a push that moved nothing, and one that nudged the juice box by 1 px (3.5 mm): no change
    assert not scene_changed(before, before.copy())
    assert not scene_changed(before, box(empty.copy(), 100, 61, *jb, 0.105))


def test_grasp_reward_is_equation_9():
    assert grasp_reward(True, 0.0) == 1.5
    assert grasp_reward(True, 10.0) == pytest.approx(1.3)
    assert grasp_reward(False, 45.0) == pytest.approx(-0.9)
    assert angle_difference(170.0, 10.0) == pytest.approx(20.0)
    assert angle_difference(0.0, 90.0) == 90.0 and angle_difference(45.0, 225.0) == 0.0


def test_push_reward_cases():
    cfg, gt = RewardConfig(), ground_truth_reward
    assert push_reward(gt, obs(0.2), obs(0.9, out=True), True, PUSH_ACTION, 0, cfg, LABEL, WS) == -5.0
    assert push_reward(gt, obs(0.2), obs(0.9), False, PUSH_ACTION, 0, cfg, LABEL, WS) == -0.1
    assert push_reward(gt, obs(0.2), obs(0.5), True, PUSH_ACTION, 0, cfg, LABEL, WS) == 0.5
    assert push_reward(gt, obs(0.5), obs(0.51), True, PUSH_ACTION, 0, cfg, LABEL, WS) == -0.5  # within 0.02
    # the margin is the environment's label config's
    assert push_reward(gt, obs(0.5), obs(0.51), True, PUSH_ACTION, 0, cfg, LabelConfig(margin=0.005), WS) == 0.5


def test_ring_width_is_the_clearance_cap_in_pixels():
    assert ring_px(LABEL, WS) == 6                   # 0.02 m / 0.0035 m/px = 5.7
    assert ring_px(LabelConfig(clearance_cap=0.035), WS) == 10


def test_ring_reward_reads_the_segmentation_around_the_pushed_object():
    seg = np.zeros((S, S), np.uint8)
    seg[100:120, 100:120] = 1
    seg[100:120, 120:140] = 2                        # touching neighbour
    apart = np.zeros((S, S), np.uint8)
    apart[100:120, 60:80] = 1
    apart[100:120, 120:140] = 2
    # the 6 px ring around the 20 x 20 px block has 576 px; the neighbour covers its 6 x 20 px
    # right side
    assert ring_occupancy(seg, 0, 6) == pytest.approx(120 / 576)
    assert ring_occupancy(apart, 0, 6) == 0.0
    surrounded = np.full((S, S), 2, np.uint8)
    surrounded[100:120, 100:120] = 1
    assert ring_occupancy(surrounded, 0, 6) == 1.0
    assert ring_occupancy(seg, 2, 6) == 0.0          # no object 2 on the map
    cfg = RewardConfig(push="ring")
    assert ring_reward(obs(seg=seg), obs(seg=apart), PUSH_ACTION, 0, cfg, LABEL, WS) == 0.5
    assert ring_reward(obs(seg=apart), obs(seg=seg), PUSH_ACTION, 0, cfg, LABEL, WS) == -0.5
    assert ring_reward(obs(seg=seg), obs(seg=apart), PUSH_ACTION, None, cfg, LABEL, WS) == -0.5
    assert make_push_reward("ring") is ring_reward


def test_local_area_is_the_push_length_around_the_push_point():
    assert local_radius_px(0.15, WS) == 43            # 0.15 m / 0.0035 m/px = 42.9
    assert local_radius_px(0.15, Workspace(size=448)) == 86


def test_local_q_reward_is_the_rise_of_the_largest_q_near_the_push_point():
    before = np.zeros((16, S, S), np.float32)
    before[3, 50, 50] = 0.25
    before[7, 150, 150] = 0.9                        # far from the push: never read
    after = before.copy()
    after[3, 50, 50] = 0.0
    after[11, 50, 60] = 0.75                         # 10 px away, another heading
    assert local_max_q(before, (50, 50), 10) == pytest.approx(0.25)
    assert local_max_q(after, (50, 50), 10) == pytest.approx(0.75)   # on the disk's edge
    assert local_max_q(after, (50, 50), 9) == pytest.approx(0.0)     # just outside it
    assert local_max_q(before, (150, 150), 0) == pytest.approx(0.9)
    assert local_q_reward(before, after, (50, 50), 10) == 0.5        # rose by 0.5
    assert local_q_reward(after, before, (50, 50), 10) == -0.5       # fell by 0.5
    assert local_q_reward(before, before, (50, 50), 10) == -0.5      # no rise: margin 0
    assert local_q_reward(before, after, (50, 50), 10, RewardConfig(local_q_margin=0.5)) == -0.5
    assert local_q_reward(before, after, (50, 50), 10, RewardConfig(local_q_margin=0.49)) == 0.5
    # a disk clipped by the border; negative Q (a DQN's usual) compares the same way
    edge = np.full((16, S, S), -0.4, np.float32)
    lower = edge - 0.1
    assert local_max_q(edge, (0, 0), 5) == pytest.approx(-0.4)
    assert local_q_reward(lower, edge, (0, 0), 5) == 0.5
    with pytest.raises(ValueError, match="not within"):
        local_max_q(edge, (-20, -20), 5)
    # it needs a Q network, so the environment's registry refuses to build it
    with pytest.raises(ValueError, match="reads a Q network"):
        make_push_reward("local")
    assert RewardConfig(push="local").push == "local"


@pytest.mark.slow          # imports torch
def test_prnet_push_reward_from_a_tiny_checkpoint(tmp_path):
    from prnet.checkpoint import save_checkpoint
    from prnet.model import PRNet, PRNetConfig

    path = tmp_path / "tiny.pt"
    save_checkpoint(path, PRNet(PRNetConfig(backbone="compact", input_size=128, head_channels=32,
                                            fc=(64, 32))))
    from prnet.reward import PushReward

    fn = make_push_reward("prnet", path)
    before = np.zeros((S, S), np.float32)
    after = before.copy()
    after[100:120, 100:120] = 0.05
    r = fn(obs(depth=before), obs(depth=after), PUSH_ACTION, 0, RewardConfig(push="prnet"), LABEL, WS)
    p = float(PushReward(path, "cpu").probability(before, after)[0])
    assert r == (0.5 if p >= 0.5 else -0.5)          # the network's judgement of these maps
    with pytest.raises(ValueError, match="no such checkpoint"):    # prnet.CheckpointError
        make_push_reward("prnet", tmp_path / "missing.pt")
    with pytest.raises(ValueError, match="choose from"):
        RewardConfig(push="nope")


@pytest.mark.slow
def test_an_episode_with_the_ground_truth_reward_does_not_import_torch():
    """PR-Net (torch) is imported only when the prnet push reward is asked for."""
    import subprocess
    import sys

    code = """
import sys
import policy.agents.registry, policy.task.env, policy.evaluation.protocol
from chid.catalogue import load_catalogue
from chid.sim import Simulation
from policy.task.rewards import make_push_reward
config = policy.evaluation.protocol.EvalConfig(policy="heuristic", objects=(3, 3), scenes_per_n=1,
                                    max_pushes=2, grasps_per_object=1)
sim = Simulation()
env = policy.task.env.PushGraspEnv(sim, load_catalogue(None), config.env_config(),
                              make_push_reward("ground_truth"))
row = policy.evaluation.protocol.run_episode(env, policy.agents.registry.make_policy("heuristic"), config, 3, 0)
assert row["pushes"] + row["grasp_attempts"] > 0, row
print(sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "torchvision")))
"""
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"


def test_final_reward_is_model_1():
    from policy.task.rewards import final_reward
    cfg = RewardConfig()
    assert final_reward(obs(0.4), obs(1.0), PUSH_ACTION, 0, cfg, LABEL, WS) == 0.5  # the separating push
    assert final_reward(obs(0.4), obs(0.9), PUSH_ACTION, 0, cfg, LABEL, WS) == 0.0  # progress: no reward
    assert final_reward(obs(1.0), obs(1.0), PUSH_ACTION, 0, cfg, LABEL, WS) == 0.0  # separated already
    fn = make_push_reward("final")
    assert push_reward(fn, obs(0.4), obs(1.0, out=True), True, PUSH_ACTION, 0, cfg, LABEL, WS) == -5.0
    assert push_reward(fn, obs(0.4), obs(0.4), False, PUSH_ACTION, 0, cfg, LABEL, WS) == -0.1
