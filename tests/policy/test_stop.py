import dataclasses
import math

import numpy as np
import pytest

from policy.stop import fit_threshold


def test_a_clean_gap_is_cut_in_its_middle():
    q = np.array([-0.9, -0.7, -0.6, 0.2, 0.4, 0.5])
    separated = np.array([True, True, True, False, False, False])
    fit = fit_threshold(q, separated)
    assert fit["threshold"] == pytest.approx(-0.2)
    assert fit["balanced_accuracy"] == 1.0
    assert (fit["states"], fit["separated_states"]) == (6, 3)


def test_balanced_accuracy_weighs_the_classes_equally():
    # 2 separated states at -1 and 0.3; 8 others at 0.0 .. 0.7. Cutting at -0.5 gets one of the
    # two separated states and every other one: (1/2 + 1) / 2 = 0.75. Cutting at 0.35 gets both
    # separated and 3 of the 8 others wrong: (1 + 5/8) / 2 = 0.8125, the best.
    q = np.array([-1.0, 0.3, 0.0, 0.1, 0.2, 0.4, 0.5, 0.6, 0.65, 0.7])
    separated = np.array([True, True] + [False] * 8)
    fit = fit_threshold(q, separated)
    assert fit["threshold"] == pytest.approx(0.35)
    assert fit["balanced_accuracy"] == pytest.approx(0.8125)
    assert (fit["separated_recall"], fit["unseparated_recall"]) == (1.0, 5 / 8)


def test_no_useful_cut_means_never_stop():
    # separated states have the larger q: every cut is worse than never stopping (0.5)
    q = np.array([-1.0, -0.5, 0.5, 1.0])
    fit = fit_threshold(q, np.array([False, False, True, True]))
    assert fit["threshold"] < -1.0 and fit["balanced_accuracy"] == 0.5


def test_ties_are_never_split():
    q = np.array([0.0, 0.0, 0.0, 1.0])
    fit = fit_threshold(q, np.array([True, False, True, False]))
    assert fit["threshold"] in (pytest.approx(0.5), pytest.approx(-1e-6, abs=1e-5))
    assert fit["threshold"] != 0.0


def test_one_class_only_is_refused():
    with pytest.raises(ValueError, match="both kinds"):
        fit_threshold(np.zeros(3), np.ones(3, bool))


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
    assert "balanced accuracy" in capsys.readouterr().out
    fit = read_checkpoint(out)["stop_fit"]
    loaded, nets = load_nets(out)
    assert loaded.preset.dqn.stop_q == fit["threshold"] and math.isfinite(fit["threshold"])
    assert fit["scenes"] == 3 and fit["states"] >= 2 and 0.5 <= fit["balanced_accuracy"] <= 1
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
