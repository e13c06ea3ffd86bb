"""``policy-record``: the pushes of scripted policies in ``policy-eval``'s episodes, recorded as a
CHID file (:mod:`policy.evaluation.record`) for ``prnet-eval --data FILE``'s on-policy accuracy.

    policy-record --out FILE [--policy NAME ...] [--objects MIN MAX] [--scenes-per-n K]

Exit status 2 for option values that make no sense, 1 for an output that exists or cannot be
written (a full disk: the file named), another policy-record writing the same ``--out``, an
unfinished run that cannot be resumed, or episodes that record nothing, 130 when interrupted
(chid.cli's rule); an interrupted or failing run keeps its finished episodes in ``FILE.parts``
for ``--resume``.
"""
from __future__ import annotations

import shlex
import shutil
import sys
import time
from pathlib import Path

from chid.cli import OneLineParser, check_out, closing_line, fail, stopped_keeping, usage_error
from chid.config import field_default, to_dict
from chid.files import LockedError, os_error_line, resume_parts, run_lock
from policy.agents.registry import SCRIPTED
from policy.evaluation.record import RecordConfig, kept_episodes, record, write_record


def get_args_parser() -> OneLineParser:
    def default(name):
        return field_default(RecordConfig, name)

    p = OneLineParser(prog="policy-record", description="Record the pushes of scripted policies "
                      "in policy-eval's episodes as a CHID file (on-policy pairs for prnet-eval).")
    p.add_argument("--policy", nargs="+", choices=sorted(SCRIPTED), default=list(default("policies")),
                   help="one or more policies (default %(default)s)")
    p.add_argument("--objects", nargs=2, type=int, metavar=("MIN", "MAX"),
                   default=list(default("objects")), help="n from MIN to MAX, test kinds "
                   "(default %(default)s)")
    p.add_argument("--scenes-per-n", type=int, default=default("scenes_per_n"),
                   help="seeded scenes per n and policy (default %(default)s)")
    p.add_argument("--seed", type=int, default=default("seed"),
                   help="root seed; the i-th policy plays policy-eval --seed SEED+i (default %(default)s)")
    p.add_argument("--pushes", type=int, default=default("pushes"),
                   help="pushes per episode at most (default %(default)s)")
    p.add_argument("--out", required=True, type=Path, help="the CHID file to write (must not exist)")
    p.add_argument("--workers", type=int, default=1, help="processes (default %(default)s)")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted run of the same command: record only the "
                        "episodes missing from OUT.parts")
    p.add_argument("--no-progress", action="store_true")
    return p


def record_main(argv=None) -> int:
    """policy-record; the exit status (the module docstring)."""
    prog = "policy-record"
    argv = sys.argv[1:] if argv is None else list(argv)
    args = get_args_parser().parse_args(argv)
    if args.workers < 1:
        return usage_error(prog, f"--workers must be at least 1, got {args.workers}")
    try:
        config = RecordConfig(policies=tuple(args.policy), objects=tuple(args.objects),
                              scenes_per_n=args.scenes_per_n, seed=args.seed, pushes=args.pushes)
    except ValueError as e:
        return usage_error(prog, str(e))
    problem = (f"--out {args.out} exists; choose a new file or remove it"
               if args.out.exists() or args.out.is_symlink() else check_out("--out", args.out))
    if problem:
        return fail(prog, problem)
    try:
        with run_lock(args.out, prog):
            return record_run(prog, argv, args, config)
    except LockedError as e:
        return fail(prog, str(e))
    except OSError as e:                         # the lock file beside --out cannot be made
        return fail(prog, os_error_line(e))


def record_run(prog: str, argv: list[str], args, config: RecordConfig) -> int:
    """policy-record once its arguments are checked and --out is locked: record the episodes not
    kept in OUT.parts, write the file, and say how it ended (the module docstring)."""
    try:
        parts = resume_parts(args.out, {"config": to_dict(config)}, args.resume)
        kept = kept_episodes(parts, len(config.episodes()))
    except OSError as e:
        return fail(prog, os_error_line(e))
    except ValueError as e:                      # PartsError is a ValueError
        return fail(prog, str(e))
    if kept:
        print(f"{prog}: resuming {args.out}: {len(kept)} finished episodes kept in {parts}",
              file=sys.stderr)
    t0 = time.perf_counter()
    try:
        arrays, stats = record(config, args.workers, progress=not args.no_progress, parts=parts,
                               kept=kept)
        write_record(args.out, arrays, stats, config, shlex.join([prog, *argv]))
    except KeyboardInterrupt:
        return stopped_keeping(prog, parts, "episode-*.npz")
    except RuntimeError as e:                    # nothing to record: the same again on a rerun
        shutil.rmtree(parts, ignore_errors=True)
        return fail(prog, str(e))
    except OSError as e:                         # a full disk
        return stopped_keeping(prog, parts, "episode-*.npz", os_error_line(e))
    shutil.rmtree(parts)
    print(closing_line(stats.pairs, "pairs", time.perf_counter() - t0, args.out,
                       f"{stats.separations} separations from {stats.episodes} episodes of "
                       f"{', '.join(config.policies)}; {stats.blocked_pushes} blocked pushes "
                       f"not recorded"))
    return 0


if __name__ == "__main__":
    sys.exit(record_main())
