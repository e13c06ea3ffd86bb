"""``policy-results``: Tables I-II from ``policy-eval`` runs beside the paper's rows, and training
curves (Figs. 9-10) from ``policy-train`` runs (the files: :mod:`policy.evaluation.results`).

    policy-results EVAL_DIR[=LABEL] ... [--curves TRAIN_DIR[=LABEL] ...] --out DIR

Exit status 2 for arguments that make no sense, 1 for a folder that is not such a run or an
output that exists or cannot be written (a full disk: the file named) (chid.cli's rule); a
failure leaves nothing behind.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

from chid.cli import OneLineParser, check_out, closing_line, fail, usage_error
from policy.cli import folder_error_line
from policy.evaluation.curves import CURVE_WINDOW, curves_markdown
from policy.evaluation.results import read_sources, write_outputs
from policy.evaluation.run_folders import ResultsError, split_label
from policy.evaluation.tables import tables_markdown


def get_args_parser() -> OneLineParser:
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


def results_main(argv=None) -> int:
    """policy-results; the exit status (the module docstring)."""
    prog = "policy-results"
    argv = sys.argv[1:] if argv is None else list(argv)
    args = get_args_parser().parse_args(argv)
    if not args.evals and not args.curves:
        return usage_error(prog, "give at least one EVAL_DIR or --curves TRAIN_DIR")
    if args.window < 1:
        return usage_error(prog, f"--window must be at least 1, got {args.window}")
    problem = check_out("--out", args.out, "folder")
    if problem:
        return fail(prog, problem)
    try:
        eval_args = [split_label(a) for a in args.evals]
        train_args = [split_label(a) for a in args.curves]
    except ResultsError as e:
        return usage_error(prog, str(e))
    t0 = time.perf_counter()
    try:
        evals, trains = read_sources(eval_args, train_args)
    except ResultsError as e:
        return fail(prog, str(e))
    try:
        write_outputs(args.out, evals, trains, args.window)
    except OSError as e:                     # a full disk
        return fail(prog, folder_error_line(e, args.out))
    if evals:
        print(tables_markdown(evals), end="")
    if trains:
        print(curves_markdown(trains, args.window), end="")
    print(closing_line(len(eval_args) + len(trains), "runs", time.perf_counter() - t0, args.out,
                       f"{len(eval_args)} evaluations in {len(evals)} rows, {len(trains)} "
                       f"training runs"), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(results_main())
