"""prnet-eval: a checkpoint's metrics on a CHID file, broken down, with plots.

Writes ``metrics.json`` (top-level accuracy, precision, recall, f1, roc_auc, ece, confusion, the
time-reversal agreement, and breakdowns by number of objects, difficulty, object kind, change
of the separation score dS and its size |dS|; for a model with the dS head, ``delta``: the
error of its predicted dS, :func:`delta_metrics`),
``metrics.md``, PNGs of the confusion matrix, the ROC curve and a reliability diagram,
``MODEL_CARD.md`` (:mod:`prnet.card`) and ``config.json`` (the
:class:`prnet.config.EvalConfig` and the command line). The command is :func:`prnet.cli.eval_main`.
The files are written into a folder beside the output and moved into it together once all are
written (:func:`staged`): an evaluation that fails (a full disk) or is interrupted leaves the
output folder as it was.

Two metrics judge PR-Net as a reward rather than as a classifier:

* ``ece``, the expected calibration error of P(separation): the pairs are put into
  :data:`ECE_BINS` = 10 equal-width bins of P (bin b holds b/10 <= P < (b+1)/10, the last one
  also P = 1), and ECE = sum_b n_b / N * |share of label 1 in b - mean P in b| (Naeini et al.
  2015; the binary form on P(class 1), the quantity the reliability diagram plots).
* ``reversal_agreement``: every pair is also scored reversed, as (after, before). Undoing a
  separating push lowers S by more than the margin, so by the label rule the reversed pair of
  every label-1 pair is aggregation (0). The agreement is the share of label-1 pairs whose
  reversed pair is predicted 0 (``reversal_pairs`` of them). Label-0 pairs do not count: their
  reversal is not determined by their label (a push that changed nothing is aggregation both
  ways round, an aggregating one is separation reversed).
"""
from __future__ import annotations

import contextlib
import glob
import os
import shutil
from pathlib import Path
from typing import Iterator

import numpy as np
import pandas as pd
import torch
from sklearn import metrics as skm

from chid.config import to_dict
from chid.files import atomic_path, markdown_table, write_json, write_text
from chid.metadata import separation_change
from prnet.checkpoint import default_device, load_model, read_checkpoint
from prnet.config import EvalConfig
from prnet.data import ThreadedBatches
from prnet.model import DECISION_THRESHOLD
from prnet.train import forward, forward_heads


ECE_BINS = 10    # equal-width bins of P(separation) for the calibration error and its diagram


def expected_calibration_error(probability: np.ndarray, label: np.ndarray,
                               bins: int = ECE_BINS) -> float:
    """ECE of P(separation) in ``bins`` equal-width bins (module docstring); NaN for no pairs."""
    p, y = np.asarray(probability, float), np.asarray(label, float)
    if p.size == 0:
        return float("nan")
    b = np.minimum((p * bins).astype(int), bins - 1)
    n = np.bincount(b, minlength=bins)
    gap = np.abs(np.bincount(b, y, bins) - np.bincount(b, p, bins))   # per bin: n_b * |share - mean P|
    return float(gap.sum() / n.sum())


def reversal_agreement(reversed_probability: np.ndarray, label: np.ndarray) -> tuple[float, int]:
    """(share of label-1 pairs whose reversed pair (after, before) is predicted 0, their count);
    NaN when there are none (module docstring)."""
    separated = np.asarray(label) == 1
    if not separated.any():
        return float("nan"), 0
    agree = np.asarray(reversed_probability)[separated] < DECISION_THRESHOLD
    return float(agree.mean()), int(separated.sum())


def classification_metrics(probability: np.ndarray, label: np.ndarray) -> dict:
    """Accuracy, precision, recall, F1 (class 1 = separation), ROC-AUC, ECE and the confusion
    matrix."""
    pred = (probability >= DECISION_THRESHOLD).astype(int)
    p, r, f1, _ = skm.precision_recall_fscore_support(label, pred, average="binary", zero_division=0)
    auc = skm.roc_auc_score(label, probability) if len(np.unique(label)) == 2 else float("nan")
    return {"n": int(len(label)), "accuracy": float((pred == label).mean()), "precision": float(p),
            "recall": float(r), "f1": float(f1), "roc_auc": float(auc),
            "ece": expected_calibration_error(probability, label),
            "confusion": skm.confusion_matrix(label, pred, labels=[0, 1]).tolist()}


def reward_metrics(frame: pd.DataFrame) -> dict:
    """:func:`classification_metrics` of ``frame``'s probability and label columns, with the
    reversal agreement of its ``probability_reversed`` column."""
    label = frame["label"].to_numpy()
    out = classification_metrics(frame["probability"].to_numpy(), label)
    out["reversal_agreement"], out["reversal_pairs"] = reversal_agreement(
        frame["probability_reversed"].to_numpy(), label)
    return out


# Bins of the true change of the separation score, S after - S before: the label is 1 when it
# exceeds the margin (0.02 by default), so the bins next to it hold the hardest pairs.
CHANGE_BINS = (-1.0, -0.2, -0.06, -0.02, 0.01, 0.06, 0.2, 1.0)
# Bands of its size |dS|, either sign together: how far a pair's push moved the score at all.
# Below 0.02, the margin, no pair is a separation; the bands above it grade how plainly the maps
# show the change (docs/prnet.md, "Where the errors are").
SIZE_BINS = (0.0, 0.01, 0.02, 0.06, 0.2, 1.0)


def binned(values: np.ndarray, edges: tuple[float, ...], sign: bool) -> pd.Categorical:
    """``values`` as the bins [edges[i], edges[i + 1]) they fall in, the last bin closed; each bin
    named like "[+0.01, +0.06)" (with ``sign``) or "[0.01, 0.06)"."""
    fmt = "+.2f" if sign else ".2f"
    names = [f"[{lo:{fmt}}, {hi:{fmt}}{']' if hi == edges[-1] else ')'}"
             for lo, hi in zip(edges[:-1], edges[1:])]
    codes = np.searchsorted(edges[1:-1], values, side="right")   # the top edge in the last bin
    return pd.Categorical.from_codes(codes, names)


def breakdowns(frame: pd.DataFrame) -> dict:
    """:func:`reward_metrics` per number of objects, difficulty, object kind (a pair counts for
    each kind in it), bin of the separation score's change dS (:data:`CHANGE_BINS`) and band of
    its size |dS| (:data:`SIZE_BINS`)."""
    change = (frame["separation_after"] - frame["separation_before"]).to_numpy()
    frame = frame.assign(separation_change=binned(change, CHANGE_BINS, sign=True),
                         separation_change_size=binned(np.abs(change), SIZE_BINS, sign=False))
    out = {}
    for name, column, df in (("num_objects", "scene_num_objects", frame),
                             ("difficulty", "difficulty", frame),
                             ("kind", "kinds", frame.explode("kinds")),
                             ("separation_change", "separation_change", frame),
                             ("separation_change_size", "separation_change_size", frame)):
        out[name] = {str(k): {m: v for m, v in reward_metrics(g).items() if m != "confusion"}
                     for k, g in df.groupby(column, observed=True)}
    return out


def delta_metrics(predicted: np.ndarray, true: np.ndarray) -> dict:
    """How well a dS head predicts the change of the separation score S_after - S_before:
    ``n``, mean absolute error ``mae``, root mean squared error ``rmse``, Pearson's ``pearson``
    and Spearman's ``spearman`` correlation (NaN where a side is constant), and ``sign_accuracy``,
    the share of pairs whose predicted dS lies on the true one's side of 0 (a pair with dS = 0
    counts as right when its prediction is at most 0)."""
    p, t = np.asarray(predicted, float), np.asarray(true, float)
    if p.size == 0:
        return {"n": 0, **dict.fromkeys(("mae", "rmse", "pearson", "spearman",
                                          "sign_accuracy"), float("nan"))}
    varies = p.std() > 0 and t.std() > 0

    def correlation(x, y) -> float:
        return float(np.corrcoef(x, y)[0, 1]) if varies else float("nan")

    ranks = [pd.Series(x).rank().to_numpy() for x in (p, t)]     # ties: their mean rank
    return {"n": int(p.size), "mae": float(np.abs(p - t).mean()),
            "rmse": float(np.sqrt(((p - t) ** 2).mean())), "pearson": correlation(p, t),
            "spearman": correlation(*ranks), "sign_accuracy": float(((p > 0) == (t > 0)).mean())}


@torch.inference_mode()
def scores(model, loader, device, scorer=None) -> dict[str, np.ndarray]:
    """Per pair of ``loader``: P(separation) as (before, after) (``probability``) and reversed
    as (after, before) (``probability_reversed``, one extra forward pass per batch, on the maps
    already loaded), and, for a model with the dS head, its predicted dS (``delta``, of the pair
    as (before, after)). ``scorer``: a :class:`prnet.reward.PushReward` that scores instead of
    ``model`` (its flips, its averaged checkpoints; ``delta`` where one of them has the head)."""
    model.eval()
    out = {"probability": [], "probability_reversed": [], "delta": []}
    for before, after, *_ in loader:
        for key, (a, b) in (("probability", (before, after)),
                            ("probability_reversed", (after, before))):
            delta = None
            if scorer is not None:
                p, delta = scorer.score_maps(a, b)
            elif model.config.delta_head:
                logits, _, delta = forward_heads(model, a, b, device)
                p = torch.softmax(logits.float(), 1)[:, 1]
            else:
                p = torch.softmax(forward(model, a, b, device).float(), 1)[:, 1]
            out[key].append(p.cpu())
            if key == "probability" and delta is not None:
                out["delta"].append(delta.float().cpu())
    return {k: torch.cat(v).numpy() for k, v in out.items() if v}


def probabilities(model, loader, device, scorer=None) -> tuple[np.ndarray, np.ndarray]:
    """P(separation) of every pair of ``loader`` as (before, after) and reversed as (after,
    before) (:func:`scores`)."""
    out = scores(model, loader, device, scorer)
    return out["probability"], out["probability_reversed"]


def predict(model, path, batch_size: int, workers: int, device, scorer=None) -> pd.DataFrame:
    """The pair metadata of a CHID file with the model's P(separation) per pair, forward
    (``probability``) and reversed (``probability_reversed``), and its predicted dS
    (``delta_predicted``) where it has the dS head; ``scorer`` as :func:`scores`."""
    import chid

    color = model.config.color or (scorer is not None and
                                   any(m.config.color for m in scorer.models))
    pairs = chid.PushPairs(path, color=color)
    loader = ThreadedBatches(pairs, batch_size, workers, color=color)
    frame = pairs.frame.copy()
    out = scores(model, loader, device, scorer)
    frame["probability"] = out["probability"]
    frame["probability_reversed"] = out["probability_reversed"]
    if "delta" in out:
        frame["delta_predicted"] = out["delta"]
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
    frac, mean_p = calibration_curve(y, p, n_bins=ECE_BINS, strategy="uniform")
    ax.plot(mean_p, frac, "o-", label="PR-Net")
    ax.plot([0, 1], [0, 1], "k--", lw=0.8, label="perfectly calibrated")
    ax.set(xlabel="predicted P(separation)", ylabel="observed share of separation",
           title=f"reliability (ECE {result['ece']:.3f})", xlim=(0, 1), ylim=(0, 1))
    ax.legend(loc="upper left")
    _save(fig, out / "reliability.png")


def _strict_json(value):
    """``value`` with NaN (a metric undefined for one class, e.g. ROC-AUC) as None: JSON null."""
    if isinstance(value, dict):
        return {k: _strict_json(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_strict_json(v) for v in value]
    return None if isinstance(value, float) and np.isnan(value) else value


# The metrics of metrics.md's tables, in order (prnet.card lists the card's).
REPORTED = ("accuracy", "precision", "recall", "f1", "roc_auc", "ece", "reversal_agreement")
BREAKDOWN_COLUMNS = ("accuracy", "f1", "roc_auc", "ece", "reversal_agreement")


def metric_text(value, digits: int = 4) -> str:
    """A metric as text; an undefined one (NaN or None) as n/a."""
    return "n/a" if value is None or np.isnan(value) else f"{value:.{digits}f}"


def _markdown(result: dict, checkpoint: str, data: str) -> str:
    lines = ["# PR-Net evaluation", "", f"- checkpoint: `{checkpoint}`", f"- data: `{data}`",
             f"- pairs: {result['n']}", ""]
    lines += markdown_table(["metric", "value"], [[k, metric_text(result[k])] for k in REPORTED])
    lines += ["", f"ECE: {ECE_BINS} equal-width bins of P(separation). Reversal agreement: the "
              f"share of the {result['reversal_pairs']} label-1 pairs whose reversed pair (after, "
              f"before) is predicted aggregation."]
    cm = result["confusion"]
    lines += ["", "Confusion (rows true, columns predicted; 0 = aggregation, 1 = separation):", ""]
    lines += markdown_table(["", 0, 1], [[0, *cm[0]], [1, *cm[1]]])
    if "delta" in result:
        d = result["delta"]
        lines += ["", "## The dS head", "", f"Predicted against true S after - S before on "
                  f"{d['n']} pairs:", ""]
        lines += markdown_table(["metric", "value"], [[k, metric_text(d[k])] for k in
                                                      ("mae", "rmse", "pearson", "spearman",
                                                       "sign_accuracy")])
    for name, table in result["breakdown"].items():
        lines += ["", f"## By {name.replace('_', ' ')}", ""]
        lines += markdown_table([name, "pairs", *BREAKDOWN_COLUMNS],
                                [[k, v["n"], *(metric_text(v[m], 3) for m in BREAKDOWN_COLUMNS)]
                                 for k, v in table.items()])
    return "\n".join(lines) + "\n"


@contextlib.contextmanager
def staged(out: Path) -> Iterator[Path]:
    """Yield a new folder beside ``out`` (``.NAME.PID.tmp``) to write the results into; when the
    block succeeds, move its files into ``out`` (made if need be), over those of an earlier
    evaluation; when it raises, remove it, leaving ``out`` as it was. The folders that a killed
    evaluation of ``out`` left are removed first: the caller holds the lock of ``out``
    (prnet-eval takes :func:`chid.files.run_lock`)."""
    for stale in glob.glob(glob.escape(str(out.with_name(f".{out.name}."))) + "*.tmp"):
        shutil.rmtree(stale, ignore_errors=True)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    tmp.mkdir(parents=True)
    try:
        yield tmp
        out.mkdir(exist_ok=True)
        for path in sorted(tmp.iterdir()):
            os.replace(path, out / path.name)
    except OSError as e:       # a full disk: named by the file in out, not by its staged copy
        if e.filename is not None and Path(e.filename).parent == tmp:
            raise OSError(e.errno, e.strerror, os.fspath(out / Path(e.filename).name)) from e
        raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def run(cfg: EvalConfig, device: torch.device | None = None, command: str | None = None,
        chain: list[str] | None = None) -> dict:
    """Evaluate; write metrics.json, metrics.md, the plots, MODEL_CARD.md and config.json (``cfg``
    and the ``command`` line) into ``cfg.out``. ``chain``: the commands that make the model, for
    the card (:func:`prnet.card.model_card`). The files appear in ``cfg.out`` all together, or,
    when it fails, none of them (:func:`staged`)."""
    from prnet.card import write_model_card

    device = device or default_device()
    model = load_model(cfg.checkpoint, device)
    scorer = None
    if cfg.flips or cfg.average:
        from prnet.reward import PushReward
        scorer = PushReward([cfg.checkpoint, *cfg.average], device, flips=cfg.flips)
    frame = predict(model, cfg.data, cfg.batch_size, cfg.workers, device, scorer)
    result = reward_metrics(frame)
    result["ece_bins"] = ECE_BINS
    result["breakdown"] = breakdowns(frame)
    if "delta_predicted" in frame:
        result["delta"] = delta_metrics(frame["delta_predicted"].to_numpy(),
                                        separation_change(frame))
    result["checkpoint"], result["data"] = str(cfg.checkpoint), str(cfg.data)
    result["scoring"] = {"flips": cfg.flips, "average": list(cfg.average)}
    state = read_checkpoint(cfg.checkpoint)
    result["train_config"] = state.get("train_config")
    with staged(Path(cfg.out)) as out:
        write_json(out / "config.json", {"command": command, "config": to_dict(cfg)})
        write_json(out / "metrics.json", _strict_json(result))
        write_text(out / "metrics.md", _markdown(result, cfg.checkpoint, cfg.data))
        _plots(frame, result, out)
        write_model_card(out / "MODEL_CARD.md", result, state,
                         sum(p.numel() for p in model.parameters()), cfg.data_card, command, chain)
    return result
