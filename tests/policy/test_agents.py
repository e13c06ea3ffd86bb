"""The agents (policy/agents/): the registry, the scripted baselines on hand-made scenes with
known answers, and the Q-map decision rule (QMapPolicy, the DQN)."""
import subprocess
import sys

import numpy as np
import pytest
from scipy import ndimage

from chid.config import LabelConfig, PushConfig
from chid.push import direction_index
from chid.workspace import Workspace
from policy.agents.base import QMapPolicy
from policy.agents.learned import DQNPolicy
from policy.agents.registry import LEARNED, NAMES, SCRIPTED, agent_class, make_policy
from policy.agents.scripted import GraspOnly, RandomPusher, SeparationHeuristic
from policy.task.actions import GRASP, PUSH, Action
from policy.task.env import EnvConfig, Observation
from policy.task.masks import push_mask
from tests.policy.heightmaps import WS, S, heightmap


def scene(*blocks) -> Observation:
    """An observation of rectangular 5 cm blocks (r0, r1, c0, c1), block i being object i in
    the segmentation map."""
    seg = np.zeros((S, S), np.uint8)
    for i, (r0, r1, c0, c1) in enumerate(blocks):
        seg[r0:r1, c0:c1] = i + 1
    return Observation(np.zeros((S, S, 3), np.uint8), heightmap(*blocks), seg,
                       np.zeros(len(blocks)), 0.0, False, len(blocks))


EMPTY = scene()


# --- the registry ------------------------------------------------------------------------------

def test_the_registry_builds_every_agent_by_name():
    assert NAMES == ("dqn", "grasp-only", "heuristic", "random")
    assert SCRIPTED == {"grasp-only": GraspOnly, "random": RandomPusher,
                        "heuristic": SeparationHeuristic}
    assert set(LEARNED) == {"dqn"} and agent_class("dqn") is DQNPolicy
    for name in SCRIPTED:
        policy = make_policy(name)
        assert type(policy) is SCRIPTED[name] and policy.name == name
    with pytest.raises(ValueError, match=r"unknown policy 'nonsense'; choose from \['dqn', "
                                         r"'grasp-only', 'heuristic', 'random'\]"):
        make_policy("nonsense")


@pytest.mark.slow
def test_the_scripted_agents_run_without_torch():
    code = ("import sys\nimport numpy as np\nfrom policy.agents.registry import make_policy\n"
            "for name in ('grasp-only', 'random', 'heuristic'):\n"
            "    make_policy(name).reset(np.random.default_rng(0))\n"
            "print('torch' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["False"]


# --- the scripted baselines --------------------------------------------------------------------

def test_grasp_only_never_pushes_and_grasps_a_bar_across_its_short_side():
    bar = scene((100, 120, 90, 130))                 # 20 x 40 px: long along +x (cols)
    policy = GraspOnly()
    policy.reset(np.random.default_rng(0))
    assert policy.select(bar, PUSH) is None
    # at the bar's centre, the jaw along y (index 8, 90 deg) closes across the 7 cm side
    assert policy.select(bar, GRASP) == Action(GRASP, (110, 110), 8)
    # asked again about the unchanged scene: the next best jaws, 11.25 deg either side
    assert [policy.select(bar, GRASP).direction for _ in range(2)] == [7, 9]
    assert policy.select(EMPTY, GRASP) is None


def test_random_pusher_draws_its_push_from_the_mask_and_its_rng():
    obs = scene((100, 120, 90, 130))
    mask = push_mask(obs.depth)
    policy = RandomPusher()
    picks = []
    for _ in range(2):
        policy.reset(np.random.default_rng(5))
        picks.append([policy.select(obs, PUSH) for _ in range(20)])
    assert picks[0] == picks[1]                      # the same rng, the same pushes
    assert all(mask[a.pixel] for a in picks[0])
    assert len({a.direction for a in picks[0]}) > 8 and len({a.pixel for a in picks[0]}) == 20
    assert policy.select(EMPTY, PUSH) is None and policy.select(EMPTY, GRASP) is None


def test_heuristic_does_not_push_an_object_with_no_neighbour():
    policy = SeparationHeuristic()
    policy.reset(np.random.default_rng(0))
    assert policy.select(scene((100, 120, 90, 130)), PUSH) is None
    assert policy.select(scene((60, 80, 60, 80), (150, 170, 150, 170)), PUSH) is None
    assert policy.select(EMPTY, PUSH) is None


def test_heuristic_pushes_the_most_crowded_object_through_its_centre_then_the_next():
    # a T of four touching blocks: block 1 touches three, block 3 one (along its long side)
    obs = scene((100, 114, 80, 100), (100, 114, 100, 120), (100, 114, 120, 140),
                (114, 128, 100, 120))
    policy = SeparationHeuristic()
    policy.reset(np.random.default_rng(0))
    free = obs.seg == 0
    _, (rows, cols) = ndimage.distance_transform_edt(free, return_indices=True)
    targets, starts = [], []
    for _ in range(2 * policy.tries_per_target):  # the scene never changes: every push failed
        a = policy.select(obs, PUSH)
        target = int(obs.seg[rows[a.pixel], cols[a.pixel]]) - 1   # the object nearest the start
        centre = np.argwhere(obs.seg == target + 1).mean(axis=0)
        aim = centre - a.pixel
        assert free[a.pixel] and a.direction == direction_index(np.arctan2(aim[0], aim[1]))
        targets.append(target)
        starts.append(a.pixel)
    # tries_per_target starts behind the most crowded object, then the next most crowded one
    assert targets == [1, 1, 1, 3, 3, 3] and len(set(starts)) == 6


def test_heuristic_distances_come_from_the_configs():
    h = SeparationHeuristic()
    # chid's clearance cap 0.02 m, the push length 0.15 m and the 8 cm edge margin at 0.0035 m/px
    assert (h.ring_px, h.travel_px, h.edge_px) == (6, 43, 23)
    wide = SeparationHeuristic(EnvConfig(push=PushConfig(length=0.1),
                                         label=LabelConfig(clearance_cap=0.035)),
                               Workspace(x_min=0.1, x_max=0.9, y_min=-0.4, y_max=0.4, size=400))
    assert (wide.ring_px, wide.travel_px, wide.edge_px) == (18, 50, 40)   # 2 mm per pixel


def test_heuristic_pushes_away_from_the_crowd_but_not_off_the_table():
    h = SeparationHeuristic()
    away = np.array([0.0, 1.0])                      # +col, +x
    assert np.allclose(h.push_heading((112, 112), away, (224, 224)), away)
    near_edge = h.push_heading((112, 180), away, (224, 224))   # 43 px on would be 1 px from the edge
    assert near_edge[1] < np.cos(np.radians(22.5)) + 1e-9 and 180 + 43 * near_edge[1] <= 223 - 23


# --- the Q-map decision rule (eqs. 1-2) ---------------------------------------------------

def test_q_map_policies_do_not_repeat_an_action_that_changed_nothing():
    rows, cols = np.mgrid[:S, :S]
    q = np.stack([0.01 * d - 1e-4 * np.hypot(rows - 110, cols - 95) for d in range(16)])

    class Fixed(QMapPolicy):
        use_nms = False              # the masked argmax alone: known answers

        def q_maps(self, obs, kind):
            return q

    depth = heightmap((100, 120, 100, 114), (100, 120, 114, 126))
    color = np.zeros((S, S, 3), np.uint8)
    scene = Observation(color, depth, np.zeros((S, S), np.uint8), np.zeros(0), 0.0, False, 2)
    policy = Fixed()
    policy.reset(np.random.default_rng(0))
    radius = policy.retry_radius_m / WS.resolution
    first = policy.select(scene, PUSH)
    assert first.direction == 15
    second = policy.select(scene, PUSH)             # the same depth: the push changed nothing
    assert second.direction == 15 and np.hypot(*np.subtract(second.pixel, first.pixel)) > radius
    mask = push_mask(depth, workspace=WS)
    assert mask[first.pixel] and mask[second.pixel]
    moved = Observation(color, np.roll(depth, 12, axis=1), scene.seg, np.zeros(0), 0.0, False, 2)
    again = policy.select(moved, PUSH)              # the scene changed: every action is open
    assert again == Fixed().select(moved, PUSH)
    # when every action has been tried on an unchanged scene, the first choice comes back
    policy.retry_radius_m = 1.0                     # one try clears a whole heading
    picks = [policy.select(moved, PUSH) for _ in range(16)]
    assert [a.direction for a in picks[:15]] == list(range(14, -1, -1))   # next best headings
    assert picks[15] == again                       # none left untried: eq. (2) as it is

    # the DQN policy (the shipped nets) moves on the same way
    dqn = DQNPolicy(stop=False)
    dqn.reset(np.random.default_rng(0))
    a, b = dqn.select(scene, PUSH), dqn.select(scene, PUSH)
    assert a.direction != b.direction or np.hypot(*np.subtract(a.pixel, b.pixel)) > radius
