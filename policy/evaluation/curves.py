"""Training curves of ``policy-train`` runs (the paper's Figs. 9-10, section IV-D): pushes per
push episode and grasp success per grasp episode against the phase's training step, and their
running mean. numpy only: :mod:`policy.learning.trainer` draws a run's ``curves.png`` with these, and
:mod:`policy.evaluation.results` draws several runs' curves side by side from their ``metrics.csv``.
"""
from __future__ import annotations

import math

import numpy as np

from policy.task.actions import GRASP, PUSH

CURVE_WINDOW = 10          # episodes in the running mean of the training curves
CURVE_LABELS = {PUSH: "pushes per episode", GRASP: "grasp success per episode"}
# The same measure on policy-train's periodic held-out evaluations (greedy, the simulator's stop,
# TrainConfig.eval_scenes scenes of eval_objects objects): metrics.csv's eval rows.
EVAL_METRICS = {PUSH: "eval_pushes", GRASP: "eval_grasp_success"}


def phase_start(rows: list[dict], kind: str) -> int | None:
    """The run step at which ``kind``'s phase began (its first episode's end minus its actions);
    None when the rows hold no episode of it."""
    first = next((r for r in rows if r["row"] == "episode" and r["phase"] == kind), None)
    return None if first is None else int(first["step"]) - int(first["actions"])


def curve_points(rows: list[dict], kind: str) -> tuple[np.ndarray, np.ndarray]:
    """The training curve of ``kind``'s phase from metrics rows (dicts of
    :data:`policy.learning.trainer.METRIC_FIELDS`, e.g. metrics.csv's): x the phase's training step at each
    episode's end (steps since the phase began, so a grasp curve starts at 0 whatever the push
    budget), y the episode's pushes (push phase, the paper's Fig. 9) or its objects lifted per
    grasp attempt (grasp phase, Fig. 10)."""
    rs = [r for r in rows if r["row"] == "episode" and r["phase"] == kind]
    if not rs:
        return np.zeros(0), np.zeros(0)
    start = phase_start(rs, kind)
    x = np.array([int(r["step"]) - start for r in rs])
    y = np.array([r["actions"] if kind == PUSH else r["grasped"] / max(1, r["actions"])
                  for r in rs], float)
    return x, y


def eval_points(rows: list[dict], kind: str) -> tuple[np.ndarray, np.ndarray]:
    """The held-out evaluations made during ``kind``'s phase: x the phase's training step, y
    :data:`EVAL_METRICS`' measure (mean pushes per held-out episode, or objects lifted per
    grasp attempt)."""
    start = phase_start(rows, kind)
    points = [(int(r["step"]), _number(r.get(EVAL_METRICS[kind]))) for r in rows
              if r["row"] == "eval" and r["phase"] == kind]
    points = [(step, y) for step, y in points if y is not None]
    if start is None or not points:
        return np.zeros(0), np.zeros(0)
    return (np.array([max(0, step - start) for step, _ in points]),
            np.array([y for _, y in points], float))


def _number(value) -> float | None:
    """A metrics value as a float; None when empty (a CSV's "" or pandas' NaN)."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return None if math.isnan(number) else number


def running_mean(x: np.ndarray, y: np.ndarray, window: int = CURVE_WINDOW
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The mean of each ``window`` consecutive points of ``y`` (fewer when there are fewer),
    placed at the last one's ``x``."""
    if len(y) == 0:
        return x, y
    k = min(window, len(y))
    return x[k - 1:], np.convolve(y, np.ones(k) / k, mode="valid")
