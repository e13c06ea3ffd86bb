"""``policy-results``: the paper's Tables I-II (section IV-C) from ``policy-eval`` runs, each of our
rows beside the paper's, and the training curves of the ablations (Figs. 9-10, section IV-D)
from ``policy-train`` runs.

    policy-results EVAL_DIR[=LABEL] ... [--curves TRAIN_DIR[=LABEL] ...] --out DIR

An ``EVAL_DIR`` is a ``policy-eval --out`` folder: its ``config.json`` (the command line and
:class:`policy.evaluation.protocol.EvalConfig`) and its ``results.csv`` (a row per n,
:func:`policy.evaluation.protocol.summarize`). A ``TRAIN_DIR`` is a ``policy-train --out`` folder: its
``config.json`` and ``metrics.csv``. Both are read with ``json`` and ``pandas.read_csv`` only,
so reading never runs code. A LABEL names the row (default: the folder's name); everything
before the first ``=`` is the folder. Folders given one LABEL are one row over several runs: one
method trained at several seeds (``policy-train --seed``) and evaluated by one protocol (the
same scenes, stop and budgets; :data:`PROTOCOL`). Its separation and grasp success are the mean
over its runs +- their standard deviation (ddof 1), the spread between training runs that one
run cannot show; its pushes, the mean and spread over all its tests.

Files written into ``--out``, a new directory (written beside it, then renamed: an error leaves
nothing behind):

* ``tables.md``: Table I (separation success within 2n pushes; pushes mean +- spread) and
  Table II (grasp success), the paper's rows first, then ours in the order given, each of ours
  with the stop that ended its push phase (``learned`` or ``oracle``, from its config) and
  marked *privileged* when its policy reads the simulator's segmentation (a row that never
  pushes, ``policy-eval --max-pushes 0``, is in Table II only, one that never grasps,
  ``--grasps-per-object 0``, in Table I only); then the push-outs and multi-lift grasps behind
  our numbers, and each run of the rows of several runs;
* ``results.csv``: a row per (row, n) of both sources (:data:`RESULT_FIELDS`; ``runs``, the
  folders behind a row, and for a row of several the ``*_sd`` between them);
* ``separation.png``, ``pushes.png``, ``grasp.png``: each metric against n, a line per row;
* ``sources.json``: each folder, its label and the command line that made it;
* with ``--curves``: ``curves_push.png`` and ``curves_grasp.png`` (pushes per episode and grasp
  success against the phase's training step, each run's episodes and their running mean, and
  the same measure at each of its held-out evaluations, :mod:`policy.evaluation.curves`), ``curves.csv``
  (the points, :data:`CURVE_FIELDS`) and ``curves.md`` (each run's settings, the running mean at
  its end and its held-out evaluations).
"""
from __future__ import annotations

import dataclasses
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from chid.files import atomic_dir, markdown_table, write_csv, write_json, write_text
from policy.evaluation import paper_tables
from policy.task.actions import GRASP, PUSH
from policy.evaluation.curves import CURVE_LABELS, CURVE_WINDOW, curve_points, eval_points, running_mean

# Policies whose decisions read the simulator's instance segmentation, which neither a real
# robot nor the learned policies have (policy/agents/: the heuristic pushes the most
# crowded object, found on the segmentation).
PRIVILEGED = {"heuristic": "reads the simulator's instance segmentation"}
EVAL_COLUMNS = ("n", "scenes", "separation_success_pct", "pushes_mean", "pushes_std",
                "grasp_success_pct")              # results.csv columns the tables need
EXTRA_COLUMNS = ("grasp_success_pooled_pct", "multi_lifts", "push_outs")   # shown when present
TRAIN_COLUMNS = ("row", "step", "phase", "actions", "grasped")   # metrics.csv's, for the curves
RESULT_FIELDS = ("source", "row", "policy", "stop", "privileged", "n", "scenes", "runs",
                 "separation_success_pct", "separation_success_sd", "pushes_mean", "pushes_std",
                 "grasp_success_pct", "grasp_success_sd", *EXTRA_COLUMNS, "folder")
# EvalConfig fields that the runs of one row must share: they fix the scenes (seeded by seed,
# objects and scenes_per_n, or a scene file), who stops the push phase, and the budgets.
PROTOCOL = ("policy", "stop", "scenes", "seed", "objects", "scenes_per_n", "max_pushes",
            "grasps_per_object", "success_pushes_per_object")
SD_DDOF = 1                 # the spread between a row's runs: the sample standard deviation
PAPER_SCENES = 25                                 # the paper's tests per n (section IV-B)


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


# --- the tables ---------------------------------------------------------------------------------

def result_rows(runs: list[EvalRun]) -> list[dict]:
    """The paper's rows (Tables I-II) and ours, a row per (row, n), as :data:`RESULT_FIELDS`;
    a paper row lacks the metrics its table does not give (empty)."""
    out = []
    paper = {}
    for table, metric in ((paper_tables.TABLE_I_SEPARATION, "separation_success_pct"),
                          (paper_tables.TABLE_II_GRASP, "grasp_success_pct")):
        for name, values in table.items():
            for n, v in values.items():
                paper.setdefault((name, n), {})[metric] = v
    for name, values in paper_tables.TABLE_I_PUSHES.items():
        for n, (mean, spread) in values.items():
            paper.setdefault((name, n), {}).update(pushes_mean=mean, pushes_std=spread)
    for (name, n), metrics in paper.items():
        out.append({f: "" for f in RESULT_FIELDS} | {"source": "paper", "row": name, "n": n,
                                                     "scenes": PAPER_SCENES, **metrics})
    for run in runs:
        for n, r in sorted(run.by_n.items()):
            out.append({"source": "ours", "row": run.label, "policy": run.policy,
                        "stop": run.stop, "privileged": run.privileged, "n": n,
                        "scenes": int(r["scenes"]), "runs": len(run.runs),
                        **{c: r.get(c, "") for c in EVAL_COLUMNS[2:] + EXTRA_COLUMNS
                           + ("separation_success_sd", "grasp_success_sd")},
                        "folder": ";".join(str(m.folder) for m in run.runs)})
    return out


def row_name(run: EvalRun) -> str:
    return run.label + (" (privileged)" if run.privileged else "")


def row_source(run: EvalRun) -> str:
    scenes = sorted({int(r["scenes"]) for r in run.by_n.values()})
    where = f"`{run.scenes_file}`" if run.scenes_file else "seeded scenes"
    runs = f"{len(run.members)} runs x " if run.members else ""
    return f"ours: `{run.policy}`, {runs}{'/'.join(map(str, scenes))} per n, {where}"


def with_spread(r: dict, metric: str, digits: int) -> str:
    """A success cell: the value, and for a row of several runs +- the spread between them."""
    sd = r.get(metric.replace("_pct", "_sd"))
    return f"{r[metric]:.{digits}f}" + ("" if sd is None else f" +- {sd:.{digits}f}")


def table(title: str, ns: list[int], paper: dict, runs: list[EvalRun], fmt_paper, fmt_ours
          ) -> list[str]:
    """One table: the paper's rows (``paper``: name -> {n: value}), then ours."""
    header = ["row", "source", "push stop"] + [f"n = {n}" for n in ns]
    rows = [[name, "paper", "-"] + [fmt_paper(values[n]) if n in values else "-"
                                          for n in ns]
            for name, values in paper.items()]
    rows += [[row_name(run), row_source(run), run.stop]
             + [fmt_ours(run.by_n[n]) if n in run.by_n else "-" for n in ns] for run in runs]
    return [f"**{title}**", ""] + markdown_table(header, rows) + [""]


def separated(run: EvalRun) -> str:
    """The scenes one run separated over all its n, of its scenes: "86 of 150"."""
    rows = run.by_n.values()
    done = sum(round(r["separation_success_pct"] * r["scenes"] / 100) for r in rows)
    return f"{done} of {sum(int(r['scenes']) for r in rows)}"


def tables_markdown(runs: list[EvalRun]) -> str:
    """tables.md: Tables I and II with the paper's rows beside ours, and the counts behind ours."""
    ns = sorted(set(paper_tables.OBJECTS) | {n for run in runs for n in run.by_n})
    pushing = [run for run in runs if run.pushes]       # Table I compares pushing methods
    grasping = [run for run in runs if run.grasps]      # Table II, grasping after the pushes
    lines = ["# Tables I-II: the paper's rows and ours", ""]
    lines += table("Table I: success of separation, S = 1 within 2n pushes, no push-out (%)",
                   ns, paper_tables.TABLE_I_SEPARATION, pushing, lambda v: f"{v:.0f}",
                   lambda r: with_spread(r, "separation_success_pct", 0))
    lines += table("Table I: pushes per test, mean +- spread (paper: its \"standard variance\"; "
                   "ours: population standard deviation, ddof 0)", ns,
                   paper_tables.TABLE_I_PUSHES, pushing, lambda v: f"{v[0]:.2f} +- {v[1]:.2f}",
                   lambda r: f"{r['pushes_mean']:.2f} +- {r['pushes_std']:.2f}")
    lines += table("Table II: grasp success, the mean over the tests of objects / attempts (%)",
                   ns, paper_tables.TABLE_II_GRASP, grasping, lambda v: f"{v:.2f}",
                   lambda r: with_spread(r, "grasp_success_pct", 2))
    counted = [run for run in runs
               if all(c in next(iter(run.by_n.values())) for c in ("push_outs", "multi_lifts"))]
    if counted:
        lines += ["**Behind our numbers: tests ended by a push-out / grasps that lifted two or "
                  "more objects**", ""]
        lines += markdown_table(["row"] + [f"n = {n}" for n in ns],
                                [[row_name(run)] + [f"{int(run.by_n[n]['push_outs'])} / "
                                                    f"{int(run.by_n[n]['multi_lifts'])}"
                                                    if n in run.by_n else "-" for n in ns]
                                 for run in counted])
        lines.append("")
    several = [run for run in runs if run.members]
    if several:
        lines += ["**Each run of the rows of several runs: separation success (%)**", ""]
        lines += markdown_table(["row", "folder"] + [f"n = {n}" for n in ns]
                                + ["scenes separated, all n"],
                                [[row_name(run), f"`{m.folder}`"]
                                 + [f"{m.by_n[n]['separation_success_pct']:.0f}"
                                    if n in m.by_n else "-" for n in ns] + [separated(m)]
                                 for run in several for m in run.members])
        lines.append("")
    notes = ["Paper rows: Tables I and II of the paper, 25 tests per n; the paper does not say "
             "what ends its push phase.",
             "Push stop: `learned`, the policy ends its push phase itself; `oracle`, the "
             "evaluator ends it once the simulator finds the scene separated (S = 1), the same "
             "rule for every policy (docs/policy.md, \"Evaluation protocol\").",
             "Grasp success charges each object a test did not lift as one failed attempt and "
             "counts every object a grasp lifts (docs/policy.md, \"The statistics\")."]
    if several:
        notes.append("A row of several runs (" + ", ".join(
            f"{row_name(run)}: {len(run.members)}" for run in several) + "; one method trained "
            "apart, evaluated on the same scenes): separation and grasp success are the mean "
            f"over its runs +- their standard deviation (ddof {SD_DDOF}); pushes the mean and "
            "spread over all its tests; push-outs and multi-lifts summed over its runs.")
    if len(pushing) < len(runs):
        notes.append("Rows that never push (`--max-pushes 0`: "
                     + ", ".join(row_name(run) for run in runs if not run.pushes)
                     + ") are in Table II only.")
    if len(grasping) < len(runs):
        notes.append("Rows that never grasp (`--grasps-per-object 0`: "
                     + ", ".join(row_name(run) for run in runs if not run.grasps)
                     + ") are in Table I only.")
    if any(run.privileged for run in runs):
        notes.append("Privileged: the policy " + "; ".join(
            f"`{p}` {why}" for p, why in PRIVILEGED.items()
            if any(run.policy == p for run in runs))
            + ", which a real robot and the learned policies do not have.")
    lines += [f"- {n}" for n in notes]
    return "\n".join(lines) + "\n"


def plot_tables(runs: list[EvalRun], out: Path) -> None:
    """separation.png, pushes.png and grasp.png: each metric against n, the paper's rows dashed."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # up to 10 rows: the default colour cycle; more: tab20, so that no two rows share a colour
    colours = (plt.rcParams["axes.prop_cycle"].by_key()["color"] if len(runs) <= 10
               else list(plt.get_cmap("tab20").colors))
    names = list(dict.fromkeys([*paper_tables.TABLE_I_SEPARATION, *paper_tables.TABLE_II_GRASP]))
    paper_style = {name: dict(color="0.5", ls="--", marker=m) for name, m in zip(names, "sxD^v")}
    style = {row_name(run): dict(color=colours[i % len(colours)], ls="-", marker="o")
             for i, run in enumerate(runs)}     # apart from the paper's: the names may match

    def label(run):      # the stop, unless the row's label says it already
        return row_name(run) + ("" if f"{run.stop} stop" in run.label else f", {run.stop} stop")

    def figure(path, ylabel, paper, rows, ours, spread, errors=False, budget=False):
        fig, ax = plt.subplots(figsize=(9, 4.5))
        for name, values in paper.items():
            ns = sorted(values)
            y = [values[n][0] if errors else values[n] for n in ns]
            ax.errorbar(ns, y, yerr=[values[n][1] for n in ns] if errors else None, capsize=3,
                        label=f"paper: {name}", **paper_style[name])
        for run in rows:        # error bars: ours' ``spread`` where the row has it
            ns = sorted(run.by_n)
            yerr = [run.by_n[n][spread] for n in ns] if spread in run.by_n[ns[0]] else None
            ax.errorbar(ns, [run.by_n[n][ours] for n in ns], yerr=yerr,
                        capsize=3, label=label(run), **style[row_name(run)])
        if budget:
            ns = sorted(set(paper_tables.OBJECTS) | {n for run in rows for n in run.by_n})
            ax.plot(ns, [2 * n for n in ns], "k:", lw=1, label="2n (success budget)")
        ax.set_xlabel("objects n")
        ax.set_ylabel(ylabel)
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))   # beside the axes
        fig.tight_layout()
        fig.savefig(path, dpi=120, format="png")
        plt.close(fig)

    pushing = [run for run in runs if run.pushes]       # Table I's rows
    grasping = [run for run in runs if run.grasps]      # Table II's
    figure(out / "separation.png", "separation success within 2n pushes (%)\n"
           "(rows of several runs: +- the spread between them)",
           paper_tables.TABLE_I_SEPARATION, pushing, "separation_success_pct",
           "separation_success_sd")
    figure(out / "pushes.png", "pushes per test, mean +- spread", paper_tables.TABLE_I_PUSHES,
           pushing, "pushes_mean", "pushes_std", errors=True, budget=True)
    figure(out / "grasp.png", "grasp success (%)", paper_tables.TABLE_II_GRASP, grasping,
           "grasp_success_pct", "grasp_success_sd")


# --- the training curves ------------------------------------------------------------------------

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


# --- writing --------------------------------------------------------------------------------------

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


# --- policy-results -------------------------------------------------------------------------------

def get_args_parser():
    from chid.cli import OneLineParser

    p = OneLineParser(prog="policy-results", description="Tables I-II from policy-eval runs "
                      "beside the paper's rows, and training curves (Figs. 9-10) from "
                      "policy-train runs.")
    p.add_argument("evals", nargs="*", metavar="EVAL_DIR[=LABEL]",
                   help="policy-eval --out folders, one table row each (label: the folder's "
                        "name unless given); folders given one label are one row over several "
                        "runs (say, training seeds), the mean +- the spread between them")
    p.add_argument("--curves", nargs="+", default=[], metavar="TRAIN_DIR[=LABEL]",
                   help="policy-train --out folders, one training curve each")
    p.add_argument("--window", type=int, default=CURVE_WINDOW,
                   help="episodes in the curves' running mean (default %(default)s)")
    p.add_argument("--out", required=True, type=Path, help="new directory for the results")
    return p


def cli(argv=None) -> int:
    from chid.cli import fail, usage_error

    prog = "policy-results"
    argv = sys.argv[1:] if argv is None else list(argv)
    args = get_args_parser().parse_args(argv)
    if not args.evals and not args.curves:
        return usage_error(prog, "give at least one EVAL_DIR or --curves TRAIN_DIR")
    if args.window < 1:
        return usage_error(prog, f"--window must be at least 1, got {args.window}")
    if args.out.exists() and (not args.out.is_dir() or any(args.out.iterdir())):
        return fail(prog, f"--out {args.out} exists and is not an empty directory; "
                          f"choose a new one")
    try:
        eval_args = [split_label(a) for a in args.evals]
        train_args = [split_label(a) for a in args.curves]
    except ResultsError as e:
        return usage_error(prog, str(e))
    try:
        evals = combine_rows([read_eval_run(*a) for a in eval_args])
        trains = [read_train_run(*a) for a in train_args]
        unique_labels(trains)
    except ResultsError as e:
        return fail(prog, str(e))
    try:
        write_outputs(args.out, evals, trains, args.window)
    except OSError as e:
        return fail(prog, f"cannot write the results to {args.out}: {e.strerror or e}")
    if evals:
        print(tables_markdown(evals), end="")
    if trains:
        print(curves_markdown(trains, args.window), end="")
    print(f"{len(eval_args)} evaluations in {len(evals)} rows, {len(trains)} training runs -> "
          f"{args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(cli())
