import json

import numpy as np
import pandas as pd
import pytest

import torch
from torch import nn

from prnet.config import EvalConfig, TrainConfig
from prnet.evaluate import (classification_metrics, delta_metrics, expected_calibration_error,
                            probabilities, reversal_agreement, run)
from prnet.model import PRNetConfig
from prnet.reward import AGGREGATION_REWARD, SEPARATION_REWARD, PushReward
from prnet.train import main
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
    assert {"accuracy", "precision", "recall", "f1", "roc_auc", "ece", "reversal_agreement",
            "confusion", "breakdown"} <= set(saved)
    assert saved["ece_bins"] == 10 and 0 <= saved["ece"] <= 1
    assert saved["reversal_pairs"] == 32 and 0 <= saved["reversal_agreement"] <= 1   # 32 label-1 pairs
    assert set(saved["breakdown"]) == {"num_objects", "difficulty", "kind", "separation_change",
                                       "separation_change_size"}
    assert "delta" not in saved and "dS head" not in (tmp_path / "metrics.md").read_text()
    change = saved["breakdown"]["separation_change"]   # the toy file: dS = 0.1 (label 0) or 0.6
    assert change["[+0.06, +0.20)"]["n"] == change["[+0.20, +1.00]"]["n"] == 32
    assert change["[+0.06, +0.20)"]["roc_auc"] is None    # one class: NaN is written as null
    assert change["[+0.06, +0.20)"]["reversal_agreement"] is None     # no label-1 pairs in it
    assert change["[+0.20, +1.00]"]["reversal_pairs"] == 32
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


def test_separation_change_bins_cover_the_whole_range():
    from prnet.evaluate import breakdowns
    change = np.array([-1.0, -0.2, -0.05, 0.0, 0.02, 0.1, 0.5, 1.0])
    frame = pd.DataFrame({"separation_before": np.where(change < 0, -change, 0.0),
                          "separation_after": np.where(change > 0, change, 0.0),
                          "label": (change > 0.02).astype(int), "probability": 0.5,
                          "probability_reversed": 0.5,
                          "scene_num_objects": 3, "difficulty": "easy", "kinds": [("a",)] * 8})
    bins = breakdowns(frame)["separation_change"]
    assert [v["n"] for v in bins.values()] == [1, 1, 1, 1, 1, 1, 2]   # -1 and +1 included
    # |dS|: 0; 0.02; 0.05; 0.1; 0.2, 0.5, 1, 1 (the top edge in the last band)
    sizes = breakdowns(frame)["separation_change_size"]
    assert list(sizes) == ["[0.00, 0.01)", "[0.02, 0.06)", "[0.06, 0.20)", "[0.20, 1.00]"]
    assert [v["n"] for v in sizes.values()] == [1, 2, 1, 4]


def test_ece_of_a_perfectly_calibrated_set_is_zero():
    # 20 pairs in each bin, all at P = b/10 + 0.05, of which exactly that share is labelled 1
    p = np.repeat(np.arange(10) / 10 + 0.05, 20)
    y = np.concatenate([np.r_[np.ones(2 * b + 1), np.zeros(19 - 2 * b)] for b in range(10)])
    assert expected_calibration_error(p, y) == pytest.approx(0.0, abs=1e-12)


def test_ece_of_a_miscalibrated_set_by_hand():
    # bin 9: P 0.95, 0.95, 0.95, 1.0 (P = 1 falls in the last bin), labels 1 1 0 0: |0.5 - 0.9625|
    # bin 1: P 0.15, 0.15, labels 0 0: |0 - 0.15|
    p = np.array([0.95, 0.95, 0.95, 1.0, 0.15, 0.15])
    y = np.array([1, 1, 0, 0, 0, 0])
    assert expected_calibration_error(p, y) == pytest.approx(4 / 6 * 0.4625 + 2 / 6 * 0.15)
    assert classification_metrics(p, y)["ece"] == pytest.approx(4 / 6 * 0.4625 + 2 / 6 * 0.15)
    assert np.isnan(expected_calibration_error(np.array([]), np.array([])))


class MeanHeightStub(nn.Module):
    """Logits from the maps' mean heights: ``ordered`` -> class 1 when after is higher than
    before (flips under swapping); else class 1 when the two together are high (ignores order)."""

    def __init__(self, ordered: bool):
        super().__init__()
        self.config, self.ordered = PRNetConfig(), ordered

    def forward(self, before, after):
        b, a = before.mean((1, 2, 3)), after.mean((1, 2, 3))
        z = 100 * (a - b) if self.ordered else 100 * (a + b)
        return torch.stack([torch.zeros_like(z), z], 1)


def _loader():
    # 4 label-1 pairs whose after is higher than before, 2 label-0 pairs the other way round.
    # The order-blind stub says 1 where before + after standardised is above 0, i.e. where the
    # two heights add up to more than 2 * 0.485 * 0.25 m (PRNetConfig's mean and height range).
    heights = [(0.0, 0.1), (0.0, 0.1), (0.1, 0.2), (0.1, 0.2), (0.1, 0.0), (0.2, 0.1)]
    items = [(torch.full((1, 16, 16), b), torch.full((1, 16, 16), a), torch.tensor(int(a > b)))
             for b, a in heights]
    return torch.utils.data.DataLoader(items, batch_size=4)


def test_reversal_agreement_of_a_model_that_flips_under_swapping_is_one():
    p, p_rev = probabilities(MeanHeightStub(ordered=True), _loader(), torch.device("cpu"))
    label = np.array([1, 1, 1, 1, 0, 0])
    assert np.array_equal(p >= 0.5, label == 1) and np.array_equal(p_rev < 0.5, label == 1)
    assert reversal_agreement(p_rev, label) == (1.0, 4)


def test_reversal_agreement_of_a_model_that_ignores_order():
    model = MeanHeightStub(ordered=False)
    p, p_rev = probabilities(model, _loader(), torch.device("cpu"))
    assert np.allclose(p, p_rev)                      # the same answer both ways round
    label = np.array([1, 1, 1, 1, 0, 0])
    assert np.array_equal(p >= 0.5, [0, 0, 1, 1, 0, 1])
    # reversed = forward: of the 4 label-1 pairs, the 2 it calls aggregation either way agree
    assert reversal_agreement(p_rev, label) == (0.5, 4)
    assert np.isnan(reversal_agreement(p_rev, np.zeros(6))[0])


def test_delta_metrics_by_hand():
    m = delta_metrics(np.array([0.1, 0.3, -0.2, 0.0]), np.array([0.2, 0.3, 0.1, -0.1]))
    assert m["n"] == 4
    assert m["mae"] == pytest.approx((0.1 + 0 + 0.3 + 0.1) / 4)
    assert m["rmse"] == pytest.approx(np.sqrt((0.01 + 0 + 0.09 + 0.01) / 4))
    # ranks 3, 4, 1, 2 against 3, 4, 2, 1: Spearman 1 - 6 * 2 / (4 * 15)
    assert m["spearman"] == pytest.approx(0.8)
    assert m["pearson"] == pytest.approx(np.corrcoef([0.1, 0.3, -0.2, 0.0], [0.2, 0.3, 0.1, -0.1])[0, 1])
    assert m["sign_accuracy"] == pytest.approx(3 / 4)      # -0.2 against +0.1 is on the wrong side
    flat = delta_metrics(np.zeros(3), np.array([0.1, 0.2, 0.3]))
    assert np.isnan(flat["pearson"]) and np.isnan(flat["spearman"]) and flat["mae"] == pytest.approx(0.2)
    assert delta_metrics(np.zeros(0), np.zeros(0))["n"] == 0


@pytest.mark.slow
def test_train_and_eval_with_the_delta_head_from_the_command_line(graded_toy_file, tmp_path, capsys):
    import chid
    from prnet.cli import eval_main, train_main

    run_dir = tmp_path / "run"
    assert train_main(["--train", str(graded_toy_file), "--out", str(run_dir), "--quick",
                       "--epochs", "1", "--max-pairs", "96", "--no-in-memory", "--workers", "0",
                       "--delta-weight", "1.0", "--quiet"]) == 0, capsys.readouterr().err
    saved = json.loads((run_dir / "config.json").read_text())
    assert saved["config"]["model"]["delta_weight"] == 1.0
    assert "val_delta_mae" in (run_dir / "metrics.csv").read_text().splitlines()[0]
    out = tmp_path / "eval"
    assert eval_main(["--checkpoint", str(run_dir / "best.pt"), "--data", str(graded_toy_file),
                      "--out", str(out), "--workers", "0"]) == 0
    assert "dS mae" in capsys.readouterr().out
    metrics = json.loads((out / "metrics.json").read_text())
    pairs = chid.PushPairs(graded_toy_file, delta=True)
    items = [pairs[i] for i in range(len(pairs))]
    r = PushReward(run_dir / "best.pt", "cpu")(torch.stack([it["before"] for it in items]),
                                              torch.stack([it["after"] for it in items]))
    true = torch.stack([it["delta"] for it in items]).numpy()
    assert metrics["delta"]["n"] == len(items)
    # prnet-eval scores the model as saved, the reward with BatchNorm folded: equal to rounding
    assert metrics["delta"]["mae"] == pytest.approx(np.abs(r.delta - true).mean(), abs=1e-4)
    assert "## The dS head" in (out / "metrics.md").read_text()
