"""What ``policy-results`` makes: the paper's Tables I-II (section IV-C) from ``policy-eval`` runs,
each of our rows beside the paper's, and the training curves of the ablations (Figs. 9-10,
section IV-D) from ``policy-train`` runs.

    policy-results EVAL_DIR[=LABEL] ... [--curves TRAIN_DIR[=LABEL] ...] --out DIR

An ``EVAL_DIR`` is a ``policy-eval --out`` folder, a ``TRAIN_DIR`` a ``policy-train --out`` folder,
read by :mod:`policy.evaluation.run_folders` (``json`` and ``pandas.read_csv`` only, so reading
never runs code). A LABEL names the row (default: the folder's name); folders given one LABEL are
one row over several runs (say, training seeds), the mean +- the spread between them
(:func:`policy.evaluation.run_folders.combined_run`). The command is :mod:`policy.cli.results`.

Files written into ``--out``, a new directory (written beside it, then renamed: an error leaves
nothing behind):

* ``tables.md``: Table I (separation success within 2n pushes; pushes mean +- spread) and
  Table II (grasp success), the paper's rows first, then ours in the order given, each of ours
  with the stop that ended its push phase (``learned`` or ``oracle``, from its config) and
  marked *privileged* when its policy reads the simulator's segmentation (a row that never
  pushes, ``policy-eval --max-pushes 0``, is in Table II only, one that never grasps,
  ``--grasps-per-object 0``, in Table I only); then the push-outs and multi-lift grasps behind
  our numbers, and each run of the rows of several runs;
* ``results.csv``: a row per (row, n) of both sources
  (:data:`policy.evaluation.tables.RESULT_FIELDS`; ``runs``, the folders behind a row, and for
  a row of several the ``*_sd`` between them);
* ``separation.png``, ``pushes.png``, ``grasp.png``: each metric against n, a line per row;
* ``sources.json``: each folder, its label and the command line that made it;
* with ``--curves``: ``curves_push.png`` and ``curves_grasp.png`` (pushes per episode and grasp
  success against the phase's training step, each run's episodes and their running mean, and
  the same measure at each of its held-out evaluations, :mod:`policy.evaluation.curves`),
  ``curves.csv`` (the points, :data:`policy.evaluation.curves.CURVE_FIELDS`) and ``curves.md``
  (each run's settings, the running mean at its end and its held-out evaluations).
"""
from __future__ import annotations

from pathlib import Path

from chid.files import atomic_dir, write_csv, write_json, write_text
from policy.evaluation.curves import (CURVE_FIELDS, CURVE_WINDOW, curve_rows, curves_markdown,
                                      plot_training_curves, train_settings)
from policy.evaluation.run_folders import (EvalRun, TrainRun, combine_rows, read_eval_run,
                                           read_train_run, unique_labels)
from policy.evaluation.tables import RESULT_FIELDS, plot_tables, result_rows, tables_markdown


def read_sources(evals: list[tuple[Path, str]], trains: list[tuple[Path, str]]
                 ) -> tuple[list[EvalRun], list[TrainRun]]:
    """The table rows of the ``(folder, label)`` pairs ``evals`` (those sharing a label as one
    row) and the training curves of ``trains``;
    :class:`policy.evaluation.run_folders.ResultsError` for a folder that is not such a run, or
    for two curves with one label."""
    rows = combine_rows([read_eval_run(*a) for a in evals])
    curves = [read_train_run(*a) for a in trains]
    unique_labels(curves)
    return rows, curves


def write_outputs(out: Path, evals: list[EvalRun], trains: list[TrainRun],
                  window: int = CURVE_WINDOW) -> None:
    """Every file of the module docstring into the new directory ``out``, atomically (written
    beside it, then renamed)."""
    with atomic_dir(out) as tmp:             # out: new or empty, checked by the caller
        sources = {"evaluations": [{"row": r.label, "folder": str(m.folder),
                                    "command": m.command, "policy": r.policy, "stop": r.stop,
                                    "privileged": r.privileged}
                                   for r in evals for m in r.runs],
                   "training_runs": [{"row": r.label, "folder": str(r.folder),
                                      "command": r.command, **train_settings(r)} for r in trains]}
        write_json(tmp / "sources.json", sources)
        if evals:
            write_text(tmp / "tables.md", tables_markdown(evals))
            write_csv(tmp / "results.csv", result_rows(evals), RESULT_FIELDS)
            plot_tables(evals, tmp)
        if trains:
            write_csv(tmp / "curves.csv", curve_rows(trains, window), CURVE_FIELDS)
            write_text(tmp / "curves.md", curves_markdown(trains, window))
            plot_training_curves(trains, tmp, window)
