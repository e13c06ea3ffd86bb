import dataclasses
import math

import numpy as np
import pytest

from policy.stop import StopEpisode, fit_threshold, stop_outcome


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


@pytest.mark.slow
def test_calibrate_writes_a_checkpoint_whose_policy_stops_below_the_fit(tmp_path, capsys):
    import torch

    from policy.baselines import DQNPolicy
    from policy.checkpoint import load_nets, read_checkpoint, save_checkpoint
    from policy.dqn_config import PRESETS, TrainConfig
    from policy.qnet import QNet
    from policy.stop import main

    torch.manual_seed(0)
    p = PRESETS["cpu"]
    config = TrainConfig(preset=p, objects=(1, 2))     # n = 1 is separated from the start
    save_checkpoint(tmp_path / "net.pt", config, {k: QNet(p.qnet) for k in ("push", "grasp")})
    out = tmp_path / "stopped.pt"
    assert main(["--checkpoint", str(tmp_path / "net.pt"), "--out", str(out), "--scenes", "3"]) == 0
    assert "greedy episodes separated within 2n pushes" in capsys.readouterr().out
    fit = read_checkpoint(out)["stop_fit"]
    loaded, nets = load_nets(out)
    assert loaded.preset.dqn.stop_q == fit["threshold"] and math.isfinite(fit["threshold"])
    assert fit["scenes"] == fit["episodes"] == 3 and fit["states"] >= 3
    assert 0 <= fit["success"] <= fit["oracle_success"] <= 1
    assert dataclasses.replace(loaded, preset=config.preset) == config    # only stop_q changed
    assert DQNPolicy(nets=nets, config=loaded).stop_q == fit["threshold"]
    assert (tmp_path / "stopped.png").stat().st_size > 0
    # an existing --out is refused and kept
    assert main(["--checkpoint", str(tmp_path / "net.pt"), "--out", str(out)]) == 1
    assert "exists" in capsys.readouterr().err


def test_a_push_net_from_another_run_is_refused(tmp_path, capsys):
    from policy.checkpoint import save_checkpoint
    from policy.dqn_config import PRESETS, TrainConfig
    from policy.qnet import QNet
    from policy.stop import main

    p = PRESETS["cpu"]
    nets = {k: QNet(p.qnet) for k in ("push", "grasp")}
    save_checkpoint(tmp_path / "a.pt", TrainConfig(preset=p, seed=0), nets)
    save_checkpoint(tmp_path / "b.pt", TrainConfig(preset=p, seed=1), nets)
    assert main(["--checkpoint", str(tmp_path / "a.pt"), "--push-net", str(tmp_path / "b.pt"),
                 "--out", str(tmp_path / "out.pt")]) == 1
    err = capsys.readouterr().err
    assert "not a checkpoint of the run" in err and err.count("\n") == 1
    assert not (tmp_path / "out.pt").exists()
