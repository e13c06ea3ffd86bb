"""Training curves of ``policy-train`` runs (the paper's Figs. 9-10, section IV-D): pushes per
push episode and grasp success per grasp episode against the phase's training step, and their
running mean. The points are numpy only: :mod:`policy.learning.trainer` draws a run's
``curves.png`` with them. ``policy-results`` (:mod:`policy.evaluation.results`) draws several
runs' curves side by side from their ``metrics.csv``
(:class:`policy.evaluation.run_folders.TrainRun`), with ``curves.csv`` (:data:`CURVE_FIELDS`)
and ``curves.md`` beside them.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from chid.files import markdown_table
from policy.task.actions import GRASP, PUSH

if TYPE_CHECKING:                 # run_folders reads pandas; the trainer needs only the points
    from policy.evaluation.run_folders import TrainRun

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


# --- policy-results' training curves -------------------------------------------------------------

TRAIN_SETTINGS = ("method", "reward", "nms", "angle_reward", "objects", "seed")


def train_settings(run: TrainRun) -> dict:
    """The settings that tell the ablations apart, and the phases' budgets."""
    config = run.config
    dqn = config.get("preset", {}).get("dqn", {})
    settings = {k: config.get(k, "") for k in TRAIN_SETTINGS}
    settings["method"] = settings["method"] or "dqn"          # runs from before the option
    return settings | {"push_steps": dqn.get("push_steps", ""),
                       "grasp_steps": dqn.get("grasp_steps", "")}


CURVE_FIELDS = ("row", "phase", "series", "step", "value", "running_mean")   # curves.csv


def curve_rows(runs: list[TrainRun], window: int) -> list[dict]:
    """curves.csv: every episode of every run with its phase step and the running mean
    (series ``training``), then its held-out evaluations (series ``held-out``)."""
    out = []
    for run in runs:
        for kind in (PUSH, GRASP):
            x, y = curve_points(run.rows, kind)
            mean = np.full(len(y), np.nan)
            if len(y):
                mean[min(window, len(y)) - 1:] = running_mean(x, y, window)[1]
            out += [{"row": run.label, "phase": kind, "series": "training", "step": int(a),
                     "value": round(float(b), 4),
                     "running_mean": "" if np.isnan(m) else round(float(m), 4)}
                    for a, b, m in zip(x, y, mean)]
            out += [{"row": run.label, "phase": kind, "series": "held-out", "step": int(a),
                     "value": round(float(b), 4), "running_mean": ""}
                    for a, b in zip(*eval_points(run.rows, kind))]
    return out


def curves_markdown(runs: list[TrainRun], window: int) -> str:
    """curves.md: each run's settings and the running mean at the end of each phase."""
    def last(run, kind):
        x, y = curve_points(run.rows, kind)
        return f"{running_mean(x, y, window)[1][-1]:.2f} at {x[-1]}" if len(y) else "-"

    def held_out(run, kind):
        x, y = eval_points(run.rows, kind)
        return ", ".join(f"{b:.2f}" for b in y) if len(y) else "-"

    header = ["row", *TRAIN_SETTINGS, "push steps", "grasp steps",
              f"pushes per episode, last {window} episodes", f"grasp success, last {window}",
              "held-out pushes per episode, each evaluation", "held-out grasp success, each evaluation"]
    rows = [[run.label, *train_settings(run).values(), last(run, PUSH), last(run, GRASP),
             held_out(run, PUSH), held_out(run, GRASP)] for run in runs]
    return "\n".join(["# Training curves (Figs. 9-10)", ""] + markdown_table(header, rows)
                     + ["", "Commands:", ""] + [f"- {run.label}: `{run.command}`" for run in runs]
                     ) + "\n"


def plot_training_curves(runs: list[TrainRun], out: Path, window: int) -> None:
    """curves_push.png (Fig. 9) and curves_grasp.png (Fig. 10): each run's episodes, faint, and
    their running mean over ``window`` episodes, against the phase's training step."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for kind, name in ((PUSH, "curves_push.png"), (GRASP, "curves_grasp.png")):
        fig, ax = plt.subplots(figsize=(6, 4))
        drawn = 0
        for i, run in enumerate(runs):
            x, y = curve_points(run.rows, kind)
            if not len(y):
                continue
            c = colours[i % len(colours)]
            ax.plot(x, y, ".", color=c, alpha=0.2, ms=3)
            ax.plot(*running_mean(x, y, window), "-", color=c, label=run.label)
            ex, ey = eval_points(run.rows, kind)
            if len(ey):
                ax.plot(ex, ey, "D--", color=c, ms=4, lw=1, label=f"{run.label}: held-out, greedy")
            drawn += 1
        if drawn:
            ax.legend(fontsize=7)
        else:
            ax.text(0.5, 0.5, f"no {kind} episodes in these runs", ha="center",
                    transform=ax.transAxes)
        ax.set_xlabel(f"{kind} training step")
        ax.set_ylabel(f"{CURVE_LABELS[kind]}\n({window}-episode running mean)")
        fig.tight_layout()
        fig.savefig(out / name, dpi=120, format="png")
        plt.close(fig)
