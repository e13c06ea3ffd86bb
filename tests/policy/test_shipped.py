"""The DQN weights that ship with the package: safe to load, reproduce their recorded Q values,
act inside the masks, and serve as policy-eval's default; export and the model card."""
import csv

import numpy as np
import pytest
import torch

from policy.cli.export import export_main as main
from policy.config import PRESETS, TrainConfig
from policy.nets.checkpoint import (KINDS, CheckpointError, load_nets, load_separation,
                                    read_checkpoint, save_checkpoint, shipped_checkpoint)
from policy.nets.qnet import QNet
from policy.release.card import is_chain, train_preset_name
from policy.release.shipped import EVAL_COLUMNS, check_observation, check_values, export, read_eval


def test_the_shipped_file_is_small_plain_and_complete():
    path = shipped_checkpoint()
    assert path.stat().st_size < 5e6
    state = torch.load(path, map_location="cpu", weights_only=True)     # no code runs
    assert state["format"] == "policy-dqn-checkpoint"
    assert not {"targets", "optimizers", "replay", "rng", "torch_rng"} & set(state)
    config, _ = load_nets(path)
    assert config.preset_name == "cpu-112" and config.reward == "prnet"    # data_cards/dqn-cpu.md
    fit = state["stop_fit"]         # the shipped stop reads SeparationNet (policy-fit-stop's default)
    assert fit["statistic"] == "1 - p(separated)" and 0 < fit["success"] <= fit["oracle_success"]
    net, stop_p, _ = load_separation(path)
    assert stop_p == pytest.approx(1 - fit["threshold"]) and 0 < stop_p < 1
    assert sum(p.numel() for p in net.parameters()) < 1e5
    assert [r["n"] for r in state["evaluation"]] == [3, 4, 5, 6, 7, 8]
    assert all(r["scenes"] == 25 for r in state["evaluation"])


def test_the_shipped_policy_learned_from_the_shipped_prnet():
    from chid.card import file_sha256
    from prnet.shipped import shipped_checkpoint as shipped_prnet

    training = read_checkpoint(shipped_checkpoint())["training"]
    assert training["prnet_weights"]["sha256"] == file_sha256(shipped_prnet())


def test_the_shipped_nets_reproduce_their_recorded_q_values():
    recorded = read_checkpoint(shipped_checkpoint())["check"]
    now = check_values(load_nets(shipped_checkpoint())[1], load_separation(shipped_checkpoint())[0])
    for kind in KINDS:
        assert len(now[kind]) == 16
        np.testing.assert_allclose(now[kind], recorded[kind], atol=1e-4)
    assert now["separated_p"] == pytest.approx(recorded["separated_p"], abs=1e-4)


@pytest.mark.slow
def test_the_dqn_policy_reads_its_checkpoint_once(monkeypatch):
    import policy.nets.checkpoint as checkpoint
    from policy.agents.learned import DQNPolicy

    reads = []
    plain = checkpoint.read_plain_checkpoint
    monkeypatch.setattr(checkpoint, "read_plain_checkpoint",
                        lambda *a, **k: reads.append(a[0]) or plain(*a, **k))
    policy = DQNPolicy(checkpoint=shipped_checkpoint())
    assert reads == [shipped_checkpoint()] and policy.separation is not None and policy.nets


def test_the_shipped_policy_acts_inside_its_masks():
    from chid.catalogue import load_catalogue
    from chid.sim import Simulation
    from policy.agents.learned import DQNPolicy
    from policy.agents.registry import make_policy
    from policy.task.env import EnvConfig, PushGraspEnv
    from policy.task.rewards import make_push_reward

    sim = Simulation()
    try:
        env = PushGraspEnv(sim, load_catalogue(), EnvConfig(), make_push_reward("ground_truth"))
        policy = make_policy("dqn", env=env.config, workspace=sim.workspace, stop=False)
        assert isinstance(policy, DQNPolicy)          # stop=False: act, whatever Q says
        policy.reset(np.random.default_rng(0))
        obs = env.reset(0, 4, 0)
        for kind in ("push", "grasp"):
            action = policy.select(obs, kind)
            assert action.kind == kind and policy.action_mask(obs, kind)[action.pixel]
            assert 0 <= action.direction < 16
    finally:
        sim.close()


def tiny_checkpoint(path, **config):
    """A cpu-preset checkpoint with untrained nets; ``config``: TrainConfig fields to set."""
    torch.manual_seed(0)
    p = PRESETS["cpu"]
    save_checkpoint(path, TrainConfig(preset=p, **config), {k: QNet(p.qnet) for k in KINDS},
                    replay={"x": torch.zeros(3)}, rng={"state": 1})
    return path


def eval_folder(folder, rows=2, stop="learned"):
    folder.mkdir()
    with open(folder / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, ["policy", *EVAL_COLUMNS])
        w.writeheader()
        for n in range(3, 3 + rows):
            w.writerow({"policy": "dqn", "n": n, "scenes": 25, "separation_success_pct": 96.0,
                        "pushes_mean": 2.5, "pushes_std": 1.0, "grasp_success_pct": 97.5,
                        "grasp_success_pooled_pct": 98.0, "push_outs": 1})
    (folder / "config.json").write_text('{"command": "policy-eval --policy dqn --out eval", '
                                        '"config": {"policy": "dqn", "stop": "%s"}}' % stop)
    return folder


def test_export_keeps_the_nets_and_drops_the_training_state(tmp_path, capsys):
    ckpt = tiny_checkpoint(tmp_path / "last.pt")
    evaluation = eval_folder(tmp_path / "eval")
    out, card = tmp_path / "shipped.pt", tmp_path / "cards" / "dqn.md"
    card.parent.mkdir()
    assert main(["--checkpoint", str(ckpt), "--eval", str(evaluation), "--out", str(out),
                 "--card", str(card)]) == 0
    err = capsys.readouterr().err                       # chid.cli.closing_line
    assert err.startswith("1 checkpoint in ") and err.rstrip().endswith(f"card -> {card}) -> {out}")
    state = read_checkpoint(out)
    assert not {"replay", "rng"} & set(state)
    assert (state["evaluation"], state["evaluation_command"]) == read_eval(evaluation)[:2]
    assert state["evaluation_command"] == "policy-eval --policy dqn --out eval"
    for kind in KINDS:       # the same nets: the same Q on the check observation
        assert state["check"][kind] == check_values(load_nets(ckpt)[1])[kind]
    text = card.read_text()
    assert text.startswith("---\n") and "separation success" in text and "| 96 |" in text
    assert f"policy-export --checkpoint {ckpt}" in text and "Made by, in order:" in text
    assert "`policy-train --preset cpu` on chid's training kinds" in text   # TRAIN_PRESETS
    assert "TD target max of the target net" in text   # the cpu preset's target
    assert "-0.1 for a push that changes nothing, -5 for a push-out (the paper's)" in text


def test_the_card_says_where_the_push_reward_values_are_not_the_papers(tmp_path):
    ckpt = tiny_checkpoint(tmp_path / "last.pt", no_change_reward=-0.5, push_out_reward=-0.5)
    card = tmp_path / "dqn.md"
    assert main(["--checkpoint", str(ckpt), "--eval", str(eval_folder(tmp_path / "eval")),
                 "--out", str(tmp_path / "shipped.pt"), "--card", str(card)]) == 0
    text = card.read_text()
    assert "-0.5 for a push that changes nothing, -0.5 for a push-out (the paper's: -0.1, -5)" in text
    assert "`policy-train` with the cpu preset's nets, replay and update on chid's" in text


@pytest.mark.parametrize("contact,folds", [(False, False), (True, False), (True, True)],
                         ids=["pool", "contact+held-kinds", "contact+folds"])
def test_export_keeps_a_separation_stop_and_the_card_describes_it(tmp_path, capsys, contact,
                                                                 folds):
    from policy.stop_config import SeparationNetConfig
    from policy.nets.separation_net import SeparationNet, separation_net_state

    p = PRESETS["cpu"]
    torch.manual_seed(0)
    net = SeparationNet(SeparationNetConfig(input_size=32, channels=(4,), strides=(2,),
                                            head="contact" if contact else "pool"))
    history = [{"epoch": 1, "train_loss": 0.6, "train_accuracy": 0.7, "val_loss": 0.5,
                "val_accuracy": 0.875}]
    fit = {"threshold": 0.4, "success": 0.5, "pushes_mean": 5.0, "oracle_success": 0.6,
           "separated_recall": 0.9, "unseparated_recall": 0.95, "states": 100,
           "separated_states": 30, "episodes": 10, "command": "policy-fit-stop",
           "statistic": "1 - p(separated)",
           "held_kinds": ["apple", "mug"] if contact and not folds else [],
           "folds": [["apple", "mug"], ["bowl"]] if folds else None}
    ckpt = tmp_path / "sep.pt"
    save_checkpoint(ckpt, TrainConfig(preset=p), {k: QNet(p.qnet) for k in KINDS}, stop_fit=fit,
                    separation_net=separation_net_state(net, stop_p=0.6, history=history,
                                                        scenes=12, states=120,
                                                        separated_states=40,
                                                        window=3 if contact and not folds else 1))
    out, card = tmp_path / "shipped.pt", tmp_path / "dqn.md"
    # evaluated with the gap stop, a checkpoint with a SeparationNet keeps it as its own stop
    stop = "gaps" if folds else "learned"
    assert main(["--checkpoint", str(ckpt), "--eval", str(eval_folder(tmp_path / "eval", stop=stop)),
                 "--out", str(out), "--card", str(card)]) == 0
    assert "SeparationNet stop_p 0.6000" in capsys.readouterr().err
    assert "gap_stop" not in read_checkpoint(out)
    assert ("per n, the gap stop" if folds else "per n, the file's own stop") in card.read_text()
    shipped_net, stop_p, window = load_separation(out)
    assert stop_p == 0.6 and window == (3 if contact and not folds else 1)
    check = read_checkpoint(out)["check"]
    assert check["separated_p"] == check_values(load_nets(ckpt)[1], net)["separated_p"]
    assert 0 < check["separated_p"] < 1
    assert check["separated_p"] == check_values(load_nets(out)[1], shipped_net)["separated_p"]
    text = card.read_text()
    assert "stops pushing once SeparationNet judges the scene separated" in text
    assert ("a mean p over the push phase's last 3 states of at least 0.6000" if window == 3
            else "p >= 0.6000") in text and "validation accuracy 87.5%" in text
    assert "120 states (40 separated)" in text
    if folds:
        assert "12 held-out training scenes," in text
        assert ("10 greedy push episodes in 2 folds over the training kinds, each fold's scenes "
                "of its kinds alone (apple, mug; bowl) judged by a net trained like this one but "
                "without them") in text
    elif contact:
        assert "a logit per output cell" in text and "global max" not in text
        assert "12 held-out training scenes without the kinds apple, mug" in text
        assert "10 greedy push episodes on scenes of those 2 kinds alone" in text
    else:
        assert "global max and mean, one logit" in text and "12 held-out training scenes," in text
        assert "10 other greedy push episodes" in text


def test_an_evaluation_with_the_gap_stop_exports_a_file_that_stops_by_the_gaps(tmp_path, capsys):
    from policy.agents.learned import DQNPolicy
    from policy.evaluation.protocol import EvalConfig
    from policy.evaluation.runner import policy_arguments
    from policy.nets.checkpoint import load_gap_stop
    from policy.task.gaps import GapConfig

    ckpt = tiny_checkpoint(tmp_path / "last.pt")
    assert load_gap_stop(ckpt) is None and DQNPolicy(checkpoint=ckpt).gaps is None
    out, card = tmp_path / "shipped.pt", tmp_path / "dqn.md"
    assert main(["--checkpoint", str(ckpt), "--eval", str(eval_folder(tmp_path / "eval",
                                                                     stop="gaps")),
                 "--out", str(out), "--card", str(card)]) == 0
    assert "gap stop 1.95 cm" in capsys.readouterr().err
    assert load_gap_stop(out) == GapConfig() and load_separation(out) is None
    # the file's own stop ("learned") is the gap stop; --stop q and the oracle stop turn it off
    for stop, gaps in (("learned", GapConfig()), ("gaps", GapConfig()), ("q", None),
                       ("oracle", None)):
        arguments = policy_arguments(EvalConfig(policy="dqn", checkpoint=str(out), stop=stop))
        assert DQNPolicy(**arguments).gaps == gaps, stop
    text = card.read_text()
    assert "stops pushing once the gaps it reads in the state maps" in text
    assert "reaches 1.95 cm" in text and "SeparationNet" not in text.split("## Stop")[1]
    assert read_checkpoint(out)["evaluation_stop"] == "gaps" and "per n, the gap stop" in text
    # exported again (without an evaluation), the file keeps its gap stop
    again = tmp_path / "again.pt"
    assert main(["--checkpoint", str(out), "--out", str(again)]) == 0
    assert load_gap_stop(again) == GapConfig()


def test_the_check_observation_is_fixed_and_shows_four_objects():
    color, depth = check_observation()
    again = check_observation()
    assert np.array_equal(color, again[0]) and np.array_equal(depth, again[1])
    assert depth.shape == (224, 224) and color.shape == (224, 224, 3) and color.dtype == np.uint8
    np.testing.assert_allclose(np.unique(depth), [0.0, 0.04, 0.06, 0.09, 0.12], atol=1e-6)


def test_bad_inputs_give_one_line(tmp_path, capsys):
    ckpt = tiny_checkpoint(tmp_path / "last.pt")
    for name, program in (("not-eval", "policy-eval"), ("not-run", "policy-train")):
        (tmp_path / name).mkdir()      # a run that did not finish: config.json, no table
        (tmp_path / name / "config.json").write_text(f'{{"command": "{program} --out x", '
                                                     f'"config": {{"policy": "dqn", "stop": "oracle"}}}}')
    bad = eval_folder(tmp_path / "bad", rows=0)
    (tmp_path / "no-dir").mkdir()
    assert main(["--checkpoint", str(ckpt), "--out", str(tmp_path / "none" / "out.pt")]) == 1
    assert f"the folder of --out ({tmp_path / 'none'}) does not exist" in capsys.readouterr().err
    for argv, message in (
            (["--checkpoint", str(tmp_path / "missing.pt")], "no such checkpoint"),
            (["--checkpoint", str(ckpt), "--eval", str(tmp_path / "not-eval")], "no results.csv"),
            (["--checkpoint", str(ckpt), "--eval", str(bad)], "no rows"),
            (["--checkpoint", str(ckpt), "--run", str(tmp_path / "not-run")], "no metrics.csv"),
            (["--checkpoint", str(ckpt), "--card", str(tmp_path / "no" / "card.md")],
             "the folder of --card")):
        assert main(argv + ["--out", str(tmp_path / "out.pt")]) == 1
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1
        assert not (tmp_path / "out.pt").exists()
    with pytest.raises(CheckpointError):
        export(tmp_path / "missing.pt", tmp_path / "out.pt")


def test_the_card_calls_commands_a_chain_when_each_reads_the_ones_before(tmp_path):
    chain = ["policy-train --out runs/a", "policy-fit-stop --checkpoint runs/a/last.pt --out "
             "runs/a/stop.pt", "policy-eval --policy dqn --checkpoint runs/a/stop.pt --out "
             "runs/a/eval", "policy-export --checkpoint runs/a/stop.pt --run runs/a --eval "
             "runs/a/eval --card data_cards/dqn-cpu.md"]
    assert is_chain(chain)
    # the shipped file's commands: its refit read the package's weights, not a step's output
    recorded = read_checkpoint(shipped_checkpoint())
    old = [recorded["training"]["command"], recorded["stop_fit"]["refit_of"]["command"],
           recorded["stop_fit"]["command"], recorded["evaluation_command"]]
    assert not is_chain(old) and is_chain(old[:2]) and not is_chain(chain[:1])
    assert not is_chain([chain[0], "policy-eval --policy dqn --checkpoint runs/b/stop.pt --out e"])
    assert train_preset_name(recorded["config"]) == "dqn-cpu"
    assert train_preset_name(read_checkpoint(tiny_checkpoint(tmp_path / "t.pt", seed=3))[
        "config"]) is None
    assert train_preset_name(read_checkpoint(tiny_checkpoint(tmp_path / "c.pt"))["config"]) == "cpu"
