"""Checkpoints that rebuild their model alone and never execute code when loaded.

A checkpoint is a plain dict of tensors and JSON-like values saved with ``torch.save`` and read
with ``torch.load(weights_only=True)``: a pickle that asks to run code is refused. It is built in
memory and written atomically with plain I/O (:func:`save_plain_checkpoint`), so that a full disk
is an OSError naming the file (torch's zip writer reports it as a RuntimeError, "unexpected
pos") and no half-written file is left.
"""
from __future__ import annotations

import io
import os
import pickle

import torch

from chid.config import from_dict, to_dict
from chid.files import write_bytes
from prnet.model import PRNet, PRNetConfig

FORMAT = "prnet-checkpoint"
VERSION = 1


class CheckpointError(ValueError):
    """A file is not a PR-Net checkpoint this version can read, or is unsafe."""


def save_checkpoint(path: str | os.PathLike, model: PRNet, **extra) -> None:
    """Write ``model`` (its config, normalisation and weights) and ``extra`` entries atomically.

    ``extra`` values must be tensors, state dicts or JSON-like (numbers, strings, lists, dicts).
    """
    state = {"format": FORMAT, "version": VERSION, "model_config": to_dict(model.config),
             "model": model.state_dict(), **extra}
    save_plain_checkpoint(path, state)


def save_plain_checkpoint(path: str | os.PathLike, state: dict) -> None:
    """Write the checkpoint dict ``state`` to ``path`` atomically (:func:`chid.files.write_bytes`);
    a write that fails (a full disk) raises an OSError naming ``path`` and leaves no file. Shared
    by every checkpoint format of the toolkit.

    ``torch.save`` writes into memory and one plain write puts the bytes on disk: torch's zip
    writer, given a path or a file, turns a short write into a RuntimeError ("unexpected pos")
    that hides the full disk. The bytes are those ``torch.save`` writes to a path but for the
    name of the archive's folder inside the zip: "archive" here, the file's name there."""
    buffer = io.BytesIO()
    torch.save(state, buffer)
    write_bytes(path, buffer.getbuffer())


def read_plain_checkpoint(path: str | os.PathLike, fmt: str, version: int, what: str,
                          reader: str, error: type[ValueError] = CheckpointError) -> dict:
    """The dict of a checkpoint file whose ``format`` is ``fmt`` and ``version`` is ``version``,
    read with weights-only loading; else ``error`` naming ``what`` the file is not, or which
    version ``reader`` reads. Shared by every checkpoint format of the toolkit."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise error(f"{path}: no such checkpoint")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        raise error(f"{path}: refused, it is not a plain weights file "
                    f"(weights-only loading: {str(e).splitlines()[0]})") from None
    except Exception as e:  # zip/EOF/format errors of damaged or foreign files
        raise error(f"{path}: not a readable PyTorch checkpoint ({e})") from None
    if not isinstance(state, dict) or state.get("format") != fmt:
        raise error(f"{path}: not a {what}")
    if state.get("version") != version:
        raise error(f"{path}: checkpoint version {state.get('version')}, "
                    f"this {reader} reads version {version}")
    return state


def read_checkpoint(path: str | os.PathLike) -> dict:
    """The checkpoint dict, after checking that it is a safe PR-Net checkpoint of this version."""
    return read_plain_checkpoint(path, FORMAT, VERSION, "PR-Net checkpoint", "prnet")


def default_device() -> torch.device:
    """The device PR-Net runs on unless told otherwise: the GPU when there is one."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def load_model(path: str | os.PathLike, device: torch.device | str = "cpu") -> PRNet:
    """Rebuild the model of a checkpoint, in eval mode on ``device``."""
    state = read_checkpoint(path)
    try:
        model = PRNet(from_dict(PRNetConfig, state["model_config"]))
        model.load_state_dict(state["model"])
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"{path}: damaged PR-Net checkpoint ({str(e).splitlines()[0]})") from None
    return model.to(device).eval()
