import json

import numpy as np
import pandas as pd
import pytest

from prnet.evaluate import EvalConfig, classification_metrics, cli, run
from prnet.reward import AGGREGATION_REWARD, SEPARATION_REWARD, PushReward
from prnet.train import TrainConfig, main
from tests.prnet.test_train import TOY_TRAINING


@pytest.fixture(scope="module")
def trained(toy_file, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    main(TrainConfig(train=str(toy_file), out=str(out), **TOY_TRAINING), progress=False)
    return out / "last.pt"


def test_metrics_exact():
    p = np.array([0.9, 0.8, 0.3, 0.6, 0.1, 0.2])
    y = np.array([1, 1, 1, 0, 0, 0])
    m = classification_metrics(p, y)
    assert m["accuracy"] == pytest.approx(4 / 6)
    assert m["precision"] == pytest.approx(2 / 3) and m["recall"] == pytest.approx(2 / 3)
    assert m["confusion"] == [[2, 1], [1, 2]]
    assert m["roc_auc"] == pytest.approx(8 / 9)


@pytest.mark.slow
def test_eval_writes_metrics_breakdowns_and_plots(trained, toy_test_file, tmp_path):
    result = run(EvalConfig(str(trained), str(toy_test_file), str(tmp_path), workers=0))
    assert result["accuracy"] >= 0.9
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert {"accuracy", "precision", "recall", "f1", "roc_auc", "confusion", "breakdown"} <= set(saved)
    assert set(saved["breakdown"]) == {"num_objects", "difficulty", "kind", "separation_change"}
    change = saved["breakdown"]["separation_change"]   # the toy file: dS = 0.1 (label 0) or 0.6
    assert change["[+0.06, +0.20)"]["n"] == change["[+0.20, +1.00]"]["n"] == 32
    assert change["[+0.06, +0.20)"]["roc_auc"] is None    # one class: NaN is written as null
    assert sum(v["n"] for v in saved["breakdown"]["num_objects"].values()) == 64
    for png in ("confusion.png", "roc.png", "reliability.png"):
        assert (tmp_path / png).stat().st_size > 1000
    assert "| accuracy |" in (tmp_path / "metrics.md").read_text()


@pytest.mark.slow
def test_push_reward_for_one_pair_and_a_batch(trained, toy_test_file):
    import chid
    reward = PushReward(trained, device="cpu")
    pairs = chid.PushPairs(toy_test_file)
    items = [pairs[i] for i in range(16)]
    one = reward(items[1]["before"][0].numpy(), items[1]["after"][0].numpy())
    assert one.reward.shape == (1,) and one.reward[0] in (SEPARATION_REWARD, AGGREGATION_REWARD)
    import torch
    batch = reward(torch.stack([it["before"] for it in items]), torch.stack([it["after"] for it in items]))
    labels = np.array([it["label"].item() for it in items])
    assert batch.reward.shape == (16,) and ((batch.probability >= 0.5) == labels).mean() >= 0.8
    assert np.array_equal(batch.reward == SEPARATION_REWARD, batch.probability >= 0.5)
    with pytest.raises(ValueError, match="expected depth maps"):
        reward(np.zeros((2, 2, 3, 4, 5)), np.zeros((2, 2, 3, 4, 5)))


def test_eval_cli_errors(tmp_path, toy_test_file, capsys):
    argv = ["--data", str(toy_test_file), "--out", str(tmp_path / "o")]
    assert cli(["--checkpoint", str(tmp_path / "x.pt"), *argv]) == 1
    err = capsys.readouterr().err
    assert "no such checkpoint" in err and err.count("\n") == 1
    assert cli(["--checkpoint", str(tmp_path / "x.pt"), *argv, "--batch-size", "0"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("prnet-eval: error: ") and "batch size" in err and err.count("\n") == 1
    assert not (tmp_path / "o").exists()


def test_separation_change_bins_cover_the_whole_range():
    from prnet.evaluate import breakdowns
    change = np.array([-1.0, -0.2, -0.05, 0.0, 0.02, 0.1, 0.5, 1.0])
    frame = pd.DataFrame({"separation_before": np.where(change < 0, -change, 0.0),
                          "separation_after": np.where(change > 0, change, 0.0),
                          "label": (change > 0.02).astype(int), "probability": 0.5,
                          "scene_num_objects": 3, "difficulty": "easy", "kinds": [("a",)] * 8})
    bins = breakdowns(frame)["separation_change"]
    assert [v["n"] for v in bins.values()] == [1, 1, 1, 1, 1, 1, 2]   # -1 and +1 included
