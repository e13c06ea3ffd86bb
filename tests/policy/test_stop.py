"""The learned stop's fit (policy-fit-stop): the threshold by whole episodes, SeparationNet
trained on the greedy episodes, each mode of the fit, its resume, and its command line."""
import dataclasses
import math

import numpy as np
import pytest

from policy.stop_config import StopFitConfig
from policy.learning.stop_episodes import StopEpisode
from policy.learning.stop_fit import fit_threshold, stop_outcome


def episode(n, q, separated):
    return StopEpisode(n, np.array(q, float), np.array(separated, bool))


def test_an_episode_stops_at_its_first_state_below_the_threshold():
    e = episode(2, [0.9, 0.5, 0.2, 0.1], [False, False, True, True])
    assert stop_outcome(e, 0.3) == (True, 2)       # stops in s_2, separated, 2 <= 2n pushes
    assert stop_outcome(e, 0.6) == (False, 1)      # stops too early, in s_1
    assert stop_outcome(e, 1.0) == (False, 0)      # never pushes
    assert stop_outcome(e, 0.15) == (True, 3)      # one push late, still within 2n = 4
    assert stop_outcome(e, 0.05) == (False, 3)     # never stops: policy-eval would push on


def test_a_stop_past_the_budget_fails_and_an_empty_mask_stops():
    late = episode(1, [0.9, 0.8, 0.5, 0.2], [False, False, False, True])
    assert stop_outcome(late, 0.3) == (False, 3)   # separated after 3 pushes > 2n = 2
    empty = episode(2, [0.9, math.nan], [False, True])
    assert stop_outcome(empty, 0.1) == (True, 1)   # no push left to make: the phase ends


def test_the_fit_weighs_episodes_not_states():
    # e1 passes an unseparated state of low q (0.25) before it separates (0.15); e2 separates
    # after one push, at q 0.3 and 0.35, and falls to 0.1 a push later. Telling the states
    # apart, by balanced accuracy, cuts at 0.475 (every separated state below, two of three
    # others above: 0.83 against 0.75 at 0.2), which stops e1 in its first state.
    e1 = episode(2, [0.25, 0.6, 0.15], [False, False, True])
    e2 = episode(2, [0.7, 0.3, 0.35, 0.1], [False, True, True, True])
    assert [stop_outcome(e, 0.475) for e in (e1, e2)] == [(False, 0), (True, 1)]
    fit = fit_threshold([e1, e2])
    assert fit["threshold"] == pytest.approx(0.2)       # between 0.15 and 0.25
    assert (fit["success"], fit["pushes_mean"]) == (1.0, 2.5)
    assert fit["oracle_success"] == 1.0
    assert (fit["states"], fit["separated_states"], fit["episodes"]) == (7, 4, 2)
    assert fit["separated_recall"] == 0.5               # 0.15 and 0.1 below 0.2
    assert fit["unseparated_recall"] == 1.0


def test_the_push_cost_breaks_ties_towards_fewer_pushes():
    # stopping below 0.3 or below 0.15 both separate; the first stops a push earlier
    e = episode(2, [0.9, 0.2, 0.1], [False, True, True])
    assert stop_outcome(e, 0.15) == (True, 2)
    fit = fit_threshold([e])
    assert fit["threshold"] == pytest.approx(0.55) and fit["pushes_mean"] == 1.0


def test_when_pushing_never_separates_the_fit_never_pushes():
    fit = fit_threshold([episode(3, [0.5, 0.4, 0.3], [False] * 3)])
    assert fit["threshold"] > 0.5 and fit["success"] == 0.0 and fit["pushes_mean"] == 0.0
    assert fit["oracle_success"] == 0.0


def test_a_scene_separated_from_the_start_is_not_pushed():
    fit = fit_threshold([episode(1, [0.3, 0.2, 0.9], [True, True, False])])
    assert fit["threshold"] == pytest.approx(0.6)       # between 0.3 and 0.9
    assert (fit["success"], fit["pushes_mean"]) == (1.0, 0.0)


def test_no_episodes_are_refused():
    with pytest.raises(ValueError, match="at least one episode"):
        fit_threshold([])


def small_fit(**fields) -> StopFitConfig:
    """A fit of a few scenes with a tiny SeparationNet, on every kind unless ``fields`` say
    otherwise."""
    from policy.stop_config import SeparationNetConfig

    net = SeparationNetConfig(input_size=32, channels=(4, 8), strides=(2, 2), epochs=1,
                              head=fields.pop("head", "pool"))
    return StopFitConfig(**{**dict(scenes=3, separation_scenes=4, net=net, held_kinds=0,
                                   random_kinds=0), **fields})


def test_the_fits_defaults_are_the_shipped_stops():
    from policy.stop_config import STOP_WINDOW
    from policy.nets.checkpoint import read_checkpoint, shipped_checkpoint

    config, state = StopFitConfig(), read_checkpoint(shipped_checkpoint())
    fit, net = state["stop_fit"], state["separation_net"]
    assert config.mode == "held-kinds" and config.nets_trained == 1
    assert config.net.head == net["config"]["head"] == "contact"
    assert (config.window, fit["window"], net["window"]) == (STOP_WINDOW, 3, 3)
    assert (config.held_kinds, len(fit["held_kinds"])) == (3, 5)       # every third of 15
    assert config.random_kinds == fit["random_kinds"] == 30
    assert (config.scenes, config.separation_scenes) == (fit["scenes"], net["scenes"]) == (120, 400)
    assert config.net.epochs == len(net["history"]) and config.seed is None    # the run's: 1
    assert fit["seed"] == read_checkpoint(shipped_checkpoint())["config"]["seed"]


def test_the_fits_config_refuses_what_makes_no_sense():
    assert StopFitConfig(stop="q").mode == "q" and StopFitConfig(stop="q").nets_trained == 0
    assert StopFitConfig(refit=True).mode == "refit"
    assert StopFitConfig(held_kinds=0).mode == "all-kinds"
    assert StopFitConfig(folds=True).nets_trained == 4
    for fields, message in ((dict(stop="p"), "unknown stop"), (dict(scenes=0), "scenes"),
                            (dict(separation_scenes=1), "separation_scenes"),
                            (dict(window=0), "window"), (dict(held_kinds=-1), "non-negative"),
                            (dict(folds=True, held_kinds=1), "held_kinds >= 2"),
                            (dict(stop="q", refit=True), "a refit")):
        with pytest.raises(ValueError, match=message):
            StopFitConfig(**fields)


def tiny_checkpoint(path, objects=(1, 2)):
    import torch

    from policy.nets.checkpoint import save_checkpoint
    from policy.config import PRESETS, TrainConfig
    from policy.nets.qnet import QNet

    torch.manual_seed(0)
    p = PRESETS["cpu"]
    config = TrainConfig(preset=p, objects=objects)
    save_checkpoint(path, config, {k: QNet(p.qnet) for k in ("push", "grasp")})
    return config


@pytest.mark.slow
def test_calibrate_writes_a_checkpoint_whose_policy_stops_below_the_fit(tmp_path, capsys):
    from policy.agents.learned import DQNPolicy
    from policy.nets.checkpoint import load_nets, read_checkpoint
    from policy.cli.fit_stop import fit_stop_main

    config = tiny_checkpoint(tmp_path / "net.pt")     # n = 1 is separated from the start
    out = tmp_path / "stopped.pt"
    assert fit_stop_main(["--checkpoint", str(tmp_path / "net.pt"), "--out", str(out),
                          "--stop", "q", "--scenes", "3"]) == 0
    printed = capsys.readouterr()
    assert "greedy episodes separated within 2n pushes" in printed.out
    closing = printed.err.splitlines()[-1]                  # after the progress bar
    assert closing.startswith("3 episodes in ") and closing.endswith(f"q fit) -> {out}")
    fit = read_checkpoint(out)["stop_fit"]
    loaded, nets = load_nets(out)
    assert loaded.preset.dqn.stop_q == fit["threshold"] and math.isfinite(fit["threshold"])
    assert fit["scenes"] == fit["episodes"] == 3 and fit["states"] >= 3
    assert 0 <= fit["success"] <= fit["oracle_success"] <= 1
    assert dataclasses.replace(loaded, preset=config.preset) == config    # only stop_q changed
    assert DQNPolicy(nets=nets, config=loaded).stop_q == fit["threshold"]
    assert (tmp_path / "stopped.png").stat().st_size > 0
    # an existing --out is refused and kept
    assert fit_stop_main(["--checkpoint", str(tmp_path / "net.pt"), "--out", str(out)]) == 1
    assert "exists" in capsys.readouterr().err


def test_a_push_net_from_another_run_is_refused(tmp_path, capsys):
    from policy.nets.checkpoint import save_checkpoint
    from policy.config import PRESETS, TrainConfig
    from policy.nets.qnet import QNet
    from policy.cli.fit_stop import fit_stop_main

    p = PRESETS["cpu"]
    nets = {k: QNet(p.qnet) for k in ("push", "grasp")}
    save_checkpoint(tmp_path / "a.pt", TrainConfig(preset=p, seed=0), nets)
    save_checkpoint(tmp_path / "b.pt", TrainConfig(preset=p, seed=1), nets)
    assert fit_stop_main(["--checkpoint", str(tmp_path / "a.pt"), "--push-net",
                          str(tmp_path / "b.pt"), "--out", str(tmp_path / "out.pt")]) == 1
    err = capsys.readouterr().err
    assert "not a checkpoint of the run" in err and err.count("\n") == 1
    assert not (tmp_path / "out.pt").exists()


def test_separation_episodes_read_one_minus_p_and_keep_an_empty_mask():
    import torch

    from policy.stop_config import SeparationNetConfig
    from policy.nets.separation_net import SeparationNet, separated_probability
    from policy.learning.separation_fit import separation_episodes

    torch.manual_seed(0)
    net = SeparationNet(SeparationNetConfig(input_size=32, channels=(4,), strides=(2,))).eval()
    rng = np.random.default_rng(0)
    color = rng.integers(0, 255, size=(3, 32, 32, 3), dtype=np.uint8)
    depth = rng.uniform(0, 0.2, size=(3, 32, 32)).astype(np.float32)
    e = StopEpisode(1, np.array([0.4, 0.3, math.nan]), np.array([False, True, True]), color, depth)
    (out,) = separation_episodes(net, [e])
    p = separated_probability(net, color, depth)
    np.testing.assert_allclose(out.q[:2], 1 - p[:2])
    assert math.isnan(out.q[2]) and out.color is None and out.depth is None
    np.testing.assert_array_equal(out.separated, e.separated)
    (two,) = separation_episodes(net, [e], window=2)     # the mean of each state's and the last
    np.testing.assert_allclose(two.q[:2], [1 - p[0], 1 - (p[0] + p[1]) / 2])
    assert math.isnan(two.q[2])


def test_the_windowed_mean_averages_each_state_with_those_before_it():
    from policy.nets.separation_net import windowed_mean

    p = np.array([0.2, 0.8, 0.5, 0.1])
    np.testing.assert_allclose(windowed_mean(p, 1), p)
    np.testing.assert_allclose(windowed_mean(p, 2), [0.2, 0.5, 0.65, 0.3])
    np.testing.assert_allclose(windowed_mean(p, 3), [0.2, 0.5, 0.5, 1.4 / 3])
    np.testing.assert_allclose(windowed_mean(p, 10), np.cumsum(p) / np.arange(1, 5))


@pytest.mark.slow
def test_calibrate_with_separation_embeds_the_net_and_its_policy_stops_on_it(tmp_path):
    from policy.task.actions import GRASP, PUSH
    from policy.agents.learned import DQNPolicy
    from policy.nets.checkpoint import load_nets, load_separation, read_checkpoint
    from policy.task.env import EnvConfig, PushGraspEnv
    from policy.stop_config import STOP_WINDOW
    from policy.learning.stop_fit import calibrate

    config = tiny_checkpoint(tmp_path / "net.pt")
    small = small_fit().net
    fit = calibrate(tmp_path / "net.pt", tmp_path / "sep.pt", small_fit(), png=tmp_path / "sep.png")
    assert fit["statistic"] == "1 - p(separated)" and fit["episodes"] == 3
    state = read_checkpoint(tmp_path / "sep.pt")
    assert state["stop_fit"] == fit and state["separation_net"]["scenes"] == 4
    assert state["separation_net"]["states"] >= 4 and len(state["separation_net"]["history"]) == 1
    net, stop_p, window = load_separation(tmp_path / "sep.pt")
    assert net.config == small and stop_p == pytest.approx(1 - fit["threshold"])
    assert window == fit["window"] == STOP_WINDOW and state["separation_net"]["window"] == window
    assert load_nets(tmp_path / "sep.pt")[0] == config             # stop_q left as it was
    assert load_separation(tmp_path / "net.pt") is None
    assert (tmp_path / "sep.png").stat().st_size > 0

    # the policy declines a push once p(s) >= stop_p, before any Q; grasps are untouched
    from chid.catalogue import load_catalogue
    from chid.sim import Simulation

    sim = Simulation()
    try:
        env = PushGraspEnv(sim, load_catalogue(EnvConfig().catalogue), EnvConfig(split="train"))
        obs = env.reset(0, 2)
        loaded = DQNPolicy(checkpoint=tmp_path / "sep.pt")
        assert loaded.separation[1] == stop_p and loaded.stop_q == -math.inf
        _, nets = load_nets(tmp_path / "net.pt")
        always = DQNPolicy(nets=nets, config=config, separation=(net, 0.0))
        never = DQNPolicy(nets=nets, config=config, separation=(net, 1.01))
        assert always.select(obs, PUSH) is None and 0 <= always.last_p_separated <= 1
        assert math.isnan(always.last_q_action)                      # no Q was computed
        assert never.select(obs, PUSH) is not None
        assert never.last_p_separated == always.last_p_separated
        assert always.select(obs, GRASP) is not None
        unstopped = DQNPolicy(checkpoint=tmp_path / "sep.pt", stop=False)
        assert unstopped.separation is None and unstopped.select(obs, PUSH) is not None
    finally:
        sim.close()


@pytest.mark.slow
def test_the_policy_stops_on_the_mean_p_of_its_last_states_and_forgets_them_at_reset(tmp_path):
    import torch

    from chid.catalogue import load_catalogue
    from chid.sim import Simulation
    from policy.task.actions import PUSH
    from policy.agents.learned import DQNPolicy
    from policy.nets.checkpoint import load_nets
    from policy.task.env import EnvConfig, PushGraspEnv
    from policy.stop_config import SeparationNetConfig
    from policy.nets.separation_net import SeparationNet

    class Scripted(SeparationNet):         # p(s) from a list, one per call
        def __init__(self, ps):
            super().__init__(SeparationNetConfig(input_size=32, channels=(4,), strides=(2,)))
            self.ps = list(ps)

        def forward(self, x):
            return torch.logit(torch.tensor([self.ps.pop(0)] * len(x)))

    tiny_checkpoint(tmp_path / "net.pt")
    config, nets = load_nets(tmp_path / "net.pt")
    sim = Simulation()
    try:
        env = PushGraspEnv(sim, load_catalogue(EnvConfig().catalogue), EnvConfig(split="train"))
        obs = env.reset(0, 2)
        rng = np.random.default_rng(0)

        def decisions(ps, window, resets=()):
            policy = DQNPolicy(nets=nets, config=config, separation=(Scripted(ps), 0.5, window))
            out = []
            for i in range(len(ps)):
                if i in resets:
                    policy.reset(rng)
                out.append(policy.select(obs, PUSH) is None)
            return out

        # one state's p of 0.9 stops at once; over two states it needs the one before too
        assert decisions([0.2, 0.9], 1) == [False, True]
        assert decisions([0.2, 0.7, 0.4], 2) == [False, False, True]     # 0.45, then 0.55
        assert decisions([0.2, 0.9], 2) == [False, True]                 # (0.2 + 0.9) / 2
        assert decisions([0.1, 0.7, 0.6], 3, resets=(1,)) == [False, True, True]   # 0.7 alone
        assert DQNPolicy(nets=nets, config=config,
                         separation=(Scripted([]), 0.5)).separation.window == 1
    finally:
        sim.close()


@pytest.mark.slow
def test_a_refit_keeps_the_net_and_its_held_out_kinds_and_records_the_window(tmp_path, capsys):
    import torch

    from policy.cli.fit_stop import fit_stop_main
    from policy.nets.checkpoint import load_separation, read_checkpoint
    from policy.learning.stop_fit import calibrate

    tiny_checkpoint(tmp_path / "net.pt")
    first = calibrate(tmp_path / "net.pt", tmp_path / "sep.pt",
                      small_fit(head="contact", held_kinds=3, window=1))
    assert first["window"] == 1 and not first["refit"]
    assert fit_stop_main(["--checkpoint", str(tmp_path / "sep.pt"), "--out",
                          str(tmp_path / "re.pt"), "--scenes", "3", "--separation-refit",
                          "--separation-window", "2"]) == 0
    assert "(mean of the last 2 states)" in capsys.readouterr().out
    fit = read_checkpoint(tmp_path / "re.pt")["stop_fit"]
    assert fit["refit"] and fit["window"] == 2 and fit["held_kinds"] == first["held_kinds"]
    assert fit["refit_of"] == {"command": "", "threshold": first["threshold"], "window": 1}
    old, new = load_separation(tmp_path / "sep.pt"), load_separation(tmp_path / "re.pt")
    assert new.window == 2 and old.window == 1
    assert all(torch.equal(a, b) for a, b in zip(old.net.state_dict().values(),
                                                 new.net.state_dict().values()))
    entry = read_checkpoint(tmp_path / "re.pt")["separation_net"]
    assert entry["scenes"] == 4 and entry["history"] == read_checkpoint(tmp_path / "sep.pt")[
        "separation_net"]["history"]
    # the card gives the refit beside the net's fit
    from policy.cli.export import export_main

    state = read_checkpoint(tmp_path / "re.pt")
    assert export_main(["--checkpoint", str(tmp_path / "re.pt"), "--out", str(tmp_path / "ship.pt"),
                        "--card", str(tmp_path / "card.md")]) == 0
    card = (tmp_path / "card.md").read_text()
    assert state["stop_fit"]["command"] in card and "--separation-window 2" in card
    assert (f"fitted its threshold again (that fit's: p >= {1 - first['threshold']:.4f} over 1 "
            f"state)") in card
    assert "a mean p over the push phase's last 2 states of at least" in card
    # a checkpoint whose stop reads Q has no net to re-fit
    assert fit_stop_main(["--checkpoint", str(tmp_path / "net.pt"), "--out", str(tmp_path / "x.pt"),
                          "--scenes", "3", "--separation-refit"]) == 1
    assert "nothing to re-fit" in capsys.readouterr().err and not (tmp_path / "x.pt").exists()


@pytest.mark.slow
def test_a_fit_with_the_window_from_the_start_equals_a_fit_then_a_refit(tmp_path):
    """The shipped stop was fitted over 1 state, exported, then re-fitted over 3; the default
    fit goes over 3 from the start and gives the same net, threshold and record, the refit's
    own entries (its command, ``refit``, ``refit_of``) aside."""
    import torch

    from policy.nets.checkpoint import read_checkpoint
    from policy.learning.stop_fit import calibrate
    from policy.release.shipped import export

    tiny_checkpoint(tmp_path / "net.pt", objects=(2, 3))
    fields = dict(scenes=2, separation_scenes=3, head="contact", held_kinds=3, random_kinds=2)
    calibrate(tmp_path / "net.pt", tmp_path / "w1.pt", small_fit(**fields, window=1))
    export(tmp_path / "w1.pt", tmp_path / "shipped.pt")
    refit = calibrate(tmp_path / "shipped.pt", tmp_path / "refit.pt",
                      StopFitConfig(scenes=2, refit=True, window=3))
    direct = calibrate(tmp_path / "net.pt", tmp_path / "w3.pt", small_fit(**fields, window=3))
    own = ("command", "refit", "refit_of")
    assert refit["refit"] and not direct["refit"] and refit["window"] == direct["window"] == 3
    assert {k: v for k, v in refit.items() if k not in own} == \
        {k: v for k, v in direct.items() if k not in own}
    a, b = (read_checkpoint(tmp_path / p)["separation_net"] for p in ("refit.pt", "w3.pt"))
    assert {k: v for k, v in a.items() if k != "weights"} == \
        {k: v for k, v in b.items() if k != "weights"}
    assert all(torch.equal(a["weights"][k], b["weights"][k]) for k in a["weights"])


def test_a_damaged_separation_entry_is_refused(tmp_path):
    from policy.nets.checkpoint import CheckpointError, load_separation, read_checkpoint, save_checkpoint

    config = tiny_checkpoint(tmp_path / "net.pt")
    state = read_checkpoint(tmp_path / "net.pt")
    save_checkpoint(tmp_path / "bad.pt", config, state["nets"], separation_net={"config": {}})
    with pytest.raises(CheckpointError, match="no stop_p"):
        load_separation(tmp_path / "bad.pt")
    save_checkpoint(tmp_path / "bad2.pt", config, state["nets"],
                    separation_net={"config": {}, "weights": {}, "stop_p": 0.5})
    with pytest.raises(CheckpointError, match="damaged SeparationNet"):
        load_separation(tmp_path / "bad2.pt")


# (the options after --checkpoint and --out; the one-line message)
USAGE_ERRORS = [
    (["--scenes", "0"], "--scenes must be at least 1"),
    (["--separation-scenes", "1"], "--separation-scenes must be at least 2"),
    (["--separation-epochs", "0"], "--separation-epochs must be at least 1"),
    (["--separation-window", "0"], "--separation-window must be at least 1"),
    (["--separation-held-kinds", "-1"], "--separation-held-kinds must be at least 0"),
    (["--stop", "q", "--separation-held-kinds", "3"],
     "--separation-held-kinds is for SeparationNet's stop, not --stop q"),
    (["--stop", "q", "--separation-random-kinds", "4", "--separation-window", "2"],
     "--separation-random-kinds, --separation-window are for SeparationNet's stop"),
    (["--stop", "q", "--separation"], "--separation is for SeparationNet's stop"),
    (["--separation-folds", "--separation-held-kinds", "1"],
     "--separation-folds needs --separation-held-kinds K >= 2, got 1"),
    (["--separation-refit", "--separation-held-kinds", "3"],
     "--separation-refit keeps the checkpoint's net"),
]


@pytest.mark.parametrize("args,message", USAGE_ERRORS, ids=[m for _, m in USAGE_ERRORS])
def test_options_that_make_no_sense_are_a_usage_error(tmp_path, capsys, args, message):
    from policy.cli.fit_stop import fit_stop_main

    assert fit_stop_main(["--checkpoint", "x.pt", "--out", str(tmp_path / "o.pt"), *args]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not list(tmp_path.iterdir())


def test_the_options_build_the_fits_config():
    from policy.cli.fit_stop import config_from_args, get_args_parser

    def config(*argv):
        return config_from_args(get_args_parser().parse_args(["--checkpoint", "c.pt", "--out",
                                                              "o.pt", *argv]))

    assert config() == config("--separation") == StopFitConfig()     # the shipped stop
    assert config("--stop", "q") == StopFitConfig(stop="q")
    assert config("--separation-refit", "--separation-window", "2") == StopFitConfig(refit=True,
                                                                                   window=2)
    given = config("--scenes", "7", "--separation-scenes", "9", "--separation-epochs", "2",
                   "--separation-color-augment", "--separation-head", "pool",
                   "--separation-held-kinds", "0", "--separation-random-kinds", "0")
    assert given == dataclasses.replace(
        StopFitConfig(), scenes=7, separation_scenes=9, held_kinds=0, random_kinds=0,
        net=dataclasses.replace(StopFitConfig().net, epochs=2, color_augment=True, head="pool"))
    assert config("--separation-folds").mode == "folds"


def test_every_third_training_kind_is_held_out():
    from chid.catalogue import builtin_catalogue
    from policy.learning.separation_fit import held_out_kinds

    cat = builtin_catalogue()
    train = sorted(k.name for k in cat.in_split("train"))
    held = held_out_kinds(cat, 3)
    assert held == train[::3] and len(held) == 5
    assert held_out_kinds(cat, 1) == train
    folds = [held_out_kinds(cat, 3, f) for f in range(3)]      # every kind held out once
    assert folds[0] == held and sorted(sum(folds, [])) == train
    with pytest.raises(ValueError, match="fold 3 of 3"):
        held_out_kinds(cat, 3, 3)


@pytest.mark.slow
def test_recorded_contact_maps_are_empty_exactly_in_the_separated_states(tmp_path):
    from chid.catalogue import load_catalogue
    from chid.sim import Simulation
    from policy.agents.learned import DQNPolicy
    from policy.nets.checkpoint import load_nets
    from policy.task.env import EnvConfig, PushGraspEnv
    from policy.learning.stop_episodes import stop_samples
    from policy.learning.stop_fit import calibrate

    config = tiny_checkpoint(tmp_path / "net.pt", objects=(2, 3))
    _, nets = load_nets(tmp_path / "net.pt")
    env_config = EnvConfig(split="train", difficulty="difficult")
    sim = Simulation()
    try:
        env = PushGraspEnv(sim, load_catalogue(env_config.catalogue), env_config)
        policy = DQNPolicy(env_config, sim.workspace, nets=nets, config=config, stop=False)
        episodes = stop_samples(env, policy, 0, 4, (2, 3), keep_maps=True, keep_contact=True)
    finally:
        sim.close()
    contact = np.concatenate([e.contact for e in episodes])
    separated = np.concatenate([e.separated for e in episodes])
    assert contact.shape == np.concatenate([e.depth for e in episodes]).shape
    assert contact.dtype == bool and 0 < separated.sum() < len(separated)
    assert not contact[separated].any()              # once separated no object lacks room
    # and before, some object does, except where one was pushed out, which ends an episode
    # with that object gone from the map
    for e in episodes:
        assert e.contact[:-1][~e.separated[:-1]].any((1, 2)).all()

    # the contact head trains through calibrate; the threshold fitted on held-out kinds
    from chid.catalogue import builtin_catalogue
    from policy.learning.separation_fit import held_out_kinds
    from policy.nets.checkpoint import load_separation

    fit = calibrate(tmp_path / "net.pt", tmp_path / "sep.pt",
                    small_fit(scenes=2, separation_scenes=3, head="contact", held_kinds=3))
    net = load_separation(tmp_path / "sep.pt").net
    assert net.config.head == "contact"
    assert fit["held_kinds"] == held_out_kinds(builtin_catalogue(), 3)


@pytest.mark.slow
def test_folds_judge_each_kind_by_a_net_that_never_saw_it(tmp_path, monkeypatch):
    import policy.learning.stop_fit as stop
    from chid.catalogue import builtin_catalogue
    from policy.nets.checkpoint import load_separation, read_checkpoint
    from policy.stop_config import SEPARATION_SCENES

    tiny_checkpoint(tmp_path / "net.pt", objects=(2, 3))
    played, trained_on = [], []            # (kinds, first scene) of each call
    samples, train = stop.stop_samples, stop.train_on_episodes

    def spy_samples(env, *args, first=stop.STOP_SCENES, **kw):
        played.append(({k.name for k in env.catalogue.in_split("train")}, first))
        return samples(env, *args, first=first, **kw)

    def spy_train(env, *args):
        trained_on.append({k.name for k in env.catalogue.in_split("train")})
        return train(env, *args)

    monkeypatch.setattr(stop, "stop_samples", spy_samples)
    monkeypatch.setattr(stop, "train_on_episodes", spy_train)
    fit = stop.calibrate(tmp_path / "net.pt", tmp_path / "sep.pt",
                         small_fit(scenes=2, separation_scenes=3, held_kinds=3, folds=True))
    cat = builtin_catalogue()
    every = {k.name for k in cat.in_split("train")}
    groups = [stop.held_out_kinds(cat, 3, f) for f in range(3)]
    assert fit["folds"] == groups and fit["held_kinds"] == []
    assert fit["episodes"] == 3 * 2                   # each fold's scenes, fitted together
    # each fold's net trains without its kinds, and its episodes hold its kinds alone, on
    # scene indices of their own; the net written trains on every kind
    assert trained_on == [every - set(g) for g in groups] + [every]
    fit_calls = [c for c in played if c[1] != SEPARATION_SCENES]
    assert fit_calls == [(set(g), stop.STOP_SCENES + 2 * f) for f, g in enumerate(groups)]
    net, stop_p, _ = load_separation(tmp_path / "sep.pt")
    assert stop_p == pytest.approx(1 - fit["threshold"])
    assert read_checkpoint(tmp_path / "sep.pt")["separation_net"]["scenes"] == 3


@pytest.mark.slow
def test_randomised_kinds_join_separation_nets_training_scenes_only(tmp_path, monkeypatch):
    import policy.learning.stop_fit as stop
    from chid.catalogue import builtin_catalogue, random_catalogue

    tiny_checkpoint(tmp_path / "net.pt", objects=(2, 3))
    played, trained_on, drawn = [], [], []
    samples, train = stop.stop_samples, stop.train_on_episodes

    def spy_samples(env, *args, **kw):
        played.append({k.name for k in env.catalogue.in_split("train")})
        return samples(env, *args, **kw)

    def spy_train(env, *args):
        trained_on.append({k.name for k in env.catalogue.in_split("train")})
        net, trained = train(env, *args)
        drawn.extend(env.catalogue.kinds[o.kind].name for o in env.spec.objects)
        return net, trained

    monkeypatch.setattr(stop, "stop_samples", spy_samples)
    monkeypatch.setattr(stop, "train_on_episodes", spy_train)
    fit = stop.calibrate(tmp_path / "net.pt", tmp_path / "sep.pt",
                         small_fit(scenes=2, separation_scenes=6, held_kinds=3, random_kinds=20))
    cat = builtin_catalogue()
    randomised = set(random_catalogue(20, fit["seed"]).names)
    held = set(stop.held_out_kinds(cat, 3))
    every = {k.name for k in cat.in_split("train")}
    assert trained_on == [(every - held) | randomised]     # the net: 10 kinds and 20 random
    assert played[-1] == held                               # the threshold: held-out kinds alone
    assert set(drawn) & randomised                          # its scenes hold randomised objects
    assert fit["random_kinds"] == 20 and fit["held_kinds"] == sorted(held)


def interrupting(monkeypatch, at: int | None):
    """Count policy.learning.stop_episodes.record_episode's calls, raising KeyboardInterrupt at
    call ``at``."""
    import policy.learning.stop_episodes as episodes

    calls, record = [], episodes.record_episode

    def counted(*args, **kw):
        calls.append(1)
        if len(calls) == at:
            raise KeyboardInterrupt
        return record(*args, **kw)

    monkeypatch.setattr(episodes, "record_episode", counted)
    return calls


def test_an_interrupted_fit_resumes_playing_only_the_missing_episodes(tmp_path, monkeypatch, capsys):
    from chid.files import parts_dir
    from policy.cli.fit_stop import fit_stop_main as main
    from policy.nets.checkpoint import read_checkpoint

    tiny_checkpoint(tmp_path / "net.pt")
    args = ["--checkpoint", str(tmp_path / "net.pt"), "--stop", "q", "--scenes", "4"]
    assert main([*args, "--out", str(tmp_path / "whole.pt")]) == 0
    whole = read_checkpoint(tmp_path / "whole.pt")["stop_fit"]
    out, parts = tmp_path / "part.pt", parts_dir(tmp_path / "part.pt")
    capsys.readouterr()

    interrupting(monkeypatch, at=3)
    assert main([*args, "--out", str(out)]) == 130
    assert "kept in" in capsys.readouterr().err and not out.exists()
    kept = sorted(p.name for p in parts.iterdir())
    assert kept == ["episode-00000.fit.npz", "episode-00001.fit.npz", "plan.json"]
    before = {p.name: p.read_bytes() for p in parts.iterdir()}
    # without --resume, or with other settings: one line each, the kept episodes untouched
    for again in ([*args, "--out", str(out)],
                  [*args[:-1], "5", "--out", str(out), "--resume"]):
        assert main(again) == 1
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and ("--resume" in err or "other settings" in err)
        assert {p.name: p.read_bytes() for p in parts.iterdir()} == before

    calls = interrupting(monkeypatch, at=None)
    assert main([*args, "--out", str(out), "--resume"]) == 0
    assert len(calls) == 2                                  # episodes 2 and 3 alone
    fit = read_checkpoint(out)["stop_fit"]
    assert "--resume" not in fit["command"]
    assert {**fit, "command": ""} == {**whole, "command": ""}
    assert not parts.exists()


def test_an_interrupted_separation_fit_keeps_its_trained_net(tmp_path, monkeypatch):
    import torch

    import policy.nets.separation_net as separation_net
    from chid.files import parts_dir, resume_parts
    from policy.nets.checkpoint import read_checkpoint
    from policy.learning.stop_fit import calibrate

    tiny_checkpoint(tmp_path / "net.pt")
    options = dict(config=small_fit())
    whole = calibrate(tmp_path / "net.pt", tmp_path / "whole.pt", **options)

    out = tmp_path / "part.pt"
    interrupting(monkeypatch, at=4 + 2)      # the net's 4 episodes, then 1 of the fit's
    with pytest.raises(KeyboardInterrupt):
        calibrate(tmp_path / "net.pt", out, **options, parts=resume_parts(out, {}, False))
    # the trained net is kept and its episodes let go; the fit's first episode is kept
    kept = sorted(p.name for p in parts_dir(out).iterdir())
    assert kept == ["episode-00000.fit.npz", "net-all.pt", "plan.json"]

    def untrained(*args, **kw):
        raise AssertionError("a kept net was trained again")

    monkeypatch.setattr(separation_net, "train_separation_net", untrained)
    calls = interrupting(monkeypatch, at=None)
    fit = calibrate(tmp_path / "net.pt", out, **options, parts=resume_parts(out, {}, True))
    assert len(calls) == 2 and fit == whole
    a, b = (read_checkpoint(p)["separation_net"] for p in (tmp_path / "whole.pt", out))
    assert a["weights"].keys() == b["weights"].keys()
    assert all(torch.equal(a["weights"][k], b["weights"][k]) for k in a["weights"])
    assert {k: v for k, v in a.items() if k != "weights"} == {k: v for k, v in b.items()
                                                                if k != "weights"}

    # a kept file that is not the fit's is refused with the file named: another n, or damaged
    first = parts_dir(out) / "episode-00000.fit.npz"
    with np.load(first) as f:
        arrays = {k: f[k] for k in f.files}
    good = first.read_bytes()
    np.savez(first, **{**arrays, "n": arrays["n"] + 1})
    with pytest.raises(ValueError, match="episode-00000.fit.npz: not an episode .*it holds n ="):
        calibrate(tmp_path / "net.pt", out, **options, parts=parts_dir(out))
    first.write_bytes(good)
    (parts_dir(out) / "episode-00001.fit.npz").write_bytes(b"not an episode")
    with pytest.raises(ValueError, match="episode-00001.fit.npz: not an episode"):
        calibrate(tmp_path / "net.pt", out, **options, parts=parts_dir(out))
    # and so is a damaged kept net, read before any episode
    (parts_dir(out) / "net-all.pt").write_bytes(b"not a net")
    with pytest.raises(ValueError, match=r"net-all\.pt: (refused|not a readable)"):
        calibrate(tmp_path / "net.pt", out, **options, parts=parts_dir(out))


def test_a_missing_checkpoint_or_out_folder_is_one_line_and_leaves_nothing(tmp_path, capsys):
    from policy.cli.fit_stop import fit_stop_main as main

    tiny_checkpoint(tmp_path / "net.pt")
    for argv, message in (
            (["--checkpoint", str(tmp_path / "none.pt"), "--out", str(tmp_path / "o.pt")],
             "--checkpoint " + str(tmp_path / "none.pt") + ": no such checkpoint"),
            (["--checkpoint", str(tmp_path / "net.pt"), "--push-net", str(tmp_path / "none.pt"),
              "--out", str(tmp_path / "o.pt")], "--push-net " + str(tmp_path / "none.pt")),
            (["--checkpoint", str(tmp_path / "net.pt"), "--out", str(tmp_path / "no" / "o.pt")],
             f"the folder of --out ({tmp_path / 'no'}) does not exist")):
        assert main(argv) == 1
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1
        assert sorted(p.name for p in tmp_path.iterdir()) == ["net.pt"]
