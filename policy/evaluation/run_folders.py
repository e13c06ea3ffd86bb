"""``policy-eval`` and ``policy-train`` output folders read back: the rows of ``policy-results``'
tables (:mod:`policy.evaluation.results`) and its training curves, and the evaluation behind a
model card (:mod:`policy.release.shipped`).

An ``EVAL_DIR`` is a ``policy-eval --out`` folder: its ``config.json`` (the command line and
:class:`policy.evaluation.protocol.EvalConfig`) and its ``results.csv`` (a row per n,
:func:`policy.evaluation.protocol.summarize`). A ``TRAIN_DIR`` is a ``policy-train --out``
folder: its ``config.json`` and ``metrics.csv``. Both are read with ``json`` and ``pandas.read_csv`` only,
so reading never runs code. A LABEL names the row (default: the folder's name); everything
before the first ``=`` is the folder. Folders given one LABEL are one row over several runs: one
method trained at several seeds (``policy-train --seed``) and evaluated by one protocol (the
same scenes, stop and budgets; :data:`PROTOCOL`). Its separation and grasp success are the mean
over its runs +- their standard deviation (ddof 1), the spread between training runs that one
run cannot show; its pushes, the mean and spread over all its tests (:func:`combined_metrics`).
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# Policies whose decisions read the simulator's instance segmentation, which neither a real
# robot nor the learned policies have (policy/agents/: the heuristic pushes the most
# crowded object, found on the segmentation).
PRIVILEGED = {"heuristic": "reads the simulator's instance segmentation"}
EVAL_COLUMNS = ("n", "scenes", "separation_success_pct", "pushes_mean", "pushes_std",
                "grasp_success_pct")              # results.csv columns the tables need
EXTRA_COLUMNS = ("grasp_success_pooled_pct", "multi_lifts", "push_outs")   # shown when present
TRAIN_COLUMNS = ("row", "step", "phase", "actions", "grasped")   # metrics.csv's, for the curves
# EvalConfig fields that the runs of one row must share: they fix the scenes (seeded by seed,
# objects and scenes_per_n, or a scene file), who stops the push phase, and the budgets.
PROTOCOL = ("policy", "stop", "scenes", "seed", "objects", "scenes_per_n", "max_pushes",
            "grasps_per_object", "success_pushes_per_object")
SD_DDOF = 1                 # the spread between a row's runs: the sample standard deviation


class ResultsError(ValueError):
    """A folder that cannot be read as a run; the message is one line naming it."""


@dataclass(frozen=True)
class EvalRun:
    """One of our rows: a ``policy-eval`` folder read back."""

    label: str
    folder: Path
    command: str
    policy: str
    stop: str
    scenes_file: str | None
    by_n: dict[int, dict]          # results.csv's row of each n (a row of several runs: theirs
                                   # combined, :func:`combined_run`)
    protocol: dict = dataclasses.field(default_factory=dict)   # config.json's PROTOCOL values
    checkpoint: str | None = None  # the policy-train checkpoint it evaluated (None: none given)
    members: tuple = ()            # a row of several runs: its runs, as given

    @property
    def privileged(self) -> bool:
        return self.policy in PRIVILEGED

    @property
    def pushes(self) -> bool:      # False: it never pushed (policy-eval --max-pushes 0)
        return self.protocol.get("max_pushes") != 0

    @property
    def grasps(self) -> bool:      # False: it never grasped (policy-eval --grasps-per-object 0)
        return self.protocol.get("grasps_per_object") != 0

    @property
    def runs(self) -> tuple:
        return self.members or (self,)


@dataclass(frozen=True)
class TrainRun:
    """One training curve: a ``policy-train`` folder read back."""

    label: str
    folder: Path
    command: str
    config: dict
    rows: list[dict]               # metrics.csv's episode and held-out evaluation rows


def split_label(arg: str) -> tuple[Path, str]:
    """``FOLDER[=LABEL]`` -> (folder, label); the label defaults to the folder's name."""
    folder, sep, label = arg.partition("=")
    if not folder or (sep and not label.strip()):
        raise ResultsError(f"{arg!r}: give FOLDER or FOLDER=LABEL")
    path = Path(folder)
    return path, label.strip() if sep else (path.name or str(path))


def read_run_config(folder: Path, program: str) -> dict:
    """``folder``'s config.json, checked to come from ``program`` (``policy-eval`` or
    ``policy-train``)."""
    if not folder.is_dir():
        raise ResultsError(f"{folder}: no such directory")
    path = folder / "config.json"
    if not path.is_file():
        raise ResultsError(f"{folder}: no config.json, so not a {program} run ({program} --out "
                           f"writes one)")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ResultsError(f"{path}: not readable JSON ({e})") from None
    command = data.get("command") if isinstance(data, dict) else None
    if not (isinstance(command, str) and command.split(" ", 1)[0] == program
            and isinstance(data.get("config"), dict)):
        what = command.split(" ", 1)[0] if isinstance(command, str) and command else "elsewhere"
        raise ResultsError(f"{folder}: not a {program} run (its config.json is from {what})")
    return data


def read_csv_columns(path: Path, columns, folder: Path, program: str):
    """A CSV file of a run as a DataFrame with at least ``columns``."""
    import pandas as pd

    if not path.is_file():
        raise ResultsError(f"{folder}: no {path.name}; the {program} run did not finish (it "
                           f"writes {path.name} last)")
    try:
        frame = pd.read_csv(path)
    except (OSError, UnicodeDecodeError, pd.errors.ParserError, pd.errors.EmptyDataError) as e:
        raise ResultsError(f"{path}: not a readable CSV table ({str(e).splitlines()[0]})") from None
    missing = [c for c in columns if c not in frame.columns]
    if missing:
        raise ResultsError(f"{path}: missing columns {', '.join(missing)}")
    if frame.empty:
        raise ResultsError(f"{path}: no rows")
    return frame


def read_eval_run(folder: Path, label: str) -> EvalRun:
    """A ``policy-eval --out`` folder as one of our rows; :class:`ResultsError` otherwise."""
    data = read_run_config(folder, "policy-eval")
    config = data["config"]
    if not all(isinstance(config.get(k), str) for k in ("policy", "stop")):
        raise ResultsError(f"{folder}/config.json: no policy and stop in its config")
    frame = read_csv_columns(folder / "results.csv", EVAL_COLUMNS, folder, "policy-eval")
    try:
        frame["n"] = frame["n"].astype(int)
        for c in EVAL_COLUMNS[1:]:
            frame[c] = frame[c].astype(float)
    except (TypeError, ValueError):
        raise ResultsError(f"{folder}/results.csv: non-numeric values in "
                           f"{', '.join(EVAL_COLUMNS)}") from None
    if frame["n"].duplicated().any():
        raise ResultsError(f"{folder}/results.csv: more than one row for an n")
    by_n = {int(r["n"]): r for r in frame.to_dict("records")}
    return EvalRun(label, folder, data["command"], config["policy"], config["stop"],
                   config.get("scenes"), by_n, {k: config.get(k) for k in PROTOCOL},
                   config.get("checkpoint"))


def read_train_run(folder: Path, label: str) -> TrainRun:
    """A ``policy-train --out`` folder as one training curve; :class:`ResultsError` otherwise."""
    data = read_run_config(folder, "policy-train")
    frame = read_csv_columns(folder / "metrics.csv", TRAIN_COLUMNS, folder, "policy-train")
    if not (frame["row"] == "episode").any():
        raise ResultsError(f"{folder}/metrics.csv: no training episodes yet")
    rows = frame[frame["row"].isin(["episode", "eval"])]
    return TrainRun(label, folder, data["command"], data["config"], rows.to_dict("records"))


def combine_rows(runs: list[EvalRun]) -> list[EvalRun]:
    """The table rows: the runs that share a label as one row (:func:`combined_run`), in the
    order each label first appears."""
    groups: dict[str, list[EvalRun]] = {}
    for run in runs:
        groups.setdefault(run.label, []).append(run)
    return [group[0] if len(group) == 1 else combined_run(group) for group in groups.values()]


def combined_run(group: list[EvalRun]) -> EvalRun:
    """Runs of one method (say, at several training seeds) as one row, each n's metrics
    combined by :func:`combined_metrics`; :class:`ResultsError` when two runs differ in the
    protocol, in their n, or evaluate the same folder or checkpoint twice."""
    first, seen = group[0], {}
    for run in group:
        where = f"the rows labelled {first.label!r}: {first.folder} and {run.folder}"
        differ = [k for k in PROTOCOL if run.protocol.get(k) != first.protocol.get(k)]
        if differ:
            raise ResultsError(f"{where} differ in {', '.join(differ)}; the runs of one row "
                               f"must share the evaluation protocol")
        if sorted(run.by_n) != sorted(first.by_n):
            raise ResultsError(f"{where} cover different n")
        for key in (run.folder.resolve(), ("checkpoint", run.checkpoint)):
            if key in seen:
                what = ("are one folder" if isinstance(key, Path) else
                        "evaluate one checkpoint" if run.checkpoint else
                        "play the same policy on the same scenes")
                raise ResultsError(f"the rows labelled {first.label!r}: {seen[key]} and "
                                   f"{run.folder} {what}; label them apart")
            seen[key] = run.folder
    by_n = {n: combined_metrics([run.by_n[n] for run in group]) for n in first.by_n}
    return dataclasses.replace(first, by_n=by_n, members=tuple(group))


def combined_metrics(rows: list[dict]) -> dict:
    """One n of several runs, each with the same tests (one protocol, :func:`combined_run`):
    separation and grasp success the mean over the runs with ``*_sd`` their standard deviation
    (ddof :data:`SD_DDOF`); pushes the mean and population standard deviation over all the
    tests, from each run's mean and its population standard deviation (``policy-eval``'s,
    ddof 0); counts summed."""
    out = {"scenes": int(rows[0]["scenes"]), "runs": len(rows)}
    for c in ("separation_success_pct", "grasp_success_pct"):
        values = [r[c] for r in rows]
        out[c] = float(np.mean(values))
        out[c.replace("_pct", "_sd")] = float(np.std(values, ddof=SD_DDOF))
    out["pushes_mean"] = float(np.mean([r["pushes_mean"] for r in rows]))
    second_moment = float(np.mean([r["pushes_std"] ** 2 + r["pushes_mean"] ** 2 for r in rows]))
    out["pushes_std"] = float(np.sqrt(max(second_moment - out["pushes_mean"] ** 2, 0.0)))
    for c in ("push_outs", "multi_lifts", "grasp_attempts", "grasped"):
        if all(c in r for r in rows):
            out[c] = sum(r[c] for r in rows)
    if "grasp_attempts" in out and "grasped" in out:
        out["grasp_success_pooled_pct"] = (100.0 * out["grasped"] / out["grasp_attempts"]
                                           if out["grasp_attempts"] else float("nan"))
    return out


def unique_labels(runs) -> None:
    seen = {}
    for run in runs:
        if run.label in seen:
            raise ResultsError(f"two rows are labelled {run.label!r} ({seen[run.label]} and "
                               f"{run.folder}); give each FOLDER=LABEL")
        seen[run.label] = run.folder
