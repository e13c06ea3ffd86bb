import numpy as np
import pytest
import torch

from chid.push import direction_angle
from policy.learning.dqn import (
    dqn_loss,
    epsilon,
    make_optimizer,
    make_target,
    next_q_double,
    next_q_max,
    executed_q,
    seed_everything,
    separation_target,
    supervised_update,
    sync_target,
    td_target,
    to_tensors,
    update,
)
from policy.config import PRESETS, DQNConfig, QNetConfig, ReplayConfig
from policy.nets.qnet import QNet
from policy.learning.replay import PrioritizedReplay


def test_epsilon_anneals_from_0_4_to_0_1():
    config = DQNConfig()
    assert epsilon(0, config) == pytest.approx(0.4)
    assert epsilon(config.epsilon_steps // 2, config) == pytest.approx(0.25)
    assert epsilon(config.epsilon_steps, config) == pytest.approx(0.1)
    assert epsilon(10 * config.epsilon_steps, config) == pytest.approx(0.1)


def test_td_target_bootstraps_unless_done():
    y = td_target(torch.tensor([1.0, 0.0, 0.5]), torch.tensor([True, False, False]),
                  torch.tensor([3.0, 2.0, -1.0]), gamma=0.5)
    assert torch.allclose(y, torch.tensor([1.0, 1.0, 0.0]))
    y = td_target(torch.tensor([1.0, 0.0, 0.5]), torch.tensor([True, False, False]),
                  torch.tensor([3.0, 2.0, -1.0]), gamma=0.0)       # policy-train --gamma 0
    assert torch.allclose(y, torch.tensor([1.0, 0.0, 0.5]))


def test_next_q_max_respects_a_mask():
    class Fixed(torch.nn.Module):
        def forward(self, color, depth, angles):
            return torch.arange(2 * 2 * 4 * 4, dtype=torch.float32).view(2, 2, 4, 4)
    mask = torch.zeros(2, 4, 4, dtype=torch.bool)
    mask[0, 1, 2] = True
    q = next_q_max(Fixed(), None, None, None, mask)
    assert q.tolist() == [float(16 + 4 + 2), 0.0]            # heading 1 wins; an empty mask gives 0
    assert next_q_max(Fixed(), None, None, None).tolist() == [31.0, 63.0]


def test_double_dqn_values_the_online_argmax_by_the_target_net():
    class Fixed(torch.nn.Module):
        """Q(s, k, r, c) = scale * (16 k + 4 r + c) + offset on (2, R, 4, 4) maps; with
        ``flip`` the rows are reversed, so its argmax differs from the other net's."""
        def __init__(self, scale=1.0, offset=0.0, flip=False):
            super().__init__()
            self.scale, self.offset, self.flip = scale, offset, flip

        def forward(self, color, depth, angles):
            angles = torch.as_tensor(angles)
            k = angles.expand(2, -1) if angles.ndim == 1 else angles      # headings by index
            q = 16 * k[:, :, None, None] + 4 * torch.arange(4.0)[:, None] + torch.arange(4.0)
            return self.scale * (q.flip(2) if self.flip else q) + self.offset
    angles = torch.arange(2.0)                                 # "headings" 0 and 1
    mask = torch.zeros(2, 4, 4, dtype=torch.bool)
    mask[0, 1, 2] = mask[0, 3, 0] = True
    online, target = Fixed(flip=True), Fixed(scale=-1.0, offset=100.0)
    # online's masked argmax for state 0: heading 1, row 1 (flipped row 2 scores higher than
    # flipped row 0), col 2; the target values that pixel: 100 - (16 + 4 + 2); state 1's mask
    # is empty: 0
    q = next_q_double(online, target, None, None, angles, mask)
    assert q.tolist() == [100.0 - 22.0, 0.0]
    # unmasked: online's argmax is heading 1, row 0 (flipped), col 3 for both states
    assert next_q_double(online, target, None, None, angles).tolist() == [100.0 - 19.0] * 2
    # one net in both roles: the target net's own max, i.e. DQN's target
    same = Fixed(scale=0.5, offset=-3.0)
    assert torch.equal(next_q_double(same, same, None, None, angles, mask),
                       next_q_max(same, None, None, angles, mask))


def test_double_dqn_on_a_real_net_picks_one_heading_per_sample_and_keeps_batchnorm():
    torch.manual_seed(0)
    config = QNetConfig(trunk="compact", input_size=16, compact_channels=(4, 4, 4), head_channels=4)
    online, target = QNet(config).train(), make_target(QNet(config))
    color = torch.randint(0, 255, (3, 16, 16, 3), dtype=torch.uint8)
    depth = torch.rand(3, 16, 16) * 0.1
    angles = torch.as_tensor(direction_angle(np.arange(16)), dtype=torch.float32)
    stats = [b.clone() for b in online.buffers()]
    value = next_q_double(online, target, color, depth, angles)
    assert online.training and all(torch.equal(a, b) for a, b in zip(stats, online.buffers()))
    with torch.no_grad():
        q_online = online.eval()(color, depth, angles)
        q_target = target(color, depth, angles)
    best = q_online.flatten(1).argmax(1)
    want = q_target.flatten(1)[torch.arange(3), best]
    assert torch.allclose(value, want, atol=1e-5)
    assert (value <= q_target.flatten(1).amax(1) + 1e-6).all()


def test_loss_gradient_reaches_only_the_executed_pixel():
    torch.manual_seed(0)
    q = torch.randn(3, 16, 8, 8, requires_grad=True)
    actions = torch.tensor([[5, 2, 7], [0, 0, 0], [15, 7, 3]])
    targets = torch.tensor([0.3, 5.0, -0.2])                   # sample 1 beyond the Huber delta
    weights = torch.tensor([1.0, 0.5, 0.25])
    loss, td = dqn_loss(q, actions, targets, weights)
    loss.backward()
    executed = torch.zeros_like(q, dtype=torch.bool)
    executed[torch.arange(3), actions[:, 0], actions[:, 1], actions[:, 2]] = True
    assert (q.grad[~executed] == 0).all()
    picked = q.detach()[executed]
    assert torch.allclose(td, targets - picked)
    # d/dq of w * huber(q - y) / B: w (q - y) / B inside the delta, w sign(q - y) / B outside
    want = weights * torch.clamp(picked - targets, -1.0, 1.0) / 3
    assert torch.allclose(q.grad[executed], want)


def test_target_syncs_exactly_every_200_updates():
    torch.manual_seed(0)
    online = QNet(QNetConfig(trunk="compact", input_size=16, compact_channels=(4, 4, 4),
                             head_channels=4))
    target = make_target(online)
    assert not any(p.requires_grad for p in target.parameters())
    config = DQNConfig()
    synced = []
    for step in range(1, 1001):
        with torch.no_grad():
            online.fcn.head[-1].bias += 1.0                    # stands in for a gradient step
        if sync_target(online, target, step, config):
            synced.append(step)
            assert torch.equal(target.fcn.head[-1].bias, online.fcn.head[-1].bias)
        else:
            assert not torch.equal(target.fcn.head[-1].bias, online.fcn.head[-1].bias)
    assert synced == [200, 400, 600, 800, 1000]
    assert not sync_target(online, target, 0, config)


def test_optimizer_has_the_papers_constants():
    opt = make_optimizer(QNet(QNetConfig(trunk="compact", input_size=16)), PRESETS["paper"].dqn)
    group = opt.param_groups[0]
    assert (group["lr"], group["momentum"], group["weight_decay"]) == (1e-4, 0.95, 2e-5)


def test_the_cpu_presets_adam_and_a_bad_optimizer_name():
    config = PRESETS["cpu"].dqn
    opt = make_optimizer(QNet(QNetConfig(trunk="compact", input_size=16)), config)
    assert isinstance(opt, torch.optim.Adam)
    assert (opt.param_groups[0]["lr"], opt.param_groups[0]["weight_decay"]) == (1e-3, 2e-5)
    with pytest.raises(ValueError, match="optimizer"):
        DQNConfig(optimizer="rmsprop")


def toy_transitions(size):
    """One state: a 5 cm block 8 px to the +x side of pixel (16, 14). Pushing at that pixel
    with heading 0 (towards the block) pays 1 and ends the episode; every other recorded
    action pays 0 and leads back to the same state. Q*: 1 for the rewarded action, gamma * 1 =
    0.5 for the others when the next state's max runs over the recorded actions' pixels (eq. (1)'s
    mask M(s'); over every pixel, unvisited pixels' noise would feed the max)."""
    depth = np.zeros((size, size), np.float32)
    r, c = np.mgrid[:size, :size]
    depth[(r - 16) ** 2 + (c - 22) ** 2 <= 9] = 0.05
    color = np.zeros((size, size, 3), np.uint8)
    color[depth > 0] = (200, 60, 40)
    rewarded = (0, 16, 14)
    others = [(1, 16, 14), (0, 16, 28), (1, 16, 28), (0, 4, 4), (1, 26, 8), (0, 28, 20), (1, 8, 24)]
    return color, depth, [(rewarded, 1.0, True)] + [(a, 0.0, False) for a in others]


@pytest.mark.slow
@pytest.mark.parametrize("double", [False, True], ids=["dqn", "double-dqn"])
def test_a_tiny_run_learns_which_pixel_pays(one_thread, double):
    # 200 updates: at 100, one CPU model's float rounding left this toy short of converging
    size, steps = 32, 200
    rng = seed_everything(0)
    qnet = QNetConfig(trunk="compact", input_size=size, rotations=2)
    angles = direction_angle(np.array([0, 8]))                 # two actions: +x and -x
    # 100x the paper's lr: a fast toy; the fixed point Q* is the same for both targets
    config = DQNConfig(lr=0.01, target_update=10, batch_size=8, double=double)
    replay = PrioritizedReplay(ReplayConfig(capacity=8, size=size, beta_steps=steps))
    color, depth, transitions = toy_transitions(size)
    for action, reward, done in transitions:
        replay.add(color, depth, action, reward, done, color, depth)
    mask = torch.zeros(1, size, size, dtype=torch.bool)
    for (_, row, col), _, _ in transitions:
        mask[0, row, col] = True
    online = QNet(qnet).train()
    target = make_target(online)
    optimizer = make_optimizer(online, config)
    td = []
    for step in range(1, steps + 1):
        sample = replay.sample(config.batch_size, rng, step)
        batch = {**to_tensors(sample, "cpu"), "next_mask": mask.expand(config.batch_size, -1, -1)}
        out = update(online, target, optimizer, batch, config, angles)
        replay.update_priorities(sample["index"], out["td_error"].numpy())
        td.append(float(out["td_error"].abs().mean()))
        sync_target(online, target, step, config)
    assert np.mean(td[-10:]) < 0.5 * np.mean(td[:10])
    online.eval()
    with torch.no_grad():
        q = online(torch.as_tensor(color)[None], torch.as_tensor(depth)[None], angles)[0]
    values = [float(q[a]) for a, _, _ in transitions]
    assert values[0] > max(values[1:]) + 0.2, values
    assert abs(values[0] - 1.0) < 0.25 and abs(np.mean(values[1:]) - 0.5) < 0.25, values


def test_the_supervised_target_is_a_separating_push_reward():
    rewards = torch.tensor([0.5, -0.5, -0.1, -5.0, 0.0])     # separation, aggregation, no change,
    assert separation_target(rewards).tolist() == [1.0, 0, 0, 0, 0]   # push-out, final's 0


def test_supervised_update_is_weighted_cross_entropy_on_the_executed_pixel(one_thread):
    size = 32
    seed_everything(0)
    angles = direction_angle(np.array([0, 8]))
    color, depth, transitions = toy_transitions(size)
    online = QNet(QNetConfig(trunk="compact", input_size=size, rotations=2)).train()
    optimizer = make_optimizer(online, DQNConfig(optimizer="adam", lr=0.01))
    batch = {"color": torch.as_tensor(color)[None].expand(3, -1, -1, -1),
             "depth": torch.as_tensor(depth)[None].expand(3, -1, -1),
             "action": torch.tensor([t[0] for t in transitions[:3]]),
             "reward": torch.tensor([0.5, -0.5, -0.1]), "weight": torch.tensor([1.0, 0.5, 2.0])}
    with torch.no_grad():
        q = executed_q(online, batch, torch.as_tensor(angles, dtype=torch.float32))
    a = batch["action"]
    logit = q[torch.arange(3), 0, a[:, 1], a[:, 2]]
    p = torch.sigmoid(logit)
    bce = -torch.stack([torch.log(p[0]), torch.log(1 - p[1]), torch.log(1 - p[2])])
    out = supervised_update(online, optimizer, batch, angles)
    assert out["loss"] == pytest.approx(float((batch["weight"] * bce).mean()), rel=1e-5)
    np.testing.assert_allclose(out["td_error"].numpy(), [1 - p[0], -p[1], -p[2]], rtol=1e-5)


@pytest.mark.slow
def test_a_tiny_supervised_run_predicts_which_push_separates(one_thread):
    size = 32
    rng = seed_everything(0)
    angles = direction_angle(np.array([0, 8]))
    replay = PrioritizedReplay(ReplayConfig(capacity=8, size=size, beta_steps=100))
    color, depth, transitions = toy_transitions(size)
    for action, reward, done in transitions:          # the rewarded push separates: +0.5
        replay.add(color, depth, action, 0.5 if reward else -0.5, done, color, depth)
    online = QNet(QNetConfig(trunk="compact", input_size=size, rotations=2)).train()
    optimizer = make_optimizer(online, DQNConfig(optimizer="adam", lr=0.01))
    for step in range(1, 101):
        sample = replay.sample(8, rng, step)
        out = supervised_update(online, optimizer, to_tensors(sample, "cpu"), angles)
        replay.update_priorities(sample["index"], out["td_error"].numpy())
    online.eval()
    with torch.no_grad():
        q = online(torch.as_tensor(color)[None], torch.as_tensor(depth)[None], angles)[0]
    p = [float(torch.sigmoid(q[a])) for a, _, _ in transitions]
    assert p[0] > 0.8 and max(p[1:]) < 0.2, p
