"""prnet-eval: a checkpoint's metrics on a CHID file, broken down, with plots.

Writes ``metrics.json`` (top-level accuracy, precision, recall, f1, roc_auc, confusion, and
breakdowns by number of objects, difficulty, object kind and change of the separation score),
``metrics.md``, PNGs of the confusion matrix, the ROC curve and a reliability diagram,
``MODEL_CARD.md`` (:mod:`prnet.card`) and ``config.json`` (the :class:`EvalConfig` and the
command line).
"""
from __future__ import annotations

import shlex
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from sklearn import metrics as skm
from torch.utils.data import DataLoader

from chid.config import field_default, to_dict
from chid.files import atomic_path, markdown_table, write_json, write_text
from prnet.checkpoint import default_device, load_model, read_checkpoint
from prnet.data import PairDataset
from prnet.model import DECISION_THRESHOLD
from prnet.train import evaluate


@dataclass(frozen=True)
class EvalConfig:
    """What prnet-eval evaluates, and how; written to the output folder's config.json."""

    checkpoint: str
    data: str                      # a CHID file, e.g. the test split
    out: str                       # folder for the results
    batch_size: int = 64
    workers: int = 2               # data loading processes
    data_card: str | None = None   # path or URL of the training data's card, for MODEL_CARD.md

    def __post_init__(self):
        if self.batch_size < 1 or self.workers < 0:
            raise ValueError(f"need batch size >= 1 and workers >= 0, got {self.batch_size} "
                             f"and {self.workers}")


def classification_metrics(probability: np.ndarray, label: np.ndarray) -> dict:
    """Accuracy, precision, recall, F1 (class 1 = separation), ROC-AUC and the confusion matrix."""
    pred = (probability >= DECISION_THRESHOLD).astype(int)
    p, r, f1, _ = skm.precision_recall_fscore_support(label, pred, average="binary", zero_division=0)
    auc = skm.roc_auc_score(label, probability) if len(np.unique(label)) == 2 else float("nan")
    return {"n": int(len(label)), "accuracy": float((pred == label).mean()), "precision": float(p),
            "recall": float(r), "f1": float(f1), "roc_auc": float(auc),
            "confusion": skm.confusion_matrix(label, pred, labels=[0, 1]).tolist()}


# Bins of the true change of the separation score, S after - S before: the label is 1 when it
# exceeds the margin (0.02 by default), so the bins next to it hold the hardest pairs.
CHANGE_BINS = (-1.0, -0.2, -0.06, -0.02, 0.01, 0.06, 0.2, 1.0)


def breakdowns(frame: pd.DataFrame) -> dict:
    """Metrics per number of objects, difficulty, object kind (a pair counts for each kind in
    it) and bin of the separation score's change (:data:`CHANGE_BINS`)."""
    change = (frame["separation_after"] - frame["separation_before"]).to_numpy()
    edges = CHANGE_BINS
    names = [f"[{lo:+.2f}, {hi:+.2f}{']' if hi == edges[-1] else ')'}"
             for lo, hi in zip(edges[:-1], edges[1:])]
    codes = np.searchsorted(edges[1:-1], change, side="right")   # dS = +1 falls in the last bin
    frame = frame.assign(separation_change=pd.Categorical.from_codes(codes, names))
    out = {}
    for name, column, df in (("num_objects", "scene_num_objects", frame),
                             ("difficulty", "difficulty", frame),
                             ("kind", "kinds", frame.explode("kinds")),
                             ("separation_change", "separation_change", frame)):
        out[name] = {str(k): {m: v for m, v in classification_metrics(g["probability"].to_numpy(),
                                                                       g["label"].to_numpy()).items()
                              if m != "confusion"}
                     for k, g in df.groupby(column, observed=True)}
    return out


def predict(model, path, batch_size: int, workers: int, device) -> pd.DataFrame:
    """The pair metadata of a CHID file with the model's P(separation) per pair."""
    import chid

    color = model.config.color
    pairs = chid.PushPairs(path, color=color)
    loader = DataLoader(PairDataset(pairs, color=color), batch_size=batch_size, num_workers=workers)
    frame = pairs.frame.copy()
    frame["probability"] = evaluate(model, loader, device)["probability"]
    return frame


def _save(fig, path: Path) -> None:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)


def _plots(frame: pd.DataFrame, result: dict, out: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from sklearn.calibration import calibration_curve

    y, p = frame["label"].to_numpy(), frame["probability"].to_numpy()
    cm = np.array(result["confusion"])
    fig, ax = plt.subplots(figsize=(4.2, 3.8))
    ax.imshow(cm, cmap="Blues")
    for (i, j), v in np.ndenumerate(cm):
        ax.text(j, i, f"{v}\n{v / max(cm[i].sum(), 1):.1%}", ha="center", va="center",
                color="white" if v > cm.max() / 2 else "black")
    ax.set(xticks=[0, 1], yticks=[0, 1], xticklabels=["aggregation", "separation"],
           yticklabels=["aggregation", "separation"], xlabel="predicted", ylabel="true",
           title=f"accuracy {result['accuracy']:.1%}")
    _save(fig, out / "confusion.png")

    fig, ax = plt.subplots(figsize=(4.2, 4))
    if len(np.unique(y)) == 2:
        fpr, tpr, _ = skm.roc_curve(y, p)
        ax.plot(fpr, tpr, label=f"ROC-AUC {result['roc_auc']:.3f}")
    ax.plot([0, 1], [0, 1], "k--", lw=0.8)
    ax.set(xlabel="false positive rate", ylabel="true positive rate", title="ROC")
    ax.legend(loc="lower right")
    _save(fig, out / "roc.png")

    fig, ax = plt.subplots(figsize=(4.2, 4))
    frac, mean_p = calibration_curve(y, p, n_bins=10, strategy="uniform")
    ax.plot(mean_p, frac, "o-", label="PR-Net")
    ax.plot([0, 1], [0, 1], "k--", lw=0.8, label="perfectly calibrated")
    ax.set(xlabel="predicted P(separation)", ylabel="observed share of separation",
           title="reliability", xlim=(0, 1), ylim=(0, 1))
    ax.legend(loc="upper left")
    _save(fig, out / "reliability.png")


def _strict_json(value):
    """``value`` with NaN (a metric undefined for one class, e.g. ROC-AUC) as None: JSON null."""
    if isinstance(value, dict):
        return {k: _strict_json(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_strict_json(v) for v in value]
    return None if isinstance(value, float) and np.isnan(value) else value


def _markdown(result: dict, checkpoint: str, data: str) -> str:
    lines = ["# PR-Net evaluation", "", f"- checkpoint: `{checkpoint}`", f"- data: `{data}`",
             f"- pairs: {result['n']}", ""]
    lines += markdown_table(["metric", "value"], [[k, f"{result[k]:.4f}"] for k in
                                                  ("accuracy", "precision", "recall", "f1", "roc_auc")])
    cm = result["confusion"]
    lines += ["", "Confusion (rows true, columns predicted; 0 = aggregation, 1 = separation):", ""]
    lines += markdown_table(["", 0, 1], [[0, *cm[0]], [1, *cm[1]]])
    for name, table in result["breakdown"].items():
        lines += ["", f"## By {name.replace('_', ' ')}", ""]
        lines += markdown_table([name, "pairs", "accuracy", "f1", "roc_auc"],
                                [[k, v["n"], f"{v['accuracy']:.3f}", f"{v['f1']:.3f}",
                                  f"{v['roc_auc']:.3f}"] for k, v in table.items()])
    return "\n".join(lines) + "\n"


def run(cfg: EvalConfig, device: torch.device | None = None, command: str | None = None) -> dict:
    """Evaluate; write metrics.json, metrics.md, the plots, MODEL_CARD.md and config.json (``cfg``
    and the ``command`` line) into ``cfg.out``."""
    from prnet.card import write_model_card

    device = device or default_device()
    model = load_model(cfg.checkpoint, device)
    frame = predict(model, cfg.data, cfg.batch_size, cfg.workers, device)
    result = classification_metrics(frame["probability"].to_numpy(), frame["label"].to_numpy())
    result["breakdown"] = breakdowns(frame)
    result["checkpoint"], result["data"] = str(cfg.checkpoint), str(cfg.data)
    state = read_checkpoint(cfg.checkpoint)
    result["train_config"] = state.get("train_config")
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "config.json", {"command": command, "config": to_dict(cfg)})
    write_json(out / "metrics.json", _strict_json(result))
    write_text(out / "metrics.md", _markdown(result, cfg.checkpoint, cfg.data))
    _plots(frame, result, out)
    write_model_card(out, result, state, sum(p.numel() for p in model.parameters()), cfg.data_card,
                     command)
    return result


def cli(argv=None) -> int:
    """prnet-eval. Exit status 2 for option values that make no sense, 1 for a checkpoint or data
    file that cannot be read (chid.cli's rule)."""
    from chid.cli import OneLineParser, fail, usage_error
    from chid.schema import open_pairs

    def default(name):
        return field_default(EvalConfig, name)

    prog = "prnet-eval"
    p = OneLineParser(prog=prog, description="Evaluate a PR-Net checkpoint on a CHID file.")
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", required=True, help="CHID file, e.g. the test split")
    p.add_argument("--out", required=True,
                   help="folder for metrics.json, metrics.md, PNGs, MODEL_CARD.md and config.json")
    p.add_argument("--batch-size", type=int, default=default("batch_size"),
                   help="default %(default)s")
    p.add_argument("--workers", type=int, default=default("workers"),
                   help="data loading processes (default %(default)s)")
    p.add_argument("--data-card", default=default("data_card"),
                   help="the training data's card (e.g. data_cards/chid-default.md), linked from "
                        "MODEL_CARD.md")
    args = p.parse_args(argv)
    try:
        cfg = EvalConfig(args.checkpoint, args.data, args.out, args.batch_size, args.workers,
                         args.data_card)
    except ValueError as e:
        return usage_error(prog, str(e))
    command = shlex.join([prog, *(sys.argv[1:] if argv is None else argv)])
    try:
        read_checkpoint(cfg.checkpoint)
        open_pairs(cfg.data).close()
        result = run(cfg, command=command)
    except (OSError, ValueError) as e:   # CheckpointError and SchemaError are ValueErrors
        return fail(prog, str(e))
    print(f"accuracy {result['accuracy']:.4f}, f1 {result['f1']:.4f}, roc_auc {result['roc_auc']:.4f} "
          f"on {result['n']} pairs; wrote {cfg.out}/metrics.json and MODEL_CARD.md")
    return 0


if __name__ == "__main__":
    sys.exit(cli())
