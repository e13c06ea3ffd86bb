"""policy-eval on a tiny budget: the files, the table, determinism across workers, bad arguments;
the protocol's statistics on scripted episodes and constructed rows (exact numbers)."""
import csv
import json
import shlex
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from chid.config import from_dict
from policy.task.actions import Action
from policy.agents.registry import LEARNED, SCRIPTED, make_policy
from policy.cli.evaluate import eval_main as cli
from policy.evaluation.protocol import (PUSHES_STD_DDOF, EvalConfig, grasp_ratio, run_episode,
                                        summarize)
from policy.evaluation.report import results_table
from policy.evaluation.runner import evaluate, policy_arguments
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


def test_policy_registry():
    assert set(SCRIPTED) == {"grasp-only", "random", "heuristic"}       # the scripted ones
    assert set(LEARNED) == {"dqn"}
    with pytest.raises(ValueError, match="choose from"):
        make_policy("nonsense")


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
                "--no-progress", "--out", str(out)]) == 0
    assert "learned stop" in (out / "table.md").read_text()
    assert "learned stop" in capsys.readouterr().out
    row = next(csv.DictReader(open(out / "episodes.csv")))
    assert row["policy"] == "dqn" and int(row["pushes"]) == 2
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
    assert policy_arguments(EvalConfig(policy="dqn", stop="oracle")) == {"stop": False}
    assert policy_arguments(EvalConfig(policy="heuristic")) == {}



@pytest.mark.slow
def test_the_learned_stop_reads_a_checkpoints_separation_net_and_q_reads_its_push_q(tmp_path,
                                                                                    capsys):
    import dataclasses

    from policy.nets.checkpoint import save_checkpoint
    from policy.config import PRESETS, TrainConfig
    from policy.nets.qnet import QNet
    from policy.config import SeparationNetConfig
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
    assert policy_arguments(EvalConfig(policy="dqn", stop="q")) == {"stop": True,
                                                                     "separation": False}
    capsys.readouterr()
    assert cli(["--policy", "heuristic", "--stop", "q", "--out", str(tmp_path / "h")]) == 2
    err = capsys.readouterr().err
    assert "--stop q reads a DQN's push Q" in err and err.count("\n") == 1
    assert not (tmp_path / "h").exists()

# --- the protocol's statistics on scripted episodes and constructed rows -------------------------

class ScriptedEnv:
    """Stands in for PushGraspEnv: each step plays the next event of a script, ``separated``
    (S = 1 from then on), ``out`` (an object leaves the table: a push-out) or ``lifted`` (the
    0-based objects a grasp removes). The episode ends as the real one does: push-out, empty."""

    def __init__(self, n, script):
        from chid.scenes import SceneSpec

        self.n, self.script = n, list(script)
        self.catalogue, self.spec = None, SceneSpec("fixed", (0.5, 0.0), ())
        self.sim = SimpleNamespace(steps=0, poses=lambda: np.zeros((0, 7)),
                                   out_of_workspace=lambda: np.array(self.outs, bool))

    def reset(self, seed, n, scene):
        assert n == self.n
        self.seed, self.done, self.sep, self.left, self.outs = 7, False, False, n, [False] * n
        self.observation = self._observe()
        return self.observation

    def _observe(self):
        return SimpleNamespace(score=1.0 if self.sep else 0.3, out=any(self.outs),
                               num_objects=self.left)

    def separated(self):
        return self.sep

    def step(self, action):
        event = self.script.pop(0)
        self.sep = event.get("separated", self.sep)
        if event.get("out"):
            self.outs[self.outs.index(False)] = True
        lifted = event.get("lifted", ())
        for _ in lifted:
            self.left -= 1
            self.outs.pop()
        self.observation = self._observe()
        reason = "push-out" if self.observation.out else "empty" if self.left == 0 else ""
        self.done = bool(reason)
        return SimpleNamespace(reward=0.0, observation=self.observation,
                               info={"outcome": "done", "reason": reason, "lifted": lifted})


class AlwaysActs:
    name = "scripted"

    def reset(self, rng):
        pass

    def select(self, obs, kind):
        return Action(kind, (0, 0), 0)


def scripted_row(n, script, **config):
    env = ScriptedEnv(n, script)
    row = run_episode(env, AlwaysActs(), EvalConfig(**config), n, 0)
    assert not env.script, "the episode stopped before the script's end"
    return row


def test_a_push_out_fails_separation_keeps_its_pushes_and_charges_every_object():
    # the second push separates the rest but pushes one object off the table: the episode ends
    row = scripted_row(3, [{}, {"separated": True, "out": True}])
    assert row["end"] == "push-out" and row["pushes"] == 2
    assert row["separated"] is False and row["success"] is False
    assert (row["grasp_attempts"], row["grasped"], row["unlifted"], row["objects_out"]) == (0, 0, 3, 1)
    assert row["grasp_ratio"] == 0.0


def test_a_multi_lift_counts_both_objects_and_is_counted_itself():
    row = scripted_row(3, [{"separated": True}, {"lifted": (0, 1)}, {"lifted": (0,)}])
    assert row["success"] is True and row["pushes"] == 1 and row["end"] == "empty"
    assert (row["grasp_attempts"], row["grasped"], row["multi_lifts"], row["unlifted"]) == (2, 3, 1, 0)
    assert row["grasp_ratio"] == 1.5                  # objects per attempt, as the paper counts


def test_objects_left_when_the_grasp_budget_runs_out_count_as_failed_attempts():
    row = scripted_row(3, [{"separated": True}, {"lifted": (0,)}, {}, {}], grasps_per_object=1)
    assert (row["grasp_attempts"], row["grasped"], row["unlifted"]) == (3, 1, 2)
    assert row["grasp_ratio"] == pytest.approx(1 / 5)
    late = scripted_row(3, [{}] * 7 + [{"separated": True}], max_pushes=8, grasps_per_object=0)
    assert late["separated"] is True and late["success"] is False    # 8 pushes > 2n = 6


def test_grasp_ratio_is_objects_over_attempts_plus_unlifted_objects():
    assert grasp_ratio(3, 3, 3) == 1.0 and grasp_ratio(4, 8, 4) == 0.5   # the paper's n / attempts
    assert grasp_ratio(3, 6, 2) == pytest.approx(2 / 7)
    assert grasp_ratio(3, 0, 0) == 0.0 and grasp_ratio(3, 2, 3) == 1.5
    for bad in ((3, 2, 4), (3, -1, 0), (0, 0, 0)):
        with pytest.raises(ValueError):
            grasp_ratio(*bad)


def row(n, pushes=0, attempts=0, grasped=0, success=False, multi=0, end="", out=0):
    return {"policy": "p", "n": n, "pushes": pushes, "grasp_attempts": attempts,
            "grasped": grasped, "success": success, "multi_lifts": multi, "end": end,
            "objects_out": out}


def test_summary_is_the_mean_of_the_tests_ratios_with_the_pooled_figure_beside_it():
    s, = summarize([row(4, attempts=4, grasped=4, success=True), row(4, attempts=8, grasped=4)])
    assert s["grasp_success_pct"] == pytest.approx(75.0)            # (1 + 0.5) / 2
    assert s["grasp_success_pooled_pct"] == pytest.approx(100 * 8 / 12)
    assert s["separation_success_pct"] == 50.0 and s["scenes"] == 2


def test_summary_pushes_std_is_the_population_std():
    s, = summarize([row(3, pushes=p) for p in (1, 2, 3, 6)])
    assert s["pushes_mean"] == 3.0
    assert s["pushes_std"] == pytest.approx((14 / 4) ** 0.5)        # ddof 0, not (14 / 3) ** 0.5
    assert PUSHES_STD_DDOF == 0


def test_summary_of_scripted_episodes_counts_push_outs_unlifted_objects_and_multi_lifts():
    rows = [scripted_row(3, [{}, {"separated": True, "out": True}]),
            scripted_row(3, [{"separated": True}, {"lifted": (0, 1)}, {"lifted": (0,)}]),
            scripted_row(3, [{"separated": True}, {"lifted": (0,)}, {}, {}], grasps_per_object=1),
            scripted_row(5, [{"separated": True}] + [{"lifted": (0,)}] * 5)]
    three, five = summarize(rows)
    assert three["separation_success_pct"] == pytest.approx(200 / 3)
    assert three["pushes_mean"] == pytest.approx(4 / 3)
    assert three["pushes_std"] == pytest.approx(np.std([2, 1, 1]))
    assert three["grasp_success_pct"] == pytest.approx(100 * (0 + 1.5 + 0.2) / 3)
    assert three["grasp_success_pooled_pct"] == pytest.approx(100 * 4 / 5)
    assert (three["grasp_attempts"], three["grasped"], three["unlifted"], three["multi_lifts"],
            three["push_outs"], three["objects_out"]) == (5, 4, 5, 1, 1, 1)
    assert (five["grasp_success_pct"], five["multi_lifts"], five["unlifted"]) == (100.0, 0, 0)
    table = results_table([three, five])
    assert "| pushes, mean +- std (population, ddof 0) | 1.33 +- 0.47 | 1.00 +- 0.00 |" in table
    assert "| grasped / attempts, pooled (%) | 4 / 5 (80.00) | 5 / 5 (100.00) |" in table
    assert "| multi-lift grasps (two or more objects) | 1 | 0 |" in table
    assert "| objects not lifted (each a failed attempt) | 5 | 0 |" in table
    assert "| episodes ended by a push-out | 1 | 0 |" in table
    assert "unlifted = failed (%) | 56.67 | 100.00 |" in table
