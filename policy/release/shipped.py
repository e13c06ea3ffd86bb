"""The Action-PNet / Action-GNet weights that ship with the package, how they are made, and their
self-check.

``DQNPolicy()`` with no checkpoint, and ``policy-eval --policy dqn`` without ``--checkpoint``,
load :func:`policy.nets.checkpoint.shipped_checkpoint` (data_cards/dqn-cpu.md is its model
card). The file is a DQN checkpoint (:mod:`policy.nets.checkpoint`, read with weights-only
loading) cut down to what acting needs: the run's config (its Q stop threshold included,
:mod:`policy.learning.stop_fit`), both nets and, where the stop reads it, SeparationNet with its
threshold (:mod:`policy.nets.separation_net`), plus the training summary, the evaluation it
scored, and a self-check: the nets' largest Q per heading on a constructed observation
(:func:`check_observation`, numpy only), and SeparationNet's p there, so a fresh install can
confirm that it computes what the exported nets computed.

Made by one chain, each step reading the previous step's output (``policy-export``,
:mod:`policy.cli.export`, is the last; data_cards/dqn-cpu.md gives it)::

    policy-train --out runs/dqn-cpu
    policy-fit-stop --checkpoint runs/dqn-cpu/last.pt --out runs/dqn-cpu/stop.pt
    policy-eval --policy dqn --checkpoint runs/dqn-cpu/stop.pt --out runs/dqn-cpu/eval
    policy-export --checkpoint runs/dqn-cpu/stop.pt --run runs/dqn-cpu --eval runs/dqn-cpu/eval --card data_cards/dqn-cpu.md
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np

from chid.config import to_dict
from chid.workspace import Workspace
from policy.task.actions import GRASP, PUSH, action_angle
from policy.task.gaps import GapConfig
from policy.nets.checkpoint import (KINDS, load_nets, load_separation, read_checkpoint,
                                    save_checkpoint)

# The results.csv columns of the evaluation that the shipped file records (policy-eval).
EVAL_COLUMNS = ("n", "scenes", "separation_success_pct", "pushes_mean", "pushes_std",
                "grasp_success_pct", "grasp_success_pooled_pct", "push_outs")


def check_observation(size: int = Workspace().size) -> tuple[np.ndarray, np.ndarray]:
    """A fixed (color (S, S, 3) uint8, depth (S, S) float32 m) pair of state maps, drawn with
    numpy alone: three touching boxes and a free cylinder on the table, in the map frame."""
    depth = np.zeros((size, size), np.float32)
    color = np.zeros((size, size, 3), np.uint8)
    r, c = np.mgrid[:size, :size] / size               # fractions of the map side
    shapes = [((abs(r - 0.45) < 0.06) & (abs(c - 0.40) < 0.05), 0.06, (200, 40, 40)),
              ((abs(r - 0.45) < 0.06) & (abs(c - 0.50) < 0.05), 0.09, (40, 160, 60)),
              ((abs(r - 0.57) < 0.06) & (abs(c - 0.45) < 0.08), 0.04, (40, 60, 200)),
              ((r - 0.30) ** 2 + (c - 0.70) ** 2 < 0.045 ** 2, 0.12, (220, 200, 50))]
    for inside, height, rgb in shapes:
        depth[inside], color[inside] = height, rgb
    return color, depth


def check_values(nets: dict, separation_net=None) -> dict:
    """{kind: (R,) largest Q of each heading over the whole map} of ``nets`` on
    :func:`check_observation`, rounded to 1e-6; with a ``separation_net``
    (:mod:`policy.nets.separation_net`), also its p(separated) there as ``separated_p``."""
    from policy.nets.qnet import q_maps

    color, depth = check_observation()
    out = {}
    for kind in KINDS:
        q = q_maps(nets[kind], color, depth, action_angle(kind, np.arange(nets[kind].config.rotations)))
        out[kind] = [round(float(v), 6) for v in q.reshape(len(q), -1).max(axis=1)]
    if separation_net is not None:
        from policy.nets.separation_net import separated_probability

        out["separated_p"] = round(float(separated_probability(separation_net, color[None],
                                                               depth[None])[0]), 6)
    return out


def read_eval(folder: str | os.PathLike) -> tuple[list[dict], str, str]:
    """The :data:`EVAL_COLUMNS` of a policy-eval folder's results.csv, a dict of numbers per n,
    its command line and its stop (``EvalConfig.stop``; read by
    :func:`policy.evaluation.run_folders.read_eval_run`)."""
    from policy.evaluation.run_folders import ResultsError, read_eval_run

    run = read_eval_run(Path(folder), "")
    rows = [row for _, row in sorted(run.by_n.items())]
    missing = [c for c in EVAL_COLUMNS if c not in rows[0]]
    if missing:
        raise ResultsError(f"{folder}/results.csv: missing columns {', '.join(missing)}")
    return [{c: int(r[c]) if c in ("n", "scenes", "push_outs") else float(r[c])
             for c in EVAL_COLUMNS} for r in rows], run.command, run.stop


def training_summary(run: str | os.PathLike) -> dict:
    """The totals of a policy-train run folder's metrics.csv (steps per phase, episodes, and the
    wall time those steps took, from the episodes' steps/s), and its config.json's command line
    and PR-Net weights (read as :mod:`policy.evaluation.run_folders` reads a run)."""
    from policy.evaluation.run_folders import read_csv_columns, read_run_config

    folder = Path(run)
    data = read_run_config(folder, "policy-train")
    frame = read_csv_columns(folder / "metrics.csv", ("row", "phase", "actions", "steps_per_s"),
                             folder, "policy-train")
    episodes = frame[frame["row"] == "episode"]
    out = {}
    for kind in (PUSH, GRASP):
        rs = episodes[episodes["phase"] == kind]
        rate = rs["steps_per_s"].astype(float)
        seconds = (rs["actions"] / rate)[rate > 0].sum()
        out[kind] = {"episodes": len(rs), "steps": int(rs["actions"].sum()),
                     "episode_seconds": round(float(seconds), 1)}
    out["command"] = data["command"]
    out["prnet_weights"] = data.get("prnet_weights")
    return out


def export(checkpoint: str | os.PathLike, out: str | os.PathLike, run=None, evaluation=None) -> dict:
    """Write the shipped file ``out`` from a DQN checkpoint, with the training summary of its run
    folder ``run`` and the results of its policy-eval folder ``evaluation`` (both optional);
    returns the self-check entry.

    The file keeps the checkpoint's stop (SeparationNet, a recorded gap stop, or the Q
    threshold) and records which stop the evaluation ran (``evaluation_stop``). A checkpoint
    without a SeparationNet evaluated with ``--stop gaps`` gets the gap stop as its own
    (``gap_stop``, :class:`policy.task.gaps.GapConfig`'s defaults, which that evaluation read
    the gaps with), so that the file stops as it was evaluated."""
    state = read_checkpoint(checkpoint)
    config, nets = load_nets(checkpoint, state=state)
    keep = {k: state[k] for k in ("stop_fit", "separation_net", "gap_stop") if k in state}
    extra = {}
    if run is not None:
        extra["training"] = training_summary(run)
    elif "training" in state:              # an exported file whose stop was re-fitted
        extra["training"] = state["training"]
    if evaluation is not None:
        extra["evaluation"], extra["evaluation_command"], stop = read_eval(evaluation)
        extra["evaluation_stop"] = stop
        if stop == "gaps" and "separation_net" not in keep:
            keep["gap_stop"] = to_dict(GapConfig())
    separation = load_separation(checkpoint, state=state)
    extra["check"] = check_values(nets, separation and separation[0])
    save_checkpoint(out, config, nets, **extra, **keep)
    return extra["check"]


def write_card(shipped: str | os.PathLike, card: str | os.PathLike, run=None,
               command: str = "policy-export") -> None:
    """The model card of the shipped file (:func:`policy.release.card.model_card`) at ``card``; with the
    ``run`` folder, its curves.png is copied beside the card and linked; without, the curves
    already beside the card are linked."""
    from chid.files import atomic_path, write_text
    from policy.release.card import model_card
    from policy.nets.qnet import parameter_count

    card = Path(card)
    curves = card.with_name(card.stem + "-curves.png")
    if run is not None and (Path(run) / "curves.png").is_file():
        with atomic_path(curves) as tmp:
            shutil.copyfile(Path(run) / "curves.png", tmp)
    elif run is not None or not curves.is_file():   # no run: the card's curves, if there
        curves = None
    state = read_checkpoint(shipped)
    nets = load_nets(shipped, state=state)[1]
    write_text(card, model_card(state, {k: parameter_count(n) for k, n in nets.items()},
                                command, paper=paper_rows(), curves=curves and curves.name))


def paper_rows() -> dict:
    """{n: (separation %, pushes mean, grasp %)} of the paper's proposed method (Tables I-II)."""
    from policy.evaluation.paper_tables import (OBJECTS, TABLE_I_PUSHES, TABLE_I_SEPARATION,
                                     TABLE_II_GRASP)

    row = "The proposed method"
    return {n: (TABLE_I_SEPARATION[row][n], TABLE_I_PUSHES[row][n][0], TABLE_II_GRASP[row][n])
            for n in OBJECTS}
