"""policy-eval (policy.cli.evaluate) on a tiny budget: the files, the table, bad arguments, the
resume after Ctrl-C and kill -9, a DQN checkpoint's stops. The protocol's statistics:
test_protocol.py; the runner: test_runner.py; the files: test_report.py."""
import csv
import json
import shlex
import subprocess
import sys

import pytest

from chid.config import from_dict
from policy.cli.evaluate import eval_main as cli
from policy.evaluation.protocol import EvalConfig
from policy.evaluation.runner import policy_arguments
from tests.kill import kill_9_when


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
    (["--policy", "random", "--reward", "prnet", "--prnet", "missing.pt"], 1, "no such file"),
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
    from policy.config import TrainConfig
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


RESUME_ARGV = ["--policy", "random", "--objects", "3", "4", "--scenes-per-n", "2", "--max-pushes",
               "2", "--grasps-per-object", "1", "--no-progress"]


def interrupt_at(monkeypatch, call):
    """The runner's play_episode (:mod:`policy.evaluation.runner`) raising KeyboardInterrupt
    (Ctrl-C) at its ``call``-th call; returns the list of the (n, scene) it was called with."""
    import policy.evaluation.runner as runner

    played, play = [], runner.play_episode

    def wrapped(env, policy, config, n, scene, start=None):
        played.append((n, scene))
        if len(played) == call:
            raise KeyboardInterrupt
        return play(env, policy, config, n, scene, start)
    monkeypatch.setattr(runner, "play_episode", wrapped)
    return played


def without_wall(path):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in csv.DictReader(open(path))]


@pytest.mark.slow
def test_an_interrupted_run_resumes_to_the_uninterrupted_results(tmp_path, capsys, monkeypatch):
    whole, resumed = tmp_path / "whole", tmp_path / "resumed"
    assert cli(RESUME_ARGV + ["--out", str(whole), "--save-scenes", str(tmp_path / "whole.json")]) == 0
    argv = RESUME_ARGV + ["--out", str(resumed), "--save-scenes", str(tmp_path / "resumed.json")]
    interrupt_at(monkeypatch, 3)
    assert cli(argv) == 130
    assert "rerun with --resume" in capsys.readouterr().err
    parts = tmp_path / "resumed.parts"
    assert not resumed.exists() and not (tmp_path / "resumed.json").exists()
    assert sorted(p.name for p in parts.iterdir()) == ["episode-00000.json", "episode-00001.json",
                                                       "plan.json"]
    (parts / "episode-00002.json.999.tmp").write_text("{")     # what kill -9 can leave
    played = interrupt_at(monkeypatch, 0)
    assert cli(argv + ["--resume"]) == 0
    assert "2 finished episodes kept" in capsys.readouterr().err
    assert played == [(4, 0), (4, 1)]                           # only the missing ones
    assert not parts.exists()
    assert without_wall(resumed / "episodes.csv") == without_wall(whole / "episodes.csv")
    assert (resumed / "results.csv").read_text() == (whole / "results.csv").read_text()
    assert (tmp_path / "resumed.json").read_text() == (tmp_path / "whole.json").read_text()


@pytest.mark.slow
def test_a_run_killed_with_sigkill_resumes_to_the_uninterrupted_results(tmp_path):
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    assert cli(RESUME_ARGV + ["--out", str(whole)]) == 0
    cmd = [sys.executable, "-m", "policy.cli.evaluate", *RESUME_ARGV, "--out", str(killed)]
    target = tmp_path / "killed.parts" / "episode-00001.json"
    kill_9_when(cmd, target, 120)
    assert not killed.exists(), "the run finished before it could be killed"
    assert target.exists()
    done = subprocess.run(cmd + ["--resume"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "finished episodes kept" in done.stderr
    assert without_wall(killed / "episodes.csv") == without_wall(whole / "episodes.csv")
    assert (killed / "results.csv").read_text() == (whole / "results.csv").read_text()
    assert not (tmp_path / "killed.parts").exists()


@pytest.mark.slow
def test_an_unfinished_run_resumes_only_with_its_own_settings_and_episodes(tmp_path, capsys,
                                                                         monkeypatch):
    out = tmp_path / "eval"
    parts = tmp_path / "eval.parts"
    interrupt_at(monkeypatch, 1)
    assert cli(RESUME_ARGV + ["--out", str(out)]) == 130    # no episode finished: nothing kept
    assert "nothing finished, nothing kept" in capsys.readouterr().err and not parts.exists()
    interrupt_at(monkeypatch, 2)
    assert cli(RESUME_ARGV + ["--out", str(out)]) == 130
    capsys.readouterr()
    kept = {p.name: p.read_bytes() for p in parts.iterdir()}
    other = list(RESUME_ARGV)
    other[other.index("--max-pushes") + 1] = "3"
    for argv, message in ((RESUME_ARGV, "holds an unfinished run; pass --resume"),
                          (other + ["--resume"], "was started with other settings")):
        assert cli(argv + ["--out", str(out)]) == 1
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1
        assert not out.exists() and {p.name: p.read_bytes() for p in parts.iterdir()} == kept
    row = json.loads((parts / "episode-00000.json").read_text())
    for name, why in (("episode-00003.json", "not the plan's n = 4, scene 1"),   # n = 3, scene 0
                      ("episode-00009.json", "the run has episodes 0..3")):
        (parts / name).write_text(json.dumps(row))
        assert cli(RESUME_ARGV + ["--resume", "--out", str(out)]) == 1
        err = capsys.readouterr().err
        assert f"{name}: not an episode of this run" in err and why in err
        assert err.count("\n") == 1 and not out.exists()
        (parts / name).unlink()


@pytest.mark.slow
def test_policy_eval_runs_a_dqn_checkpoint_with_its_learned_stop(tmp_path, capsys):
    import dataclasses

    from policy.nets.checkpoint import save_checkpoint
    from policy.config import PRESETS, TrainConfig
    from policy.nets.qnet import QNet

    # untrained nets, a stop threshold below every Q: the learned stop never fires, so the
    # push phase runs to --max-pushes even where the oracle would have stopped
    p = PRESETS["cpu"]
    config = TrainConfig(preset=dataclasses.replace(p, dqn=dataclasses.replace(p.dqn, stop_q=-1e9)))
    save_checkpoint(tmp_path / "dqn.pt", config, {k: QNet(p.qnet) for k in ("push", "grasp")})
    out = tmp_path / "eval"
    assert cli(["--policy", "dqn", "--checkpoint", str(tmp_path / "dqn.pt"), "--objects", "3", "3",
                "--scenes-per-n", "1", "--max-pushes", "2", "--grasps-per-object", "1",
                "--stop", "learned", "--no-progress", "--out", str(out)]) == 0
    assert "learned stop" in (out / "table.md").read_text()
    assert "learned stop" in capsys.readouterr().out
    row = next(csv.DictReader(open(out / "episodes.csv")))
    assert row["policy"] == "dqn" and int(row["pushes"]) == 2
    # by default a DQN's push phase ends by the gap stop: the packed scene reads unseparated
    out = tmp_path / "eval-default"
    assert cli(["--policy", "dqn", "--checkpoint", str(tmp_path / "dqn.pt"), "--objects", "3", "3",
                "--scenes-per-n", "1", "--max-pushes", "2", "--grasps-per-object", "1",
                "--no-progress", "--out", str(out)]) == 0
    assert "gap stop" in (out / "table.md").read_text()
    row = next(csv.DictReader(open(out / "episodes.csv")))
    assert float(row["score_start"]) < 1 and int(row["pushes"]) >= 1
    # a threshold above every Q: the learned stop declines the first push; with the oracle stop
    # only the simulator ends the push phase, so the same nets push
    never = TrainConfig(preset=dataclasses.replace(p, dqn=dataclasses.replace(p.dqn, stop_q=1e9)))
    save_checkpoint(tmp_path / "never.pt", never, {k: QNet(p.qnet) for k in ("push", "grasp")})
    for stop, pushes in (("learned", {0}), ("oracle", {1, 2})):   # 1: separated by the first
        out = tmp_path / f"eval-{stop}"
        assert cli(["--policy", "dqn", "--checkpoint", str(tmp_path / "never.pt"), "--stop", stop,
                    "--objects", "3", "3", "--scenes-per-n", "1", "--max-pushes", "2",
                    "--grasps-per-object", "1", "--no-progress", "--out", str(out)]) == 0
        row = next(csv.DictReader(open(out / "episodes.csv")))
        assert float(row["score_start"]) < 1 and int(row["pushes"]) in pushes, (stop, row)
    assert policy_arguments(EvalConfig(policy="dqn", stop="oracle")) == {"stop": False,
                                                                         "gaps": False}
    assert policy_arguments(EvalConfig(policy="heuristic")) == {}


@pytest.mark.slow
def test_the_learned_stop_reads_a_checkpoints_separation_net_and_q_reads_its_push_q(tmp_path,
                                                                                    capsys):
    import dataclasses

    from policy.nets.checkpoint import save_checkpoint
    from policy.config import PRESETS, TrainConfig
    from policy.nets.qnet import QNet
    from policy.stop_config import SeparationNetConfig
    from policy.nets.separation_net import SeparationNet, separation_net_state

    # Q never stops (stop_q below every Q), SeparationNet always does (stop_p = 0)
    p = PRESETS["cpu"]
    config = TrainConfig(preset=dataclasses.replace(p, dqn=dataclasses.replace(p.dqn, stop_q=-1e9)))
    net = SeparationNet(SeparationNetConfig(input_size=32, channels=(4,), strides=(2,)))
    save_checkpoint(tmp_path / "sep.pt", config, {k: QNet(p.qnet) for k in ("push", "grasp")},
                    separation_net=separation_net_state(net, stop_p=0.0))
    for stop, pushes in (("learned", 0), ("q", 2)):
        out = tmp_path / f"eval-{stop}"
        assert cli(["--policy", "dqn", "--checkpoint", str(tmp_path / "sep.pt"), "--stop", stop,
                    "--objects", "3", "3", "--scenes-per-n", "1", "--max-pushes", "2",
                    "--grasps-per-object", "1", "--no-progress", "--out", str(out)]) == 0
        row = next(csv.DictReader(open(out / "episodes.csv")))
        assert float(row["score_start"]) < 1 and int(row["pushes"]) == pushes, (stop, row)
    assert "ended by the q stop (Action-PNet's push Q)" in (out / "table.md").read_text()
    assert policy_arguments(EvalConfig(policy="dqn", stop="q")) == {
        "stop": True, "separation": False, "gaps": False}
    assert policy_arguments(EvalConfig(policy="dqn", stop="gaps")) == {
        "stop": True, "separation": False, "gaps": True}
    capsys.readouterr()
    assert cli(["--policy", "heuristic", "--stop", "q", "--out", str(tmp_path / "h")]) == 2
    err = capsys.readouterr().err
    assert "--stop q is a DQN's stop" in err and err.count("\n") == 1
    assert not (tmp_path / "h").exists()
