"""The files of a ``policy-eval`` run and the table it prints: ``results.csv`` (a row per n,
:func:`policy.evaluation.protocol.summarize`), ``table.md`` (laid out like the paper's Tables
I-II), ``pushes.png``, ``episodes.csv`` (a row per episode,
:data:`policy.evaluation.protocol.EPISODE_FIELDS`) and ``config.json`` (the command line, the
:class:`policy.evaluation.protocol.EvalConfig` and the inputs' SHA-256), which
:mod:`policy.evaluation.run_folders` reads back.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from chid.config import to_dict
from chid.files import atomic_dir, markdown_table, write_csv, write_json, write_text
from policy.evaluation.protocol import EPISODE_FIELDS, EvalConfig, summarize


def results_title(config: EvalConfig) -> str:
    """The table's title: the policy, what ended its push phase, and the scene file if any."""
    where = f", scenes of `{config.scenes}`" if config.scenes else ""
    stop = {"q": "q stop (Action-PNet's push Q)",
            "gaps": "gap stop (the gaps read from the state maps)"}.get(config.stop,
                                                                        f"{config.stop} stop")
    return f"Policy `{config.policy}`, push phase ended by the {stop}{where}"


def results_table(summary: list[dict]) -> str:
    """The summary laid out like the paper's Tables I-II in Markdown: one column per n."""
    def pooled(s):
        pct = s["grasp_success_pooled_pct"]
        return f"{s['grasped']} / {s['grasp_attempts']}" + ("" if np.isnan(pct) else f" ({pct:.2f})")

    rows = [("success of separation, <= 2n pushes, no push-out (%)",
             lambda s: f"{s['separation_success_pct']:.0f}"),
            ("pushes, mean +- std (population, ddof 0)",
             lambda s: f"{s['pushes_mean']:.2f} +- {s['pushes_std']:.2f}"),
            ("grasp success: mean of the tests' objects / attempts, unlifted = failed (%)",
             lambda s: f"{s['grasp_success_pct']:.2f}"),
            ("grasped / attempts, pooled (%)", pooled),
            ("objects not lifted (each a failed attempt)", lambda s: str(s["unlifted"])),
            ("multi-lift grasps (two or more objects)", lambda s: str(s["multi_lifts"])),
            ("episodes ended by a push-out", lambda s: str(s["push_outs"]))]
    lines = markdown_table(["metric"] + [f"n = {s['n']}" for s in summary],
                           [[name] + [f(s) for s in summary] for name, f in rows])
    return "\n".join(lines) + "\n"


def plot_pushes(summary: list[dict], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5))
    ns = [s["n"] for s in summary]
    ax.errorbar(ns, [s["pushes_mean"] for s in summary], yerr=[s["pushes_std"] for s in summary],
                marker="o", capsize=4, label=summary[0]["policy"])
    ax.plot(ns, [2 * n for n in ns], "k--", lw=1, label="2n (success budget)")
    ax.set_xlabel("objects n")
    ax.set_ylabel("pushes per scene")
    ax.set_xticks(ns)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_results(rows: list[dict], out: Path, config: EvalConfig, command: str,
                  provenance: dict | None = None) -> list[dict]:
    """results.csv, table.md, pushes.png, episodes.csv and config.json (``config``, the
    ``command`` line and any ``provenance`` entries, e.g. the scene file's SHA-256) into a new
    directory ``out``, atomically (written beside it, then renamed)."""
    summary = summarize(rows)
    with atomic_dir(out) as tmp:             # out: new or empty, checked by the caller
        write_json(tmp / "config.json", {"command": command, "config": to_dict(config),
                                         **(provenance or {})})
        write_csv(tmp / "episodes.csv", rows, EPISODE_FIELDS)
        write_csv(tmp / "results.csv", summary)
        write_text(tmp / "table.md", results_title(config) + "\n\n" + results_table(summary))
        plot_pushes(summary, tmp / "pushes.png")
    return summary
