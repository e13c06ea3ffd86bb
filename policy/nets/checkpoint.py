"""Checkpoints of Action-PNet and Action-GNet that rebuild the nets alone and never execute code
when loaded (the format of :mod:`prnet.checkpoint`).

A checkpoint is a plain dict of tensors and JSON-like values saved with ``torch.save`` and read
with ``torch.load(weights_only=True)``: ``format``, ``version``, ``config`` (the
:class:`policy.config.TrainConfig` of the run, the nets' input normalisation included) and
``nets`` (``{"push": state dict, "grasp": state dict}``); a training checkpoint adds the target
nets, the optimizers, the replay buffer, the counters and the RNG states (:mod:`policy.learning.trainer`);
one whose stop reads SeparationNet (:mod:`policy.learning.stop_fit`) adds ``separation_net``,
and one whose stop reads the gaps in the state maps (``policy-export`` of a checkpoint without
SeparationNet, evaluated with ``--stop gaps``) adds ``gap_stop``, the
:class:`policy.task.gaps.GapConfig` it reads them with.
"""
from __future__ import annotations

import os
from pathlib import Path

import torch

from chid.config import from_dict, to_dict
from chid.files import atomic_path
from policy.task.actions import GRASP, PUSH
from policy.task.gaps import GapConfig
from policy.config import TrainConfig
from policy.nets.qnet import QNet
from prnet.checkpoint import read_plain_checkpoint

FORMAT = "policy-dqn-checkpoint"
VERSION = 1
KINDS = (PUSH, GRASP)       # Action-PNet, Action-GNet
SHIPPED_NAME = "dqn-cpu.pt"
SHIPPED = Path(__file__).with_name("weights") / SHIPPED_NAME   # policy.release.shipped exports it


class CheckpointError(ValueError):
    """A file is not a DQN checkpoint this version can read, or is unsafe."""


def save_checkpoint(path: str | os.PathLike, config: TrainConfig, nets: dict, **extra) -> None:
    """Write ``config``, the ``nets`` ({kind: QNet or its state dict}) and ``extra`` entries
    atomically.

    ``extra`` values must be tensors, state dicts or JSON-like (numbers, strings, lists, dicts).
    """
    state = {"format": FORMAT, "version": VERSION, "config": to_dict(config),
             "nets": {k: nets[k].state_dict() if isinstance(nets[k], torch.nn.Module) else nets[k]
                      for k in KINDS}, **extra}
    save_state(path, state)


def save_state(path: str | os.PathLike, state: dict) -> None:
    """``torch.save`` of the dict ``state`` to ``path``, atomically: a write that fails (a full
    disk) raises an OSError naming ``path`` and leaves no file. torch's zip writer reports a failed
    write as a RuntimeError ("unexpected pos") whose context is the file's OSError; that OSError
    is raised instead."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        try:
            torch.save(state, f)
        except RuntimeError as e:
            if isinstance(e.__context__, OSError):
                raise e.__context__ from None
            raise


def read_checkpoint(path: str | os.PathLike) -> dict:
    """The checkpoint dict, after checking that it is a safe DQN checkpoint of this version."""
    return read_plain_checkpoint(path, FORMAT, VERSION,
                                 "policy DQN checkpoint (policy-train writes them)", "policy",
                                 CheckpointError)


def load_nets(path: str | os.PathLike, device: torch.device | str = "cpu",
              state: dict | None = None):
    """(TrainConfig, {kind: QNet in eval mode on ``device``}) of a checkpoint; ``state``: the
    file's :func:`read_checkpoint` where the caller has read it already (as for the other
    ``load_*``)."""
    state = read_checkpoint(path) if state is None else state
    try:
        config = from_dict(TrainConfig, state["config"])
        nets = {}
        for kind in KINDS:
            nets[kind] = QNet(config.preset.qnet)
            nets[kind].load_state_dict(state["nets"][kind])
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"{path}: damaged DQN checkpoint ({str(e).splitlines()[0]})") from None
    return config, {k: n.to(device).eval() for k, n in nets.items()}


def load_separation(path: str | os.PathLike, device: torch.device | str = "cpu",
                    state: dict | None = None):
    """The :class:`policy.nets.separation_net.SeparationStop` (SeparationNet in eval mode on
    ``device``, stop_p, window) of a checkpoint whose stop reads it (``policy-fit-stop``,
    :mod:`policy.learning.stop_fit`), else None; a checkpoint from before the window reads one
    state."""
    from policy.nets.separation_net import SeparationStop, separation_net_from_state

    entry = (read_checkpoint(path) if state is None else state).get("separation_net")
    if entry is None:
        return None
    if not isinstance(entry, dict) or "stop_p" not in entry:
        raise CheckpointError(f"{path}: damaged DQN checkpoint (its separation_net has no stop_p)")
    try:
        net = separation_net_from_state(entry, os.fspath(path))
    except ValueError as e:
        raise CheckpointError(str(e)) from None
    window = entry.get("window", 1)
    if not isinstance(window, int) or window < 1:
        raise CheckpointError(f"{path}: damaged DQN checkpoint (its separation_net window is "
                              f"{window!r})")
    return SeparationStop(net.to(device), float(entry["stop_p"]), window)


def load_gap_stop(path: str | os.PathLike, state: dict | None = None) -> GapConfig | None:
    """The :class:`policy.task.gaps.GapConfig` of a checkpoint whose stop reads the gaps in the
    state maps (its ``gap_stop`` entry), else None."""
    entry = (read_checkpoint(path) if state is None else state).get("gap_stop")
    if entry is None:
        return None
    try:
        return from_dict(GapConfig, entry)
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: damaged DQN checkpoint (its gap_stop: "
                              f"{str(e).splitlines()[0]})") from None


def shipped_checkpoint() -> Path:
    """Path of the shipped weights; :class:`CheckpointError` when this install has none."""
    path = SHIPPED
    if not path.is_file():
        raise CheckpointError(f"{path}: the shipped DQN weights are missing from this install; "
                              f"pass a policy-train checkpoint instead")
    return path
