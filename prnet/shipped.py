"""The PR-Net weights that ship with the package, how they are made, and their self-check.

``prnet.PushReward()`` with no checkpoint loads :func:`shipped_checkpoint`, and the policy's
``prnet`` push reward defaults to it (docs/prnet.md "The shipped model"). The file is a PR-Net
checkpoint (:mod:`prnet.checkpoint`, read with weights-only loading) cut down to what inference
needs: the model config and weights, the training config and history, the test metrics, and a
self-check: the model's P(separation) on a small CHID file that :data:`CHECK_DATA` regenerates
exactly (generation is deterministic for a seed and config), so a fresh install can confirm that
it computes what the shipped model computed when it was exported.

Made by (docs/prnet.md gives the whole sequence)::

    prnet-train --train chid-train.h5 --out runs/cpu-deep --preset cpu --epochs 20
    prnet-eval --checkpoint runs/cpu-deep/best.pt --data chid-test.h5 --out runs/cpu-deep/eval-test
    python -m prnet.shipped --checkpoint runs/cpu-deep/best.pt --metrics runs/cpu-deep/eval-test/metrics.json
"""
from __future__ import annotations

import json
import os
import sys
import tempfile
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


def shipped_checkpoint() -> Path:
    """Path of the shipped weights; :class:`CheckpointError` when this install has none."""
    path = Path(str(resources.files("prnet") / "weights" / SHIPPED_NAME))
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


def main(argv=None) -> int:
    from chid.cli import OneLineParser, fail

    prog = "python -m prnet.shipped"
    p = OneLineParser(prog=prog, description="Write the package's shipped PR-Net "
                                "weights from a prnet-train checkpoint and its test metrics.")
    p.add_argument("--checkpoint", required=True, help="prnet-train checkpoint (best.pt)")
    p.add_argument("--metrics", required=True, help="prnet-eval metrics.json of that checkpoint")
    p.add_argument("--out", default=str(Path(__file__).parent / "weights" / SHIPPED_NAME),
                   help="default: the package's prnet/weights/" + SHIPPED_NAME)
    args = p.parse_args(argv)
    if not Path(args.out).parent.is_dir():
        return fail(prog, f"--out {args.out}: its folder does not exist")
    try:
        metrics = json.loads(Path(args.metrics).read_text())
        read_checkpoint(args.checkpoint)
        with tempfile.TemporaryDirectory() as tmp:
            check = export(args.checkpoint, args.out, metrics, make_check_file(tmp))
    except (OSError, ValueError) as e:        # CheckpointError and JSON errors are ValueErrors
        return fail(prog, str(e))
    size = Path(args.out).stat().st_size
    print(f"wrote {args.out} ({size / 1e6:.1f} MB): test accuracy "
          f"{metrics.get('accuracy', float('nan')):.4f}; self-check accuracy "
          f"{check['accuracy']:.4f} on {len(check['probability'])} pairs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
