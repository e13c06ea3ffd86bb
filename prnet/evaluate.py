"""prnet-eval: a checkpoint's metrics on a CHID file, broken down, with plots.

Writes ``metrics.json`` (top-level accuracy, precision, recall, f1, roc_auc, confusion, and
breakdowns by number of objects, difficulty, object kind and change of the separation score),
``metrics.md``, PNGs of the
confusion matrix, the ROC curve and a reliability diagram, and ``MODEL_CARD.md``
(:mod:`prnet.card`).
"""
from __future__ import annotations

import json
import os
import shlex
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from sklearn import metrics as skm
from torch.utils.data import DataLoader

from prnet.checkpoint import CheckpointError, load_model, read_checkpoint


def classification_metrics(probability: np.ndarray, label: np.ndarray) -> dict:
    """Accuracy, precision, recall, F1 (class 1 = separation), ROC-AUC and the confusion matrix."""
    pred = (probability >= 0.5).astype(int)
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
    from prnet.train import _Pairs, evaluate

    pairs = chid.PushPairs(path)
    loader = DataLoader(_Pairs(pairs), batch_size=batch_size, num_workers=workers)
    frame = pairs.frame.copy()
    frame["probability"] = evaluate(model, loader, device)["probability"]
    return frame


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
    fig.tight_layout()
    fig.savefig(out / "confusion.png", dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(4.2, 4))
    if len(np.unique(y)) == 2:
        fpr, tpr, _ = skm.roc_curve(y, p)
        ax.plot(fpr, tpr, label=f"ROC-AUC {result['roc_auc']:.3f}")
    ax.plot([0, 1], [0, 1], "k--", lw=0.8)
    ax.set(xlabel="false positive rate", ylabel="true positive rate", title="ROC")
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(out / "roc.png", dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(4.2, 4))
    frac, mean_p = calibration_curve(y, p, n_bins=10, strategy="uniform")
    ax.plot(mean_p, frac, "o-", label="PR-Net")
    ax.plot([0, 1], [0, 1], "k--", lw=0.8, label="perfectly calibrated")
    ax.set(xlabel="predicted P(separation)", ylabel="observed share of separation",
           title="reliability", xlim=(0, 1), ylim=(0, 1))
    ax.legend(loc="upper left")
    fig.tight_layout()
    fig.savefig(out / "reliability.png", dpi=110)
    plt.close(fig)


def _strict_json(value):
    """``value`` with NaN (a metric undefined for one class, e.g. ROC-AUC) as None: JSON null."""
    if isinstance(value, dict):
        return {k: _strict_json(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_strict_json(v) for v in value]
    return None if isinstance(value, float) and np.isnan(value) else value


def _markdown(result: dict, checkpoint: str, data: str) -> str:
    lines = [f"# PR-Net evaluation", "", f"- checkpoint: `{checkpoint}`", f"- data: `{data}`",
             f"- pairs: {result['n']}", "",
             "| metric | value |", "|---|---|"]
    lines += [f"| {k} | {result[k]:.4f} |" for k in ("accuracy", "precision", "recall", "f1", "roc_auc")]
    cm = result["confusion"]
    lines += ["", "Confusion (rows true, columns predicted; 0 = aggregation, 1 = separation):", "",
              "| | 0 | 1 |", "|---|---|---|", f"| 0 | {cm[0][0]} | {cm[0][1]} |",
              f"| 1 | {cm[1][0]} | {cm[1][1]} |"]
    for name, table in result["breakdown"].items():
        lines += ["", f"## By {name.replace('_', ' ')}", "",
                  f"| {name} | pairs | accuracy | f1 | roc_auc |", "|---|---|---|---|---|"]
        lines += [f"| {k} | {v['n']} | {v['accuracy']:.3f} | {v['f1']:.3f} | {v['roc_auc']:.3f} |"
                  for k, v in table.items()]
    return "\n".join(lines) + "\n"


def run(checkpoint: str, data: str, out: str, batch_size: int = 64, workers: int = 2,
        device: torch.device | None = None, data_card: str | None = None,
        command: str | None = None) -> dict:
    """Evaluate; write metrics.json, metrics.md, the plots and MODEL_CARD.md into ``out``.

    ``data_card``: path or URL of the training data's card, linked from the model card.
    """
    from prnet.card import write_model_card

    device = device or torch.device("cuda" if torch.cuda.is_available() else "cpu")
    model = load_model(checkpoint, device)
    frame = predict(model, data, batch_size, workers, device)
    result = classification_metrics(frame["probability"].to_numpy(), frame["label"].to_numpy())
    result["breakdown"] = breakdowns(frame)
    result["checkpoint"], result["data"] = str(checkpoint), str(data)
    state = read_checkpoint(checkpoint)
    result["train_config"] = state.get("train_config")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / "metrics.json.tmp"
    tmp.write_text(json.dumps(_strict_json(result), indent=2))
    os.replace(tmp, out / "metrics.json")
    (out / "metrics.md").write_text(_markdown(result, checkpoint, data))
    _plots(frame, result, out)
    write_model_card(out, result, state, sum(p.numel() for p in model.parameters()), data_card,
                     command)
    return result


def cli(argv=None) -> int:
    from chid.cli import OneLineParser
    from chid.schema import SchemaError, open_pairs

    p = OneLineParser(prog="prnet-eval", description="Evaluate a PR-Net checkpoint on a CHID file.")
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", required=True, help="CHID file, e.g. the test split")
    p.add_argument("--out", required=True, help="folder for metrics.json, metrics.md and PNGs")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--data-card", default=None,
                   help="the training data's card (e.g. data_cards/chid-default.md), linked from "
                        "MODEL_CARD.md")
    args = p.parse_args(argv)
    command = shlex.join(["prnet-eval", *(sys.argv[1:] if argv is None else argv)])
    try:
        read_checkpoint(args.checkpoint)
        open_pairs(args.data).close()
        result = run(args.checkpoint, args.data, args.out, args.batch_size, args.workers,
                     data_card=args.data_card, command=command)
    except (CheckpointError, SchemaError, ValueError) as e:
        print(f"prnet-eval: error: {e}", file=sys.stderr)
        return 1
    print(f"accuracy {result['accuracy']:.4f}, f1 {result['f1']:.4f}, roc_auc {result['roc_auc']:.4f} "
          f"on {result['n']} pairs; wrote {args.out}/metrics.json and MODEL_CARD.md")
    return 0


if __name__ == "__main__":
    sys.exit(cli())
