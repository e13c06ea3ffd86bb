"""Training curves of ``policy-train`` runs (the paper's Figs. 9-10, section IV-D): pushes per
push episode and grasp success per grasp episode against the phase's training step, and their
running mean. numpy only: :mod:`policy.train` draws a run's ``curves.png`` with these, and
:mod:`policy.results` draws several runs' curves side by side from their ``metrics.csv``.
"""
from __future__ import annotations

import numpy as np

from policy.actions import GRASP, PUSH

CURVE_WINDOW = 10          # episodes in the running mean of the training curves
CURVE_LABELS = {PUSH: "pushes per episode", GRASP: "grasp success per episode"}


def curve_points(rows: list[dict], kind: str) -> tuple[np.ndarray, np.ndarray]:
    """The training curve of ``kind``'s phase from metrics rows (dicts of
    :data:`policy.train.METRIC_FIELDS`, e.g. metrics.csv's): x the phase's training step at each
    episode's end (steps since the phase began, so a grasp curve starts at 0 whatever the push
    budget), y the episode's pushes (push phase, the paper's Fig. 9) or its objects lifted per
    grasp attempt (grasp phase, Fig. 10)."""
    rs = [r for r in rows if r["row"] == "episode" and r["phase"] == kind]
    if not rs:
        return np.zeros(0), np.zeros(0)
    start = int(rs[0]["step"]) - int(rs[0]["actions"])       # the step the phase began at
    x = np.array([int(r["step"]) - start for r in rs])
    y = np.array([r["actions"] if kind == PUSH else r["grasped"] / max(1, r["actions"])
                  for r in rs], float)
    return x, y


def running_mean(x: np.ndarray, y: np.ndarray, window: int = CURVE_WINDOW
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The mean of each ``window`` consecutive points of ``y`` (fewer when there are fewer),
    placed at the last one's ``x``."""
    if len(y) == 0:
        return x, y
    k = min(window, len(y))
    return x[k - 1:], np.convolve(y, np.ones(k) / k, mode="valid")
