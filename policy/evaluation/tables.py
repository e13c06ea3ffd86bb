"""``policy-results``' Tables I-II (section IV-C): each of our rows
(:class:`policy.evaluation.run_folders.EvalRun`) beside the paper's
(:mod:`policy.evaluation.paper_tables`), as ``tables.md``, ``results.csv`` (:data:`RESULT_FIELDS`)
and a figure per metric against n.
"""
from __future__ import annotations

from pathlib import Path

from chid.files import markdown_table
from policy.evaluation import paper_tables
from policy.evaluation.run_folders import (EVAL_COLUMNS, EXTRA_COLUMNS, PRIVILEGED, SD_DDOF,
                                           EvalRun)

RESULT_FIELDS = ("source", "row", "policy", "stop", "privileged", "n", "scenes", "runs",
                 "separation_success_pct", "separation_success_sd", "pushes_mean", "pushes_std",
                 "grasp_success_pct", "grasp_success_sd", *EXTRA_COLUMNS, "folder")
PAPER_SCENES = 25                                 # the paper's tests per n (section IV-B)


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
