import json
import math
import re

import pytest

from chid.schema import open_pairs
from prnet.card import _num
from prnet.checkpoint import load_model, read_checkpoint
from prnet.cli import eval_main
from prnet.config import TrainConfig
from prnet.train import main
from tests.prnet.test_train import TOY_TRAINING


@pytest.fixture(scope="module")
def evaluated(toy_file, toy_test_file, tmp_path_factory):
    """A one-epoch toy checkpoint evaluated by prnet-eval with a data card."""
    run_dir = tmp_path_factory.mktemp("card-run")
    main(TrainConfig(train=str(toy_file), out=str(run_dir), **{**TOY_TRAINING, "epochs": 1}),
         progress=False)
    out = run_dir / "eval"
    argv = ["--checkpoint", str(run_dir / "last.pt"), "--data", str(toy_test_file), "--out", str(out),
            "--workers", "0", "--data-card", "data_cards/chid-default.md"]
    assert eval_main(argv) == 0
    return run_dir / "last.pt", out, argv


METRICS = ("accuracy", "precision", "recall", "f1", "roc_auc", "ece", "reversal_agreement")


def _rows(text: str, heading: str) -> list[list[str]]:
    block, rest = [], text[text.index(heading):].splitlines()[1:]
    for x in rest:
        if x.startswith("|"):
            block.append([c.strip() for c in x.strip("|").split("|")])
        elif block:
            break
    return block[2:]


def _undefined(value) -> bool:
    """metrics.json writes an undefined metric (NaN, e.g. a one-class ROC-AUC) as null."""
    return value is None or math.isnan(value)


def _same(cell: str, value: float | None) -> bool:
    return cell == "n/a" if _undefined(value) else cell == f"{value:.4f}"


@pytest.mark.slow
def test_every_number_of_the_model_card_matches_metrics_json(evaluated):
    checkpoint, out, _ = evaluated
    card = (out / "MODEL_CARD.md").read_text()
    m = json.loads((out / "metrics.json").read_text())
    state = read_checkpoint(checkpoint)
    front = card.split("---\n")[1]
    for name in METRICS:
        if not _undefined(m[name]):
            assert f"- type: {name}\n      value: {m[name]!r}\n" in front
    assert {r[0]: r[1] for r in _rows(card, "## Evaluation")} == {
        k: ("n/a" if _undefined(m[k]) else f"{m[k]:.4f}")
        for k in METRICS}
    assert f"share of the {m['reversal_pairs']} label-1 pairs" in card
    assert f"ECE {_num(m['ece'])}, time-reversal agreement {_num(m['reversal_agreement'])}." in card
    confusion = _rows(card, "Confusion (rows true")
    assert [[int(c) for c in r[1:]] for r in confusion] == m["confusion"]
    for key, table in m["breakdown"].items():
        rows = {r[0]: r for r in _rows(card, f"### By {key.replace('_', ' ')}")}
        assert set(rows) == set(table)
        for value, v in table.items():
            r = rows[value]
            assert int(r[1]) == v["n"]
            assert len(r) == 2 + len(METRICS)
            assert all(_same(c, v[k]) for c, k in zip(r[2:], METRICS))
    details = {r[0]: r[1] for r in _rows(card, "## Model details")}
    model = load_model(checkpoint)
    assert int(details["parameters"]) == sum(p.numel() for p in model.parameters())
    assert details["backbone"] == state["model_config"]["backbone"]
    assert details["fc"] == json.dumps(state["model_config"]["fc"])
    with open_pairs(m["data"]) as f:
        assert f"split: {f.attrs['split']}\n" in front
    training = {r[0]: r[1] for r in _rows(card, "## Training\n")}
    for k, v in state["train_config"].items():
        if k != "model":
            assert training[k] == (json.dumps(v) if isinstance(v, (list, dict)) else str(v)), k
    assert f"after epoch {state['epoch']}" in card
    assert "[data_cards/chid-default.md](data_cards/chid-default.md)" in card
    assert re.search(r"`prnet-eval --checkpoint \S+last.pt --data \S+ --out \S+ --workers 0 "
                     r"--data-card data_cards/chid-default.md`", card)
    assert "## Limitations" in card and "Simulation only" in card


@pytest.mark.slow
def test_eval_writes_its_config_and_command_beside_the_results(evaluated):
    checkpoint, out, argv = evaluated
    saved = json.loads((out / "config.json").read_text())
    assert saved["command"] == "prnet-eval " + " ".join(argv)
    assert saved["config"] == {"checkpoint": str(checkpoint), "data": argv[3], "out": str(out),
                               "batch_size": 64, "workers": 0,
                               "data_card": "data_cards/chid-default.md", "flips": False,
                               "average": []}


def test_the_card_says_when_the_pairs_are_cut_to_a_window(evaluated):
    from prnet.card import model_card
    from prnet.checkpoint import read_checkpoint
    checkpoint, out, _ = evaluated
    result, ckpt = json.loads((out / "metrics.json").read_text()), read_checkpoint(checkpoint)
    assert "window" not in model_card(result, ckpt, 1)
    ckpt["model_config"] = {**ckpt["model_config"], "crop": 128}
    assert "cut to a window of 128 x 128 map pixels around its objects" in model_card(result, ckpt, 1)


def test_the_shipped_models_card_gives_its_chain_with_the_cpu_preset():
    from prnet.card import model_card
    from prnet.cli import chain
    from prnet.shipped import shipped_checkpoint

    state = read_checkpoint(shipped_checkpoint())
    result = {**state["test_metrics"], "data": "chid-test.h5", "ece_bins": 10,
              "confusion": [[1, 0], [0, 1]], "breakdown": {}}
    run = "runs/cpu-deep"
    evaluate = (f"prnet-eval --checkpoint {run}/best.pt --data chid-test.h5 --out {run}/eval-test "
                "--data-card data_cards/chid-default.md")
    export = (f"prnet-export --checkpoint {run}/best.pt --metrics {run}/eval-test/metrics.json "
              "--card data_cards/prnet-cpu.md")
    steps = chain(state["train_config"], "chid-test.h5", evaluate, export)
    # without the data files here, the generate steps say that they assume the defaults
    assert [s.split("   # ")[0] for s in steps[:2]] == [
        "chid-generate --split train --out chid-train.h5",
        "chid-generate --split test --out chid-test.h5"]
    assert steps[2:] == [f"prnet-train --train chid-train.h5 --out {run} --preset cpu", evaluate,
                         export]
    card = model_card(result, state, 923_574, "data_cards/chid-default.md", export, steps)
    assert "```bash\n" + "\n".join(steps) + "\n```" in card
    assert "The training config is prnet-train's `cpu` preset (`prnet.config.PRESETS`)" in card
    assert card.index("## How to make it") < card.index("## Model details")
    assert f"Written by `{export}`" in card
    assert "## How to make it" not in model_card(result, state, 923_574)   # no chain given


def test_the_card_places_the_model_below_the_ceiling_at_its_input(tmp_path):
    from prnet.card import model_card
    from prnet.shipped import shipped_checkpoint

    state = read_checkpoint(shipped_checkpoint())    # window 160 at 128 px: the map at 179 px
    result = {**state["test_metrics"], "accuracy": 0.861, "data": "chid-test.h5",
              "ece_bins": 10, "confusion": [[1, 0], [0, 1]],
              "breakdown": {"separation_change": {k: {"n": 1, **dict.fromkeys(METRICS, 0.5)}
                                                  for k in ("[+0.20, +1.00]", "[-1.00, -0.20)")}}}
    rules = lambda a: {"segmentation": {"accuracy": a, "by_n": {"3": a}, "by_size": {}},  # noqa: E731
                       "depth components": {"accuracy": 0.7, "by_n": {"3": 0.7}, "by_size": {}}}
    ceiling = {"command": "python bench/label_ceiling.py --file chid-test.h5", "file": "chid-test.h5",
               "pairs": 100, "margin": 0.02, "cap_m": 0.02, "map_size": 224,
               "resolution_m": 0.0035, "noise_ceiling": 0.977,
               "png": str(tmp_path / "cards" / "ceiling.png"),
               "sides": [{"side": 224, "pixel_mm": 3.5, "rules": rules(0.925)},
                         {"side": 179, "pixel_mm": 4.38, "rules": rules(0.92)}]}
    card = model_card(result, state, 1, ceiling=ceiling, card_dir=tmp_path / "cards")
    assert "| 179 px | 4.38 mm | 92.0% | 70.0% | 92.0% |" in card
    assert ("there the segmentation reader gets 92.0% right, and the model's 86.1% on the test "
            "split is 5.9 points below it") in card
    assert "caps every reader at 97.7%" in card and "](ceiling.png)" in card
    assert card.index("## The label's ceiling") < card.index("## Limitations")
    # metrics.json keeps its keys sorted; the card's rows go by their bins' lower edges
    assert card.index("| [-1.00, -0.20) |") < card.index("| [+0.20, +1.00] |")
    assert "## The label's ceiling" not in model_card(result, state, 1)
