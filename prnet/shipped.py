"""The PR-Net weights that ship with the package, how they are made, and their self-check.

``prnet.PushReward()`` with no checkpoint loads :func:`shipped_checkpoint`, and the policy's
``prnet`` push reward defaults to it (docs/prnet.md "The shipped model"). The file is a PR-Net
checkpoint (:mod:`prnet.checkpoint`, read with weights-only loading) cut down to what inference
needs: the model config and weights, the training config and history, the test metrics, and a
self-check: the model's P(separation) on a small CHID file that :data:`CHECK_DATA` regenerates
exactly (generation is deterministic for a seed and config), so a fresh install can confirm that
it computes what the shipped model computed when it was exported.

Made by the chain of commands at the top of its model card, data_cards/prnet-cpu.md, whose
training step is ``prnet-train --preset cpu`` (:data:`prnet.config.PRESETS`); the last step,
``prnet-export`` (:func:`prnet.cli.export_main`), calls :func:`export` and
:func:`write_card`.
"""
from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

import numpy as np

from chid.config import GenerateConfig, from_dict, to_dict
from prnet.checkpoint import CheckpointError, load_model, read_checkpoint, save_checkpoint
from prnet.model import DECISION_THRESHOLD

SHIPPED_NAME = "prnet-cpu.pt"        # in prnet/weights/
# The self-check's file: 24 training-split pairs in 3 shards, seed 3 (the test suite's small file).
CHECK_DATA = GenerateConfig.for_split("train", pairs=24, shard_size=8, seed=3)
# Entries of a training checkpoint that the shipped file keeps (no optimizer, no RNG states).
KEPT = ("train_config", "epoch", "history", "val_acc")
# The test metrics that the shipped file records (from prnet-eval's metrics.json).
TEST_METRICS = ("n", "accuracy", "precision", "recall", "f1", "roc_auc", "ece",
                "reversal_agreement", "reversal_pairs")


def package_path() -> Path:
    """Where this install keeps the shipped weights, whether or not they are there: prnet-export's
    default ``--out``."""
    return Path(str(resources.files("prnet") / "weights" / SHIPPED_NAME))


def shipped_checkpoint() -> Path:
    """Path of the shipped weights; :class:`CheckpointError` when this install has none."""
    path = package_path()
    if not path.is_file():
        raise CheckpointError(f"{path}: the shipped PR-Net weights are missing from this install; "
                              f"pass a checkpoint from prnet-train instead")
    return path


def check_probabilities(model, data: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """(P(separation), label == 1) of every pair of the CHID file ``data`` under ``model`` (a
    :class:`prnet.model.PRNet`, e.g. from :func:`prnet.checkpoint.load_model`), in file order."""
    from prnet.evaluate import predict

    device = next(model.parameters()).device
    frame = predict(model, data, batch_size=64, workers=0, device=device)
    return frame["probability"].to_numpy(), frame["label"].to_numpy() == 1


def make_check_file(folder: str | os.PathLike) -> Path:
    """Generate the self-check's CHID file (:data:`CHECK_DATA`) into ``folder``."""
    from chid.generate import generate

    path = Path(folder) / "check.h5"
    generate(CHECK_DATA, path, workers=1, progress=False)
    return path


def export(checkpoint: str | os.PathLike, out: str | os.PathLike, metrics: dict,
           check_file: str | os.PathLike) -> dict:
    """Write the shipped file ``out`` from a ``prnet-train`` checkpoint, its prnet-eval
    ``metrics`` (the metrics.json dict) and the self-check file; returns the check entry."""
    state = read_checkpoint(checkpoint)
    model = load_model(checkpoint)
    p, labels = check_probabilities(model, check_file)
    check = {"data": to_dict(CHECK_DATA), "probability": [round(float(v), 6) for v in p],
             "accuracy": float(np.mean((p >= DECISION_THRESHOLD) == labels))}
    save_checkpoint(out, model, **{k: state[k] for k in KEPT if k in state},
                    test_metrics={k: metrics[k] for k in TEST_METRICS if k in metrics},
                    test_data=os.path.basename(str(metrics.get("data", ""))), check=check)
    return check


def recorded_check(path: str | os.PathLike | None = None) -> tuple[GenerateConfig, np.ndarray, float]:
    """The self-check of a shipped file (default: this install's): (the file's generator config,
    the recorded P(separation) per pair, the recorded accuracy)."""
    check = read_checkpoint(path or shipped_checkpoint())["check"]
    return (from_dict(GenerateConfig, check["data"]), np.asarray(check["probability"]),
            float(check["accuracy"]))


def write_card(shipped: str | os.PathLike, card: str | os.PathLike, metrics: dict,
               data_card: str | None = None, command: str | None = None,
               chain: list[str] | None = None, ceiling: dict | None = None) -> str:
    """Write the model card (:func:`prnet.card.model_card`) of the shipped file ``shipped`` to
    ``card``, from the prnet-eval ``metrics`` (the metrics.json dict, breakdowns and all) that
    it was exported with, and the label's ``ceiling`` summary if given
    (:func:`prnet.ceiling.read_summary`); return the card's path."""
    from prnet.card import write_model_card

    state = read_checkpoint(shipped)
    parameters = sum(p.numel() for p in load_model(shipped).parameters())
    return write_model_card(card, metrics, state, parameters, data_card, command, chain, ceiling)
