"""PR-Net model cards: Hugging Face model-card Markdown, written by prnet-eval next to
``metrics.json`` and by prnet-export beside the weights it ships.

:func:`model_card` turns the result of :func:`prnet.evaluate.run` (``metrics.json``) and the
checkpoint it evaluated into a card: YAML front matter with ``model-index`` metrics, the chain
of commands that makes the model (each reading what the one before it wrote), then model
details from the checkpoint's model config, the training data (with a link to its data card),
the training config, the test results with their breakdowns, and the limits. Every number comes
from ``metrics.json`` or the checkpoint; there are no timestamps.
"""
from __future__ import annotations

import json
import math
import os
import re

from chid.card import to_yaml
from chid.config import from_dict
from chid.files import markdown_table, write_text

METRICS = ("accuracy", "precision", "recall", "f1", "roc_auc", "ece", "reversal_agreement")
# The entries of prnet-eval's metrics.json that a model card reads.
CARD_FIELDS = ("data", "n", *METRICS, "reversal_pairs", "ece_bins", "confusion", "breakdown")


# The card's breakdowns in prnet.evaluate's order (metrics.json keeps its keys sorted), and
# their rows by the number they start with: objects, or a bin's lower edge.
BREAKDOWN_ORDER = ("num_objects", "difficulty", "kind", "separation_change",
                   "separation_change_size")


def _row_order(name: str) -> tuple:
    """Sort key of a breakdown row: numerically by the number it starts with ("3", "[-0.20,
    -0.06)"), after them the others by name."""
    match = re.match(r"\[?([+-]?\d+(?:\.\d+)?)", name)
    return (0, float(match.group(1)), name) if match else (1, 0.0, name)


def _defined(v) -> bool:
    """Whether a metric has a value: metrics.json writes an undefined one (NaN) as null."""
    return v is not None and not (isinstance(v, float) and math.isnan(v))


def _num(v) -> str:
    return f"{v:.4f}" if _defined(v) else "n/a"


def _cell(v) -> str:
    return json.dumps(v) if isinstance(v, (list, tuple, dict)) else str(v)


def _split(path) -> str | None:
    """The split attribute of the evaluated CHID file, if it is still there to read."""
    from chid.schema import SchemaError, open_pairs

    try:
        with open_pairs(path) as f:
            return str(f.attrs["split"])
    except SchemaError:
        return None


def preset_name(train_config: dict | None) -> str | None:
    """The prnet-train preset whose config ``train_config`` (a checkpoint's, as a dict) is, field
    by field apart from its files; None for any other config."""
    from prnet.config import TrainConfig, nearest_preset

    try:
        name, differences = nearest_preset(from_dict(TrainConfig, train_config))
    except (TypeError, ValueError):       # no config, or one of another version
        return None
    return None if differences else name


def _chain(chain: list[str] | None, train_config: dict | None) -> list[str]:
    """The card's section on how the model is made; none without a ``chain``."""
    if not chain:
        return []
    L = ["## How to make it", "", "Each command reads what the one before it wrote:", "",
         "```bash", *chain, "```", ""]
    name = preset_name(train_config)
    if name:
        L += [f"The training config is prnet-train's `{name}` preset (`prnet.config.PRESETS`), "
              "field by field.", ""]
    return L


def model_card(result: dict, checkpoint: dict, parameters: int, data_card: str | None = None,
               command: str | None = None, chain: list[str] | None = None,
               ceiling: dict | None = None, card_dir: str | os.PathLike = ".") -> str:
    """The Markdown model card of an evaluated checkpoint.

    ``result``: the dict :func:`prnet.evaluate.run` writes to ``metrics.json``; ``checkpoint``: the
    checkpoint dict (``model_config``, ``train_config``, ``epoch``, ``history`` ...);
    ``parameters``: the model's parameter count; ``data_card``: path or URL of the training data's
    card; ``command``: the command that made the card; ``chain``: the command lines that make
    the model, from the data on, each reading what the one before it wrote
    (:func:`prnet.cli.chain`); ``ceiling``: the label's ceiling summary
    (:func:`prnet.ceiling.read_summary`) for its section, whose figure is linked relative to
    ``card_dir``, the card's folder.
    """
    mc = checkpoint["model_config"]
    tc = checkpoint.get("train_config") or {}
    data = os.path.basename(str(result["data"]))
    split = _split(result["data"]) or data
    name = f"PR-Net ({mc.get('backbone')}, {mc.get('fusion')} fusion, {mc.get('input_size')} px)"
    front = {
        "library_name": "pytorch",
        "license": "mit",
        "pipeline_tag": "image-classification",
        "tags": ["robotics", "pushing", "reward-model", "pr-net", "chid", "depth"],
        "datasets": ["chid"],
        "model-index": [{"name": name, "results": [{
            "task": {"type": "image-classification",
                     "name": "push outcome: separation (1) vs aggregation (0)"},
            "dataset": {"type": "chid", "name": f"CHID {data}", "split": split},
            "metrics": [{"type": m, "value": result[m], "name": m.replace("_", "-")}
                        for m in METRICS if _defined(result[m])],
        }]}],
    }
    cm = result["confusion"]
    L = ["---", to_yaml(front), "---", "", f"# {name}", "",
         "The pushing reward network of Ni et al. (*Collaborative Pushing and Grasping of Tightly "
         "Stacked Objects via Deep Reinforcement Learning*): given the depth-state-maps before and "
         "after a push, P(separation). The push reward is +0.5 for separation, -0.5 otherwise "
         "(`prnet.PushReward`).", "",
         f"On `{data}` ({result['n']} pairs): accuracy {_num(result['accuracy'])}, F1 "
         f"{_num(result['f1'])}, ROC-AUC {_num(result['roc_auc'])}, ECE {_num(result['ece'])}, "
         f"time-reversal agreement {_num(result['reversal_agreement'])}.", ""]
    L += _chain(chain, checkpoint.get("train_config"))
    L += ["## Model details", ""]
    L += markdown_table(["setting", "value"],
                        [[k, _cell(v)] for k, v in mc.items()] + [["parameters", parameters]])
    channels = mc.get("input_channels", 3)
    L += ["", f"Input: heights in m, clip(h / {mc.get('height_range_m')} m, 0, 1) in {channels} "
          f"channel{'s' if channels != 1 else ''} per map, standardised with the mean and std "
          f"above{' (their first values)' if channels == 1 else ''} (`prnet.prepare`). Output: "
          f"2 logits, class 1 = separation."]
    if mc.get("crop"):
        L += ["", f"Each pair is first cut to a window of {mc['crop']} x {mc['crop']} map pixels "
              "around its objects in either map, the same for both maps, then resized to "
              f"{mc.get('input_size')} px (`prnet.model.object_windows`); objects beyond the "
              "window are cut at its edges."]
    if mc.get("dense_head"):
        L += ["", "Trained with a dense head: during training, a small head on the trunk's "
              "stride-4 features also regressed each map's object occupancy and per-object "
              "clearance (from CHID's segmentation maps and clearances; `dense_weight` below). "
              "The logits, and so the reward, do not use it."]
    L += ["", "## Training data", "",
          f"- training file: `{tc.get('train', 'unknown')}`"
          + (f", validation file `{tc['val']}`" if tc.get("val") else
             f", validation cut from it by scene ({tc.get('val_fraction')} of the scenes)"),
          f"- data card: {f'[{data_card}]({data_card})' if data_card else 'not given (prnet-eval --data-card)'}",
          "", "## Training", ""]
    history = checkpoint.get("history") or []
    rows = [[k, _cell(v)] for k, v in tc.items() if k != "model"]
    L += markdown_table(["setting", "value"], rows) if rows else ["(the checkpoint holds no training config)"]
    if history:
        last = history[-1]
        L += ["", f"Checkpoint after epoch {checkpoint.get('epoch')}: train loss "
              f"{_num(last.get('train_loss'))}, train accuracy {_num(last.get('train_acc'))}, "
              f"validation accuracy {_num(last.get('val_acc'))}."]
    L += ["", "## Evaluation", "", f"`{data}`, {result['n']} pairs.", ""]
    L += markdown_table(["metric", "value"], [[m, _num(result[m])] for m in METRICS])
    L += ["", "As a reward: `ece` is the expected calibration error of P(separation) in "
          f"{result['ece_bins']} equal-width bins (sum over bins of the bin's share of pairs "
          "times |share of label 1 - mean P| in it); `reversal_agreement` is the share of the "
          f"{result['reversal_pairs']} label-1 pairs whose reversed pair (after, before), "
          "aggregation by the label rule, is predicted 0 (`prnet/evaluate.py`)."]
    L += ["", "Confusion (rows true, columns predicted; 0 = aggregation, 1 = separation):", ""]
    L += markdown_table(["", "0", "1"], [["0", cm[0][0], cm[0][1]], ["1", cm[1][0], cm[1][1]]])
    breakdown = result["breakdown"]
    for key in sorted(breakdown, key=lambda k: (BREAKDOWN_ORDER + (k,)).index(k)):
        table = breakdown[key]
        L += ["", f"### By {key.replace('_', ' ')}", ""]
        L += markdown_table([key, "pairs", *METRICS],
                            [[k, table[k]["n"], *(_num(table[k][m]) for m in METRICS)]
                             for k in sorted(table, key=_row_order)])
    if ceiling is not None:
        from prnet.ceiling import card_section
        L += [""] + card_section(ceiling, mc, result["accuracy"], card_dir)[:-1]
    L += ["", "## Limitations", "",
          "- Simulation only: trained and tested on PyBullet renderings of collision geometry; "
          "real depth cameras add noise, holes and calibration error that it has not seen.",
          "- Procedural meshes: the objects are procedural stand-ins for household items; the "
          "test split's kinds are unseen in training, but all come from the same generator.",
          "- The label is CHID's: separation means the mean finger clearance between objects rose "
          "by more than the margin without an object leaving the table (see the data card); it is "
          "not a grasp-success predictor.",
          "- Breakdown rows with few pairs have wide uncertainty; n is given per row.", ""]
    L += ["## How this card was made", "",
          (f"Written by `{command}`" if command else "Written by `prnet.card.model_card`")
          + ". Every number comes from `metrics.json` and the checkpoint.", ""]
    return "\n".join(L)


def write_model_card(path: str | os.PathLike, result: dict, checkpoint: dict, parameters: int,
                     data_card: str | None = None, command: str | None = None,
                     chain: list[str] | None = None, ceiling: dict | None = None) -> str:
    """Write the :func:`model_card` to ``path`` atomically; return the path."""
    path = os.fspath(path)
    write_text(path, model_card(result, checkpoint, parameters, data_card, command, chain,
                                ceiling, os.path.dirname(os.path.abspath(path))))
    return path
