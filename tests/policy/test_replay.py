import numpy as np
import pytest
import torch

from policy.config import ReplayConfig
from policy.learning.replay import FIELDS, PrioritizedReplay, SumTree, beta

SIZE = 16


def fill(replay, n, map_size=SIZE, start=0):
    rng = np.random.default_rng(start)
    for i in range(start, start + n):
        color = rng.integers(0, 256, (map_size, map_size, 3), dtype=np.uint8)
        depth = rng.uniform(0, 0.1, (map_size, map_size)).astype(np.float32)
        replay.add(color, depth, (i % 16, i % map_size, (3 * i) % map_size), float(i), i % 2 == 0,
                   color[::-1].copy(), depth[::-1].copy())


def chi_square(counts, probabilities):
    expected = probabilities * counts.sum()
    return float(((counts - expected) ** 2 / expected).sum())


CHI2_7_DOF_999 = 24.3        # chi-square 0.999 quantile at 7 degrees of freedom


def draw_counts(replay, rng, draws=400, batch=50):
    counts = np.zeros(len(replay))
    for _ in range(draws):
        np.add.at(counts, replay.sample(batch, rng, step=0)["index"], 1)
    return counts


def test_sampling_frequencies_follow_the_priorities_and_move_with_their_updates():
    replay = PrioritizedReplay(ReplayConfig(capacity=8, size=SIZE))
    fill(replay, 8)
    td = np.array([0.1, 0.5, 1.0, 2.0, 0.2, 3.0, 0.05, 1.5])
    replay.update_priorities(np.arange(8), td)
    expected = (td + 1e-6) ** 0.6 / ((td + 1e-6) ** 0.6).sum()
    assert np.allclose(replay.probabilities(), expected)
    rng = np.random.default_rng(0)
    counts = draw_counts(replay, rng)
    assert chi_square(counts, expected) < CHI2_7_DOF_999

    replay.update_priorities([5, 0], [0.0, 4.0])          # the most likely becomes the least
    moved = replay.probabilities()
    assert moved[0] > moved[5] and moved[5] < 1e-3
    counts = draw_counts(replay, rng)
    assert chi_square(counts, moved) < CHI2_7_DOF_999
    assert chi_square(counts, expected) > 10 * CHI2_7_DOF_999


def test_new_transitions_enter_at_the_largest_priority_seen():
    replay = PrioritizedReplay(ReplayConfig(capacity=8, size=SIZE))
    fill(replay, 3)
    assert np.allclose(replay.probabilities(), 1 / 3)     # max priority starts at 1
    replay.update_priorities([0, 1, 2], [2.5, 0.1, 0.3])
    fill(replay, 1, start=3)
    assert np.isclose(replay.tree.get(3), (2.5 + 1e-6) ** 0.6)


def test_importance_weights_are_normalised_by_the_largest():
    config = ReplayConfig(capacity=4, size=SIZE, beta_start=0.4, beta_steps=100)
    replay = PrioritizedReplay(config)
    fill(replay, 4)
    td = np.array([1.0, 2.0, 4.0, 8.0])
    replay.update_priorities(np.arange(4), td)
    p = replay.probabilities()
    for step in (0, 50, 100, 1000):
        batch = replay.sample(64, np.random.default_rng(step), step)
        b = beta(step, config)
        want = (4 * p[batch["index"]]) ** -b / (4 * p.min()) ** -b
        assert np.allclose(batch["weight"], want, rtol=1e-6)
        assert batch["weight"].max() <= 1.0 and np.isclose(batch["weight"].min(), (p.min() / p.max()) ** b)


def test_beta_anneals_linearly_to_one():
    config = ReplayConfig(beta_start=0.4, beta_end=1.0, beta_steps=1000)
    assert beta(0, config) == pytest.approx(0.4)
    assert beta(500, config) == pytest.approx(0.7)
    assert beta(1000, config) == pytest.approx(1.0)
    assert beta(5000, config) == pytest.approx(1.0)


def test_a_full_buffer_overwrites_its_oldest_transitions():
    replay = PrioritizedReplay(ReplayConfig(capacity=4, size=SIZE))
    fill(replay, 4)
    replay.update_priorities(np.arange(4), [0.0, 0.0, 0.0, 0.0])
    fill(replay, 2, start=4)
    assert len(replay) == 4 and replay.position == 2
    assert sorted(replay.data["reward"].tolist()) == [2.0, 3.0, 4.0, 5.0]
    assert replay.data["reward"][0] == 4.0 and replay.data["reward"][1] == 5.0
    p = replay.probabilities()                            # the new ones at max priority (1)
    assert p[0] == p[1] and p[0] > 1000 * p[2]


def test_stored_transitions_are_compact_and_decode_to_meters_and_map_pixels():
    replay = PrioritizedReplay(ReplayConfig(capacity=2, size=SIZE))
    depth = np.full((2 * SIZE, 2 * SIZE), 0.0313, np.float32)
    depth[:4, :4] = 0.1
    color = np.full((2 * SIZE, 2 * SIZE, 3), 200, np.uint8)
    replay.add(color, depth, (7, 21, 10), 1.0, True, color, depth)     # 32 px maps -> 16 px
    for f in FIELDS:
        assert replay.data[f.name].dtype == np.dtype(f.dtype)
        assert replay.data[f.name].shape[1:] == f.concrete_shape(SIZE)
    assert replay.data["depth"][0, 5, 5] == 313                       # 0.1 mm units
    assert tuple(replay.data["action"][0]) == (7, 10, 5)
    batch = replay.sample(1, np.random.default_rng(0), 0)
    assert batch["depth"].dtype == np.float32
    assert batch["depth"][0, 0, 0] == pytest.approx(0.1) and batch["depth"][0, 5, 5] == pytest.approx(0.0313)
    assert batch["color"].dtype == np.uint8 and bool(batch["done"][0])


def test_a_bad_transition_names_every_problem():
    replay = PrioritizedReplay(ReplayConfig(capacity=2, size=SIZE))
    values = replay.encode(np.zeros((SIZE, SIZE, 3), np.uint8), np.zeros((SIZE, SIZE)), (0, 1, 1),
                           0.0, False, np.zeros((SIZE, SIZE, 3), np.uint8), np.zeros((SIZE, SIZE)))
    replay.validate(values)
    values["color"] = values["color"].astype(np.float32)
    del values["reward"]
    with pytest.raises(ValueError, match=r"color: need uint8.*missing field .reward."):
        replay.validate(values)
    with pytest.raises(ValueError, match="outside|inside"):
        replay.add(np.zeros((SIZE, SIZE, 3), np.uint8), np.zeros((SIZE, SIZE)), (0, SIZE, 0), 0.0,
                   False, np.zeros((SIZE, SIZE, 3), np.uint8), np.zeros((SIZE, SIZE)))


def test_state_round_trips_through_a_weights_only_checkpoint(tmp_path):
    config = ReplayConfig(capacity=8, size=SIZE)
    replay = PrioritizedReplay(config)
    fill(replay, 11)                                      # wrapped around
    replay.update_priorities([1, 4, 6], [0.3, 2.0, 0.01])
    torch.save(replay.state_dict(), tmp_path / "replay.pt")
    restored = PrioritizedReplay(config)
    restored.load_state_dict(torch.load(tmp_path / "replay.pt", weights_only=True))
    assert (restored.position, len(restored), restored.max_priority) == (3, 8, replay.max_priority)
    assert np.array_equal(restored.probabilities(), replay.probabilities())
    a = replay.sample(5, np.random.default_rng(1), 10)
    b = restored.sample(5, np.random.default_rng(1), 10)
    for name in a:
        assert np.array_equal(a[name], b[name]), name
    with pytest.raises(ValueError, match="capacity"):
        PrioritizedReplay(ReplayConfig(capacity=16, size=SIZE)).load_state_dict(replay.state_dict())


def test_sum_tree_finds_the_leaf_of_each_prefix_sum():
    tree = SumTree(5)
    tree.set(np.arange(5), [1.0, 0.0, 2.0, 3.0, 4.0])
    assert tree.total == 10.0
    assert tree.find(np.array([0.0, 0.99, 1.0, 2.99, 3.0, 5.99, 6.0, 9.99])).tolist() == \
        [0, 0, 2, 2, 3, 3, 4, 4]
