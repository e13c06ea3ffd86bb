"""policy-eval on a tiny budget: the files, the table, determinism across workers, bad arguments."""
import csv

import pytest

from policy.baselines import POLICIES, make_policy
from policy.evaluate import EvalConfig, cli, evaluate, summarize


def test_policy_eval_smoke(tmp_path, capsys):
    out = tmp_path / "eval"
    assert cli(["--policy", "heuristic", "--objects", "3", "3", "--scenes-per-n", "2",
                "--max-pushes", "2", "--grasps-per-object", "1", "--no-progress",
                "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["episodes.csv", "pushes.png", "results.csv",
                                                     "table.md"]
    rows = list(csv.DictReader(open(out / "episodes.csv")))
    assert len(rows) == 2 and {r["n"] for r in rows} == {"3"}
    assert all(int(r["pushes"]) <= 2 and int(r["grasp_attempts"]) <= 3 for r in rows)
    summary = list(csv.DictReader(open(out / "results.csv")))
    assert summary[0]["scenes"] == "2"
    assert "success of separation" in (out / "table.md").read_text()
    assert "| n = 3 |" in capsys.readouterr().out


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


@pytest.mark.parametrize("argv, message", [
    (["--policy", "dqn"], "invalid choice"),
    (["--policy", "random", "--workers", "0"], "--workers"),
    (["--policy", "random", "--objects", "5", "3"], "objects"),
    (["--policy", "random", "--reward", "prnet"], "checkpoint"),
])
def test_bad_arguments_give_one_line_and_exit_2(tmp_path, capsys, argv, message):
    with pytest.raises(SystemExit) as e:
        cli(argv + ["--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert e.value.code == 2 and message in err and err.count("\n") == 1
    assert not (tmp_path / "x").exists()


def test_an_existing_output_is_refused(tmp_path, capsys):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("mine")
    with pytest.raises(SystemExit) as e:
        cli(["--policy", "random", "--out", str(tmp_path / "full")])
    assert e.value.code == 2 and (tmp_path / "full" / "keep.txt").read_text() == "mine"


def test_policy_registry():
    assert set(POLICIES) == {"grasp-only", "random", "heuristic"}
    with pytest.raises(ValueError, match="choose from"):
        make_policy("dqn")
