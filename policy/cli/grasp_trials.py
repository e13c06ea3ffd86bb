"""``policy-grasp-trials``: isolated-object grasp trials, a table of the kinds lifted and the
reasons of the failures (:mod:`policy.evaluation.grasp_trials`).

    policy-grasp-trials [--trials N] [--split {train,test,all}] [--kinds KIND ...] [--seed S]
                        [--set FIELD=VALUE ...]

The table goes to stdout, each failed trial and the closing line to stderr. Exit status 2 for
arguments that make no sense (chid.cli's rule).
"""
from __future__ import annotations

import sys
import time

from chid.catalogue import load_catalogue
from chid.cli import OneLineParser, closing_line, usage_error
from policy.evaluation import grasp_trials
from policy.evaluation.grasp_trials import markdown, trials_by_kind
from policy.task.grasp import GraspConfig


def grasp_override(item: str):
    """``FIELD=VALUE`` -> (field, value of the field's type); tuples as comma-separated values.
    ValueError for an unknown field or a value that is not a number."""
    name, _, value = item.partition("=")
    default = getattr(GraspConfig, name, None)
    if default is None:
        raise ValueError(f"--set {item}: GraspConfig has no field {name!r}")
    try:
        if isinstance(default, tuple):
            return name, tuple(type(d)(float(v)) for d, v in zip(default, value.split(",")))
        return name, type(default)(float(value))
    except ValueError:
        raise ValueError(f"--set {item}: {value!r} is not a value of {name}") from None


def get_args_parser() -> OneLineParser:
    p = OneLineParser(prog="policy-grasp-trials", description=grasp_trials.__doc__.splitlines()[0])
    p.add_argument("--trials", type=int, default=8, help="per kind (default %(default)s)")
    p.add_argument("--split", choices=("train", "test", "all"), default="all")
    p.add_argument("--kinds", nargs="*", help="only these kinds")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                   help="override GraspConfig fields, e.g. grip_force=40")
    return p


def grasp_trials_main(argv=None) -> int:
    """policy-grasp-trials; the exit status (the module docstring)."""
    prog = "policy-grasp-trials"
    args = get_args_parser().parse_args(argv)
    if args.trials < 1:
        return usage_error(prog, f"--trials must be at least 1, got {args.trials}")
    if args.seed < 0:
        return usage_error(prog, f"--seed must be non-negative, got {args.seed}")
    try:
        grasp = GraspConfig(**dict(grasp_override(kv) for kv in args.set))
    except ValueError as e:
        return usage_error(prog, str(e))
    catalogue = load_catalogue(None)
    names = [k.name for k in catalogue.kinds]
    unknown = sorted(set(args.kinds or ()) - set(names))
    if unknown:
        return usage_error(prog, f"unknown kinds {unknown}; choose from {names}")
    kinds = args.kinds or [k.name for k in catalogue.kinds if args.split in ("all", k.split)]
    t0 = time.perf_counter()
    trials = trials_by_kind(catalogue, kinds, args.trials, args.seed, grasp)
    print(markdown(trials), end="")
    for t in trials:
        if t.reason != "ok":
            print(f"  {t.kind}: {t.reason} (scale {t.scale:.3f}, yaw {t.yaw_deg:.0f} deg)",
                  file=sys.stderr)
    print(closing_line(len(trials), "trials", time.perf_counter() - t0, "stdout",
                       f"{len(kinds)} kinds"), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(grasp_trials_main())
