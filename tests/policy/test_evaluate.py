"""policy-eval on a tiny budget: the files, the table, determinism across workers, bad arguments."""
import csv
import json
import shlex

import pytest

from chid.config import from_dict
from policy.baselines import LEARNED_POLICIES, POLICIES, make_policy
from policy.evaluate import EvalConfig, cli, evaluate, summarize


@pytest.mark.slow
def test_policy_eval_smoke(tmp_path, capsys):
    out = tmp_path / "eval"
    argv = ["--policy", "heuristic", "--objects", "3", "3", "--scenes-per-n", "2",
            "--max-pushes", "2", "--grasps-per-object", "1", "--no-progress", "--out", str(out)]
    assert cli(argv) == 0
    assert sorted(p.name for p in out.iterdir()) == ["config.json", "episodes.csv", "pushes.png",
                                                     "results.csv", "table.md"]
    written = json.loads((out / "config.json").read_text())
    assert written["command"] == shlex.join(["policy-eval", *argv])
    assert from_dict(EvalConfig, written["config"]) == EvalConfig(
        policy="heuristic", objects=(3, 3), scenes_per_n=2, max_pushes=2, grasps_per_object=1)
    rows = list(csv.DictReader(open(out / "episodes.csv")))
    assert len(rows) == 2 and {r["n"] for r in rows} == {"3"}
    assert all(int(r["pushes"]) <= 2 and int(r["grasp_attempts"]) <= 3 for r in rows)
    summary = list(csv.DictReader(open(out / "results.csv")))
    assert summary[0]["scenes"] == "2"
    assert "success of separation" in (out / "table.md").read_text()
    assert "| n = 3 |" in capsys.readouterr().out


@pytest.mark.slow
def test_results_do_not_depend_on_workers():
    config = EvalConfig(policy="random", objects=(3, 3), scenes_per_n=2, max_pushes=2,
                        grasps_per_object=1)
    one = evaluate(config, workers=1, progress=False)
    two = evaluate(config, workers=2, progress=False)
    drop = ("wall_s",)
    assert [{k: v for k, v in r.items() if k not in drop} for r in one] == \
        [{k: v for k, v in r.items() if k not in drop} for r in two]
    s = summarize(one)[0]
    assert s["n"] == 3 and s["scenes"] == 2 and 0 <= s["separation_success_pct"] <= 100


def test_an_unknown_policy_is_a_usage_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        cli(["--policy", "nonsense", "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "invalid choice" in err and err.count("\n") == 1
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("argv, status, message", [
    (["--policy", "random", "--workers", "0"], 2, "--workers"),
    (["--policy", "random", "--seed", "-1"], 2, "--seed"),
    (["--policy", "random", "--objects", "5", "3"], 2, "objects"),
    (["--policy", "random", "--scenes-per-n", "0"], 2, "scenes_per_n"),
    (["--policy", "random", "--reward", "prnet"], 2, "--prnet"),
    (["--policy", "random", "--reward", "prnet", "--prnet", "missing.pt"], 1, "no such file"),
    (["--policy", "dqn"], 2, "needs --checkpoint"),
    (["--policy", "random", "--checkpoint", "x.pt"], 2, "takes none"),
    (["--policy", "dqn", "--checkpoint", "missing.pt"], 1, "no such file"),
])
def test_bad_arguments_give_one_line_and_their_status(tmp_path, capsys, argv, status, message):
    assert cli(argv + ["--out", str(tmp_path / "x")]) == status
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and err.startswith("policy-eval: error:")
    assert not (tmp_path / "x").exists()


def test_a_foreign_or_damaged_dqn_checkpoint_is_one_line(tmp_path, capsys):
    import torch

    from chid.config import to_dict
    from policy.dqn_config import TrainConfig
    torch.save({"format": "prnet-checkpoint", "version": 1}, tmp_path / "prnet.pt")
    torch.save({"format": "policy-dqn-checkpoint", "version": 1, "config": to_dict(TrainConfig()),
                "nets": {"push": {}, "grasp": {}}}, tmp_path / "empty.pt")
    for name, message in (("prnet.pt", "not a policy DQN checkpoint"), ("empty.pt", "damaged")):
        assert cli(["--policy", "dqn", "--checkpoint", str(tmp_path / name),
                    "--out", str(tmp_path / "x")]) == 1
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1
    assert not (tmp_path / "x").exists()


def test_an_existing_output_is_refused(tmp_path, capsys):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("mine")
    assert cli(["--policy", "random", "--out", str(tmp_path / "full")]) == 1
    assert "choose a new one" in capsys.readouterr().err
    assert (tmp_path / "full" / "keep.txt").read_text() == "mine"


def test_policy_registry():
    assert set(POLICIES) == {"grasp-only", "random", "heuristic"}       # the scripted ones
    assert set(LEARNED_POLICIES) == {"dqn"}
    with pytest.raises(ValueError, match="choose from"):
        make_policy("nonsense")
    with pytest.raises(ValueError, match="needs a policy-train checkpoint"):
        make_policy("dqn")


@pytest.mark.slow
def test_policy_eval_runs_a_dqn_checkpoint_with_its_learned_stop(tmp_path, capsys):
    import dataclasses

    from policy.checkpoint import save_checkpoint
    from policy.dqn_config import PRESETS, TrainConfig
    from policy.qnet import QNet

    # untrained nets, a stop threshold below every Q: the learned stop never fires, so the
    # push phase runs to --max-pushes even where the oracle would have stopped
    p = PRESETS["cpu"]
    config = TrainConfig(preset=dataclasses.replace(p, dqn=dataclasses.replace(p.dqn, stop_q=-1e9)))
    save_checkpoint(tmp_path / "dqn.pt", config, {k: QNet(p.qnet) for k in ("push", "grasp")})
    out = tmp_path / "eval"
    assert cli(["--policy", "dqn", "--checkpoint", str(tmp_path / "dqn.pt"), "--objects", "3", "3",
                "--scenes-per-n", "1", "--max-pushes", "2", "--grasps-per-object", "1",
                "--no-progress", "--out", str(out)]) == 0
    assert "learned stop" in (out / "table.md").read_text()
    assert "learned stop" in capsys.readouterr().out
    row = next(csv.DictReader(open(out / "episodes.csv")))
    assert row["policy"] == "dqn" and int(row["pushes"]) == 2
