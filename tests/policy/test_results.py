"""policy-results: Tables I-II from policy-eval folders beside the paper's rows, training curves
from policy-train folders, and one line with a non-zero exit for folders it cannot use."""
import json

import pandas as pd
import pytest

from chid.config import to_dict
from chid.files import write_csv, write_json
from policy.evaluation import paper_tables
from policy.config import TrainConfig
from policy.evaluation.protocol import EvalConfig
from policy.evaluation.report import write_results
from policy.cli.results import results_main as cli
from policy.learning.trainer import METRIC_FIELDS

OUT_FILES = ["grasp.png", "pushes.png", "results.csv", "separation.png", "sources.json",
             "tables.md"]
CURVE_FILES = ["curves.csv", "curves.md", "curves_grasp.png", "curves_push.png"]


def episode(n, scene, pushes, success, attempts, grasped, end="", multi=0):
    return {"policy": "dqn", "n": n, "scene": scene, "pushes": pushes, "success": success,
            "separated": success, "grasp_attempts": attempts, "grasped": grasped,
            "multi_lifts": multi, "objects_out": 0, "end": end}


def learned_run(folder, rows=None, checkpoint="runs/proposed/best.pt", **protocol):
    """A policy-eval folder written by policy-eval's own writer from constructed episodes of a
    learned policy with its learned stop: n = 3 and n = 4, two tests each."""
    rows = rows or [episode(3, 0, 2, True, 3, 3), episode(3, 1, 4, True, 4, 3, multi=1),
                    episode(4, 0, 9, False, 0, 0, end="push-out"), episode(4, 1, 5, True, 5, 4)]
    config = EvalConfig(policy="dqn", objects=(3, 4), scenes_per_n=2, checkpoint=checkpoint,
                        **{"stop": "learned"} | protocol)
    write_results(rows, folder, config, f"policy-eval --policy dqn --checkpoint {checkpoint} "
                                        f"--out {folder}")
    return folder


def train_run(folder, **config):
    """A policy-train folder: its config.json and a metrics.csv of constructed episodes."""
    folder.mkdir()
    write_json(folder / "config.json", {"command": f"policy-train --out {folder}",
                                        "config": to_dict(TrainConfig(**config))})
    rows = [{"row": "eval", "step": 0, "phase": "push", "eval_success": 0.0, "eval_pushes": 5.0}]
    step = 0
    for pushes in (6, 4, 2):
        step += pushes
        rows.append({"row": "episode", "step": step, "phase": "push", "actions": pushes,
                     "grasped": 0, "n": 6})
    rows.append({"row": "eval", "step": step, "phase": "push", "eval_pushes": 3.5})
    for attempts, grasped in ((4, 2), (2, 2)):
        step += attempts
        rows.append({"row": "episode", "step": step, "phase": "grasp", "actions": attempts,
                     "grasped": grasped, "n": 6})
    rows.append({"row": "eval", "step": step, "phase": "grasp", "eval_grasp_success": 0.8})
    write_csv(folder / "metrics.csv", rows, METRIC_FIELDS)
    return folder


def run(argv, capsys):
    status = cli([str(a) for a in argv])
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def test_tables_put_our_rows_beside_the_papers(tmp_path, capsys):
    learned = learned_run(tmp_path / "eval-proposed")
    out = tmp_path / "results"
    status, stdout, _ = run([f"{learned}=Proposed (ours)", "--out", out], capsys)
    assert status == 0
    assert sorted(p.name for p in out.iterdir()) == OUT_FILES
    table = (out / "tables.md").read_text()
    assert stdout == table
    # n = 3: 100% separated, pushes 3 +- 1, ratios 3/3 and 3/(4 + 0) -> 87.5%
    # n = 4: a push-out (0 of 4 lifted: 0 / (0 + 4)) and 4 / 5: 40%; pushes 7 +- 2
    assert ("| Proposed (ours) | ours: `dqn`, 2 per n, seeded scenes | learned | 100 | 50 | - | - "
            "| - | - |") in table
    assert ("| Proposed (ours) | ours: `dqn`, 2 per n, seeded scenes | learned | 3.00 +- 1.00 | "
            "7.00 +- 2.00 | - |") in table
    assert ("| Proposed (ours) | ours: `dqn`, 2 per n, seeded scenes | learned | 87.50 | 40.00 |"
            in table)
    assert "| Proposed (ours) | 0 / 1 | 1 / 0 | - |" in table          # push-outs / multi-lifts
    assert "| Non-RL pushing | paper | - | 100 | 96 | 96 | 96 | 84 | 60 |" in table
    assert "| The proposed method | paper | - | 2.80 +- 0.71 | 3.59 +- 0.85 |" in table
    assert "| Grasping-only method | paper | - | 32.75 | 32.26 |" in table
    assert "privileged" not in table.replace("marked", "")
    csv = pd.read_csv(out / "results.csv")
    paper = csv[csv["source"] == "paper"]
    assert len(paper) == 4 * len(paper_tables.OBJECTS)                # four named paper rows
    proposed = paper[paper["row"] == "The proposed method"].set_index("n")
    assert proposed.loc[8, "pushes_mean"] == 10.90 and proposed.loc[8, "grasp_success_pct"] == 97.56
    non_rl = paper[paper["row"] == "Non-RL pushing"].set_index("n")
    assert non_rl["grasp_success_pct"].isna().all()                  # not in Table II
    ours = csv[csv["source"] == "ours"].set_index("n")
    assert ours.loc[3, "grasp_success_pct"] == 87.5 and ours.loc[4, "separation_success_pct"] == 50
    assert set(ours["stop"]) == {"learned"} and not ours["privileged"].any()
    sources = json.loads((out / "sources.json").read_text())
    assert sources["evaluations"][0]["command"].startswith("policy-eval --policy dqn")
    assert sources["evaluations"][0]["row"] == "Proposed (ours)"


def test_a_row_that_never_pushes_is_in_table_ii_only(tmp_path, capsys):
    folder = tmp_path / "eval-grasp-only"
    rows = [episode(3, 0, 0, False, 3, 2), episode(3, 1, 0, False, 4, 3)]
    config = EvalConfig(policy="dqn", objects=(3, 3), scenes_per_n=2, stop="learned",
                        max_pushes=0)
    write_results(rows, folder, config, f"policy-eval --policy dqn --max-pushes 0 --out {folder}")
    proposed = learned_run(tmp_path / "eval-proposed")
    status, table, _ = run([f"{proposed}=Proposed", f"{folder}=Grasping-only",
                            "--out", tmp_path / "results"], capsys)
    assert status == 0
    table_i, table_ii = table.split("**Table II")
    assert "| Proposed |" in table_i and "| Grasping-only |" not in table_i
    # 2 of 3 lifted in 3 attempts (the unlifted one charged: 2 / 4) and 3 in 4: 62.5%
    assert "| Grasping-only | ours: `dqn`, 2 per n, seeded scenes | learned | 62.50 | - |" in table_ii
    assert "Rows that never push (`--max-pushes 0`: Grasping-only) are in Table II only." in table


def test_runs_that_share_a_label_are_one_row_with_the_spread_between_them(tmp_path, capsys):
    seed0 = learned_run(tmp_path / "seed0")
    # n = 3: neither separated, 6 and 8 pushes, all lifted; n = 4: both, 5 and 3 pushes
    seed1 = learned_run(tmp_path / "seed1", [
        episode(3, 0, 6, False, 3, 3), episode(3, 1, 8, False, 3, 3),
        episode(4, 0, 5, True, 4, 4), episode(4, 1, 3, True, 4, 4)], "runs/seed1/last.pt")
    single = learned_run(tmp_path / "single", checkpoint="runs/other/last.pt")
    push_only = learned_run(tmp_path / "push-only", checkpoint="runs/other/last.pt",
                            grasps_per_object=0)
    out = tmp_path / "results"
    status, table, err = run([f"{seed0}=Proposed", f"{single}=Other", f"{seed1}=Proposed",
                              f"{push_only}=Push net", "--out", out], capsys)
    assert status == 0, err
    assert "4 evaluations in 3 rows" in err
    source = "ours: `dqn`, 2 runs x 2 per n, seeded scenes | learned"
    table_i, table_ii = table.split("**Table II")
    # separation: 100 and 0% at n = 3 (sd, ddof 1: 70.7), 50 and 100% at n = 4 (35.4)
    assert f"| Proposed | {source} | 50 +- 71 | 75 +- 35 | - |" in table_i
    assert "| Other | ours: `dqn`, 2 per n, seeded scenes | learned | 100 | 50 | - |" in table_i
    # pushes over the four tests: 2, 4, 6, 8 (5 +- 2.24) and 9, 5, 5, 3 (5.5 +- 2.18)
    assert f"| Proposed | {source} | 5.00 +- 2.24 | 5.50 +- 2.18 | - |" in table_i
    # grasp success 87.5 and 100% (93.75 +- 8.84), 40 and 100% (70 +- 42.43)
    assert f"| Proposed | {source} | 93.75 +- 8.84 | 70.00 +- 42.43 | - |" in table_ii
    assert "| Push net |" in table_i and "| Push net |" not in table_ii.split("**Behind")[0]
    assert "Rows that never grasp (`--grasps-per-object 0`: Push net) are in Table I only." in table
    assert "| Proposed | 0 / 1 | 1 / 0 | - |" in table             # summed over the two runs
    assert f"| Proposed | `{seed0}` | 100 | 50 | - | - | - | - | 3 of 4 |" in table   # each run
    assert f"| Proposed | `{seed1}` | 0 | 100 | - | - | - | - | 2 of 4 |" in table
    assert "A row of several runs (Proposed: 2;" in table
    csv = pd.read_csv(out / "results.csv")
    ours = csv[(csv["source"] == "ours") & (csv["row"] == "Proposed")].set_index("n")
    assert ours.loc[3, "runs"] == 2 and ours.loc[3, "scenes"] == 2
    assert ours.loc[3, "separation_success_sd"] == pytest.approx(50 * 2 ** 0.5)
    assert ours.loc[4, "pushes_std"] == pytest.approx(4.75 ** 0.5)
    assert ours.loc[3, "folder"] == f"{seed0};{seed1}"
    sources = json.loads((out / "sources.json").read_text())
    assert [e["folder"] for e in sources["evaluations"]] == [str(seed0), str(seed1),
                                                             str(single), str(push_only)]


def test_runs_of_one_row_must_share_the_protocol(tmp_path, capsys):
    seed0 = learned_run(tmp_path / "seed0")
    oracle = learned_run(tmp_path / "oracle", checkpoint="runs/seed1/last.pt", stop="oracle")
    same = learned_run(tmp_path / "same")                  # the same checkpoint as seed0
    fewer = learned_run(tmp_path / "fewer", checkpoint="runs/seed2/last.pt")
    pd.read_csv(fewer / "results.csv").iloc[:1].to_csv(fewer / "results.csv", index=False)
    out = tmp_path / "out"
    for other, message in ((oracle, "differ in stop; the runs of one row must share"),
                           (same, "evaluate one checkpoint; label them apart"),
                           (seed0, "are one folder"), (fewer, "cover different n")):
        status, _, err = run([f"{seed0}=A", f"{other}=A", "--out", out], capsys)
        assert status == 1 and message in err and err.count("\n") == 1, err
        assert not out.exists()


def test_curves_from_training_runs(tmp_path, capsys):
    a = train_run(tmp_path / "model3", objects=(6, 6), reward="prnet")
    b = train_run(tmp_path / "model1", objects=(6, 6), reward="final", nms=False)
    out = tmp_path / "ablation"
    status, stdout, _ = run(["--curves", f"{a}=Model 3", b, "--window", "2", "--out", out], capsys)
    assert status == 0
    assert sorted(p.name for p in out.iterdir()) == CURVE_FILES + ["sources.json"]
    curves = pd.read_csv(out / "curves.csv")
    training = curves[curves["series"] == "training"]
    push = training[(training["row"] == "Model 3") & (training["phase"] == "push")]
    assert push["step"].tolist() == [6, 10, 12] and push["value"].tolist() == [6, 4, 2]
    assert push["running_mean"].tolist()[1:] == [5.0, 3.0] and pd.isna(push["running_mean"].iloc[0])
    grasp = training[(training["row"] == "model1") & (training["phase"] == "grasp")]
    assert grasp["step"].tolist() == [4, 6] and grasp["value"].tolist() == [0.5, 1.0]
    # the held-out evaluations at the phase's steps: the grasp phase began at run step 12
    held_out = curves[(curves["series"] == "held-out") & (curves["row"] == "Model 3")]
    assert held_out[["phase", "step", "value"]].values.tolist() == [["push", 0, 5.0],
                                                                    ["push", 12, 3.5],
                                                                    ["grasp", 6, 0.8]]
    table = (out / "curves.md").read_text()
    assert stdout == table
    assert "| Model 3 | dqn | prnet | True | True | [6, 6] | 0 |" in table
    assert "| model1 | dqn | final | False | True | [6, 6] | 0 |" in table
    assert "| 3.00 at 12 | 0.75 at 6 | 5.00, 3.50 | 0.80 |" in table
    sources = json.loads((out / "sources.json").read_text())
    assert [r["reward"] for r in sources["training_runs"]] == ["prnet", "final"]


def test_folders_it_cannot_use_are_refused_in_one_line(tmp_path, capsys):
    good = learned_run(tmp_path / "good")
    no_results = learned_run(tmp_path / "no-results")
    (no_results / "results.csv").unlink()
    no_config = tmp_path / "no-config"
    no_config.mkdir()
    (no_config / "results.csv").write_text("n\n3\n")
    not_json = learned_run(tmp_path / "not-json")
    (not_json / "config.json").write_text("{'policy': ")
    columns = learned_run(tmp_path / "columns")
    pd.read_csv(columns / "results.csv").drop(columns=["pushes_std"]).to_csv(
        columns / "results.csv", index=False)
    training = train_run(tmp_path / "training")
    empty_metrics = train_run(tmp_path / "empty-metrics")
    write_csv(empty_metrics / "metrics.csv", [{"row": "eval", "step": 0}], METRIC_FIELDS)
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("mine")
    out = tmp_path / "out"
    cases = [
        ([tmp_path / "missing"], 1, "no such directory"),
        ([no_results], 1, "no results.csv"),
        ([good, no_config], 1, "no config.json, so not a policy-eval run"),
        ([not_json], 1, "not readable JSON"),
        ([columns], 1, "missing columns pushes_std"),
        ([training], 1, "not a policy-eval run (its config.json is from policy-train)"),
        (["--curves", good], 1, "not a policy-train run (its config.json is from policy-eval)"),
        (["--curves", empty_metrics], 1, "no training episodes"),
        ([f"{good}=A", f"{no_results}=A"], 1, "no results.csv"),
        ([f"{good}=A", f"{good}=A"], 1, "are one folder"),
        ([f"{good}="], 2, "give FOLDER or FOLDER=LABEL"),
        ([], 2, "at least one EVAL_DIR"),
        ([good, "--window", "0"], 2, "--window"),
    ]
    for argv, status, message in cases:
        got, _, err = run([*argv, "--out", out], capsys)
        assert got == status, argv
        assert message in err and err.count("\n") == 1, err
        assert err.startswith("policy-results: error:"), err
        assert not out.exists()
    got, _, err = run([good, "--out", tmp_path / "full"], capsys)
    assert got == 1 and "not an empty directory" in err
    assert sorted(p.name for p in (tmp_path / "full").iterdir()) == ["keep.txt"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]   # no temporary left


@pytest.mark.slow
def test_tiny_policy_eval_and_policy_train_runs(tmp_path, capsys):
    from policy.cli.evaluate import eval_main as policy_eval
    from policy.cli.train import train_main as policy_train

    folders = []
    for policy in ("random", "heuristic", "grasp-only"):
        folder = tmp_path / f"eval-{policy}"
        assert policy_eval(["--policy", policy, "--objects", "3", "3", "--scenes-per-n", "2",
                            "--max-pushes", "2", "--no-progress", "--out", str(folder)]) == 0
        folders.append(folder)
    train = tmp_path / "train"
    assert policy_train(["--out", str(train), "--preset", "cpu", "--reward", "final",
                         "--push-steps", "4", "--grasp-steps", "2", "--objects", "3", "3",
                         "--no-progress"]) == 0
    capsys.readouterr()
    out = tmp_path / "results"
    status, stdout, _ = run([*folders, "--curves", f"{train}=final reward", "--out", out], capsys)
    assert status == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(OUT_FILES + CURVE_FILES)
    csv = pd.read_csv(out / "results.csv")
    ours = csv[csv["source"] == "ours"].set_index("row")
    assert list(ours.index) == ["eval-random", "eval-heuristic", "eval-grasp-only"]
    assert set(ours["n"]) == {3} and set(ours["scenes"]) == {2} and set(ours["stop"]) == {"oracle"}
    assert ours["privileged"].to_dict() == {"eval-random": False, "eval-heuristic": True,
                                            "eval-grasp-only": False}
    for folder in folders:                       # the numbers are the folder's own
        own = pd.read_csv(folder / "results.csv").iloc[0]
        row = ours.loc[folder.name]
        for c in ("separation_success_pct", "pushes_mean", "pushes_std", "grasp_success_pct"):
            assert row[c] == pytest.approx(own[c]), (folder.name, c)
    assert ours.loc["eval-grasp-only", "pushes_mean"] == 0
    assert ("| eval-heuristic (privileged) | ours: `heuristic`, 2 per n, seeded scenes | oracle |"
            in stdout)
    assert "`heuristic` reads the simulator's instance segmentation" in stdout
    curves = pd.read_csv(out / "curves.csv")
    assert curves.groupby("phase")["step"].max().to_dict() == {"grasp": 2, "push": 4}
