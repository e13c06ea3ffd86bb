"""A policy-eval run's files and table (policy.evaluation.report) from constructed episodes:
the table's cells, its title, and the five files written at once."""
import csv
import json

import pytest

from chid.config import from_dict
from policy.evaluation.protocol import EPISODE_FIELDS, EvalConfig, summarize
from policy.evaluation.report import results_table, results_title, write_results


def row(n, scene=0, pushes=0, attempts=0, grasped=0, success=False, multi=0, end="", out=0):
    return {"policy": "p", "n": n, "scene": scene, "pushes": pushes, "grasp_attempts": attempts,
            "grasped": grasped, "success": success, "separated": success, "multi_lifts": multi,
            "end": end, "objects_out": out}


# n = 3: a push-out after 2 pushes, a multi-lift test, a test out of grasps; n = 5: all lifted
ROWS = [row(3, 0, pushes=2, end="push-out", out=1),
        row(3, 1, pushes=1, attempts=2, grasped=3, success=True, multi=1, end="empty"),
        row(3, 2, pushes=1, attempts=3, grasped=1, success=True),
        row(5, 0, pushes=1, attempts=5, grasped=5, success=True, end="empty")]


def test_the_table_has_a_column_per_n_and_the_counts_behind_the_metrics():
    table = results_table(summarize(ROWS))
    assert table.splitlines()[0] == "| metric | n = 3 | n = 5 |"
    assert "| success of separation, <= 2n pushes, no push-out (%) | 67 | 100 |" in table
    assert "| pushes, mean +- std (population, ddof 0) | 1.33 +- 0.47 | 1.00 +- 0.00 |" in table
    assert "unlifted = failed (%) | 56.67 | 100.00 |" in table      # (0 + 1.5 + 0.2) / 3
    assert "| grasped / attempts, pooled (%) | 4 / 5 (80.00) | 5 / 5 (100.00) |" in table
    assert "| multi-lift grasps (two or more objects) | 1 | 0 |" in table
    assert "| objects not lifted (each a failed attempt) | 5 | 0 |" in table
    assert "| episodes ended by a push-out | 1 | 0 |" in table
    never = results_table(summarize([row(3)]))                   # no grasp attempted: no ratio
    assert "| grasped / attempts, pooled (%) | 0 / 0 |" in never


@pytest.mark.parametrize("config, title", [
    (EvalConfig(), "Policy `heuristic`, push phase ended by the oracle stop"),
    (EvalConfig(policy="dqn", stop="q"),
     "Policy `dqn`, push phase ended by the q stop (Action-PNet's push Q)"),
    (EvalConfig(policy="dqn", stop="learned", scenes="bench.json"),
     "Policy `dqn`, push phase ended by the learned stop, scenes of `bench.json`"),
])
def test_the_title_names_the_policy_its_stop_and_the_scene_file(config, title):
    assert results_title(config) == title


def test_write_results_writes_the_five_files_into_a_new_folder(tmp_path):
    config = EvalConfig(policy="random", objects=(3, 5), scenes_per_n=3)
    out = tmp_path / "eval"
    summary = write_results(ROWS, out, config, "policy-eval --policy random", {"scenes_sha256": "ab"})
    assert summary == summarize(ROWS)
    assert sorted(p.name for p in out.iterdir()) == ["config.json", "episodes.csv", "pushes.png",
                                                     "results.csv", "table.md"]
    assert list(tmp_path.iterdir()) == [out]                      # nothing left beside it
    written = json.loads((out / "config.json").read_text())
    assert written["command"] == "policy-eval --policy random" and written["scenes_sha256"] == "ab"
    assert from_dict(EvalConfig, written["config"]) == config
    with open(out / "episodes.csv") as f:
        episodes = list(csv.DictReader(f))
    assert tuple(episodes[0]) == EPISODE_FIELDS and len(episodes) == 4
    with open(out / "results.csv") as f:
        results = list(csv.DictReader(f))
    assert [(r["n"], r["scenes"], r["push_outs"]) for r in results] == [("3", "3", "1"),
                                                                        ("5", "1", "0")]
    assert (out / "table.md").read_text() == (results_title(config) + "\n\n"
                                              + results_table(summary))
    assert (out / "pushes.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
