"""Command-line tools of the chid package (``[project.scripts]`` entry points): chid-generate,
chid-info, chid-show, chid-validate and chid-card; and what every command of the toolkit shares.

The naming rule of the entry points: command ``PACKAGE-VERB`` is the function ``VERB_main(argv=None)
-> int`` (``chid-generate`` is :func:`generate_main`, ``policy-fit-stop`` is
``policy.cli.fit_stop.fit_stop_main``). Every command checks its ``--out`` with :func:`check_out`,
keeps its finished work for ``--resume`` in ``OUT.parts`` (:func:`chid.files.resume_parts`,
:func:`stopped_keeping`) and ends with :func:`closing_line`.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from chid.config import (PAPER_OBJECTS, PAPER_PAIRS, SCENE_MODES, GenerateConfig, SceneConfig,
                         field_default)

RAY_TRANSFERS = ("object-store", "shared-fs")   # chid.ray_backend.TRANSFERS, without importing it


# Exit statuses of every command-line tool of the toolkit: 0 done; USAGE_ERROR for arguments
# that make no sense (argparse's own convention, so a bad value and a bad flag read alike);
# FAILURE when valid arguments meet a file or a run that cannot be read, written or continued.
USAGE_ERROR = 2
FAILURE = 1
INTERRUPTED = 130       # Ctrl-C: what the shell reports for SIGINT; finished work is kept


class OneLineParser(argparse.ArgumentParser):
    """argparse that reports a bad argument in one line (and exit status :data:`USAGE_ERROR`)."""

    def error(self, message):
        self.exit(USAGE_ERROR, f"{self.prog}: error: {message} (see --help)\n")


def fail(prog: str, message: str, status: int = FAILURE) -> int:
    """Print ``prog: error: message`` on stderr, one line, and return ``status`` for ``sys.exit``."""
    print(f"{prog}: error: {message}", file=sys.stderr)
    return status


def usage_error(prog: str, message: str) -> int:
    """:func:`fail` for an argument value that the parser accepted but that makes no sense."""
    return fail(prog, message, USAGE_ERROR)


def stopped_keeping(prog: str, parts: Path, pattern: str | tuple[str, ...],
                    message: str | None = None, what: str = "episodes") -> int:
    """A resumable job (``chid-generate``, ``policy-eval``, ``policy-record``, ``policy-fit-stop``) that
    stopped with its finished work (files ``pattern``, or any of several) in ``parts``
    (:func:`chid.files.resume_parts`): interrupted (``message`` None, status
    :data:`INTERRUPTED`) or failing with ``message``. Says that the finished ``what`` are kept
    for ``--resume``; with none, removes the folder and says nothing is kept."""
    from chid.files import remove_if_empty

    empty = remove_if_empty(parts, pattern)
    if message is not None:
        return fail(prog, message if empty else
                    f"{message} (the finished {what} are kept in {parts} for --resume)")
    print(f"{prog}: interrupted; " + ("nothing finished, nothing kept" if empty else
                                      f"the finished {what} are kept in {parts}, rerun with "
                                      f"--resume"), file=sys.stderr)
    return INTERRUPTED


OUT_KINDS = ("file", "folder")


def check_out(flag: str, out: str | os.PathLike, kind: str = "file") -> str | None:
    """The one check of an output path before a job starts: None when ``out`` can be written,
    else the problem in one line. ``kind`` "file": not a directory, in an existing, writable
    folder; "folder": a new or empty directory, in an existing, writable folder."""
    if kind not in OUT_KINDS:
        raise ValueError(f"kind must be one of {OUT_KINDS}, got {kind!r}")
    out = Path(out)
    if kind == "file" and out.is_dir():
        return f"{flag} {out} is a directory; give a file name"
    if kind == "folder" and out.exists() and (not out.is_dir() or any(out.iterdir())):
        return f"{flag} {out} exists and is not an empty directory; choose a new one"
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        return f"the folder of {flag} ({parent}) does not exist"
    if not os.access(parent, os.W_OK):
        return f"cannot write to {parent}"
    return None


def closing_line(count: int, unit: str, seconds: float, out: str | os.PathLike,
                 detail: str = "") -> str:
    """The last line of a finished job, on every command alike:
    ``COUNT UNIT in S s (RATE UNIT/s[, DETAIL]) -> OUT``."""
    rate = f"{count / max(seconds, 1e-9):.2f} {unit}/s" + (f", {detail}" if detail else "")
    return f"{count} {unit} in {seconds:.1f} s ({rate}) -> {out}"


def _per_split(values: dict) -> str:
    return ", ".join(f"{v if isinstance(v, int) else ' '.join(map(str, v))} {split}"
                     for split, v in values.items())


def generate_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="chid-generate", description="Generate CHID push pairs into an HDF5 file.")
    p.add_argument("--split", required=True, choices=tuple(PAPER_PAIRS),
                   help="object kinds and defaults of this split")
    p.add_argument("--pairs", type=int, default=None,
                   help=f"number of pairs (default: the paper's {_per_split(PAPER_PAIRS)})")
    p.add_argument("--out", required=True, type=Path, help="output HDF5 file")
    p.add_argument("--workers", type=int, default=None,
                   help="parallel processes of the local backend (default 1)")
    p.add_argument("--seed", type=int, default=field_default(GenerateConfig, "seed"),
                   help="root seed (default %(default)s)")
    p.add_argument("--difficulty", choices=SCENE_MODES, default=field_default(SceneConfig, "difficulty"),
                   help="easy (clear gaps), difficult (tightly packed) or mixed (default %(default)s)")
    p.add_argument("--easy-share", type=float, default=field_default(SceneConfig, "easy_share"),
                   help="share of easy scenes in mixed mode (default %(default)s)")
    p.add_argument("--objects", type=int, nargs=2, metavar=("MIN", "MAX"), default=None,
                   help=f"objects per scene (default: the paper's {_per_split(PAPER_OBJECTS)})")
    p.add_argument("--pushes-per-scene", type=int,
                   default=field_default(GenerateConfig, "pushes_per_scene"),
                   help="pushes chained in one scene (default %(default)s)")
    p.add_argument("--shard-size", type=int, default=field_default(GenerateConfig, "shard_size"),
                   help="pairs per shard, the unit of work and of resuming (default %(default)s)")
    p.add_argument("--catalogue", type=Path, default=None,
                   help="JSON manifest of your own meshes instead of the built-in 30 kinds")
    p.add_argument("--random-kinds", type=int, metavar="R",
                   default=field_default(GenerateConfig, "random_kinds"),
                   help="add R randomised primitive kinds of the split, drawn from --seed "
                        "(not in the paper; default %(default)s)")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted run of the same command")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    ray = p.add_argument_group("backends", "who runs the shards; the file is the same with either "
                               "(Ray needs pip install -e \".[ray]\")")
    ray.add_argument("--backend", choices=("local", "ray"), default="local",
                     help="this machine's processes (--workers) or tasks on a Ray cluster "
                          "(default %(default)s)")
    ray.add_argument("--address", default=None, metavar="auto|HOST:PORT",
                     help="the Ray cluster: auto (the one this machine belongs to) or a head's "
                          "HOST:PORT (default: RAY_ADDRESS, else a cluster on this machine, "
                          "else a new local one)")
    ray.add_argument("--ray-transfer", choices=RAY_TRANSFERS, default=None,
                     help="how shards come back: object-store (any cluster) or shared-fs (FILE.parts "
                          "is on storage every node mounts at the same path) (default object-store)")
    return p


def generate_main(argv=None) -> int:
    """chid-generate: make a CHID split with the paper's defaults."""
    prog = "chid-generate"
    args = generate_parser().parse_args(argv)
    if args.pairs is not None and args.pairs < 1:
        return usage_error(prog, f"--pairs must be at least 1, got {args.pairs}")
    if args.workers is not None and args.workers < 1:
        return usage_error(prog, f"--workers must be at least 1, got {args.workers}")
    if args.random_kinds < 0:
        return usage_error(prog, f"--random-kinds must be non-negative, got {args.random_kinds}")
    if args.backend == "ray" and args.workers is not None:
        return usage_error(prog, "--workers is for --backend local; on Ray every CPU of the "
                                 "cluster runs a shard")
    for flag, value in (("--address", args.address), ("--ray-transfer", args.ray_transfer)):
        if args.backend != "ray" and value is not None:
            return usage_error(prog, f"{flag} needs --backend ray")
    if args.objects is not None and not 1 <= args.objects[0] <= args.objects[1]:
        return usage_error(prog, f"--objects MIN MAX needs 1 <= MIN <= MAX, got {args.objects[0]} "
                                 f"{args.objects[1]}")
    try:
        config = GenerateConfig.for_split(
            args.split, pairs=args.pairs, objects=tuple(args.objects) if args.objects else None,
            difficulty=args.difficulty, easy_share=args.easy_share, seed=args.seed,
            pushes_per_scene=args.pushes_per_scene, shard_size=args.shard_size,
            catalogue=str(args.catalogue.resolve()) if args.catalogue else None,
            random_kinds=args.random_kinds)
    except ValueError as e:
        return usage_error(prog, str(e))
    problem = check_out("--out", args.out)
    if problem:
        return fail(prog, problem)

    from chid.catalogue import ManifestError
    from chid.generate import GenerateError, LocalPool, file_catalogue, generate

    if args.backend == "ray":
        from chid.ray_backend import RayCluster
        from chid.ray_tasks import ClusterError, import_ray
        try:
            import_ray()
        except ClusterError as e:
            return fail(prog, str(e))
        backend = RayCluster(address=args.address, transfer=args.ray_transfer or "object-store")
        ran_on = "on the Ray cluster"
    else:
        workers = args.workers or 1
        backend = LocalPool(workers)
        ran_on = f"with {workers} worker{'s' if workers > 1 else ''}"
    try:
        catalogue = file_catalogue(config)
        if not catalogue.in_split(config.split):
            raise ManifestError(f"the catalogue has no objects of split {config.split!r}")
    except ManifestError as e:
        return fail(prog, str(e))
    from chid.files import LockedError, os_error_line, parts_dir, run_lock

    t0 = time.perf_counter()
    try:
        with run_lock(args.out, prog):
            stats = generate(config, args.out, resume=args.resume, progress=not args.quiet,
                             backend=backend)
    except (GenerateError, LockedError) as e:
        return fail(prog, str(e))
    except OSError as e:                    # a full disk: the finished shards stay for --resume
        return stopped_keeping(prog, parts_dir(args.out), "shard-*.h5", os_error_line(e),
                               what="shards")
    except KeyboardInterrupt:
        print(f"{prog}: interrupted; finished shards are kept, rerun with --resume", file=sys.stderr)
        return INTERRUPTED
    seconds = time.perf_counter() - t0
    size = args.out.stat().st_size
    sep = stats.separations / max(stats.pairs, 1)
    print(f"wrote {args.out}: {stats.pairs} pairs from {stats.scenes} scenes "
          f"({config.split}, {config.scene.difficulty}, {config.scene.objects_min}-"
          f"{config.scene.objects_max} objects)\n"
          f"labels: {sep:.1%} separation (1), {1 - sep:.1%} aggregation (0)\n"
          f"rejected: {stats.rejected_scenes} scenes not at rest or overlapping after settling, "
          f"{stats.rejected_pushes} pushes that left the scene moving or overlapping, "
          f"{stats.blocked_starts} blocked pusher starts (all resampled)\n"
          f"time: {seconds:.1f} s this run ({stats.pairs / max(seconds, 1e-9):.1f} pairs/s {ran_on}); "
          f"file: {size / 1e6:.1f} MB, {size / max(stats.pairs, 1) / 1e3:.1f} KB per pair")
    return 0


def _check_suffix(out: Path, suffix: str) -> str | None:
    if out.suffix.lower() != suffix:
        return f"--out {out} must end in {suffix}"
    return None


def info_main(argv=None) -> int:
    """chid-info: a one-screen summary of CHID files (``--json`` for machines)."""
    prog = "chid-info"
    p = OneLineParser(prog=prog, description="Summarise CHID files: pairs, scenes, label balance, "
                      "objects, difficulty, kinds, size, generator config.")
    p.add_argument("files", nargs="+", type=Path, metavar="FILE")
    p.add_argument("--json", action="store_true", help="print a JSON list, one object per file")
    args = p.parse_args(argv)

    import json

    from chid.info import format_summary, summarize
    from chid.schema import SchemaError

    try:
        summaries = [summarize(f) for f in args.files]
    except SchemaError as e:
        return fail(prog, str(e))
    print(json.dumps(summaries, indent=1) if args.json
          else "\n\n".join(format_summary(s) for s in summaries))
    return 0


def show_main(argv=None) -> int:
    """chid-show: a PNG grid of pairs, before | after with the push arrow and the label."""
    prog = "chid-show"
    p = OneLineParser(prog=prog, description="Draw CHID pairs (paper Fig. 7 style) into a PNG.")
    p.add_argument("file", type=Path, metavar="FILE")
    p.add_argument("--out", required=True, type=Path, help="output PNG")
    p.add_argument("--n", type=int, default=16, help="number of pairs, 1..64 (default %(default)s)")
    p.add_argument("--label", type=int, choices=(0, 1), default=None,
                   help="only pairs with this label (1 = separation, 0 = aggregation)")
    p.add_argument("--seed", type=int, default=0, help="which pairs are drawn (default %(default)s)")
    p.add_argument("--color", action="store_true", help="add the color-state-maps under the depth")
    args = p.parse_args(argv)
    if not 1 <= args.n <= 64:
        return usage_error(prog, f"--n must lie in 1..64, got {args.n}")
    if args.seed < 0:
        return usage_error(prog, f"--seed must be non-negative, got {args.seed}")
    problem = _check_suffix(args.out, ".png")
    if problem:
        return usage_error(prog, problem)
    problem = check_out("--out", args.out)
    if problem:
        return fail(prog, problem)

    from chid.schema import SchemaError
    from chid.show import show_pairs

    try:
        chosen = show_pairs(args.file, args.out, args.n, args.label, args.seed, args.color)
    except (SchemaError, ValueError) as e:
        return fail(prog, str(e))
    print(f"wrote {args.out}: {len(chosen)} pairs of {args.file}")
    return 0


def validate_main(argv=None) -> int:
    """chid-validate: every check of a CHID file; exit 1 listing every problem, 0 with one line."""
    prog = "chid-validate"
    p = OneLineParser(prog=prog, description="Check CHID files: schema, dtypes, shapes, value "
                      "ranges, labels against scores, chains, duplicates, checksums.")
    p.add_argument("files", nargs="+", type=Path, metavar="FILE")
    p.add_argument("--quick", action="store_true",
                   help="skip the scan of the depth and segmentation maps")
    args = p.parse_args(argv)

    from chid.schema import SchemaError
    from chid.validate import validate

    failed = False
    for path in args.files:
        t0 = time.perf_counter()
        try:
            report = validate(path, quick=args.quick)
        except SchemaError as e:
            return fail(prog, str(e))
        seconds = time.perf_counter() - t0
        if report.ok:
            print(f"{path}: OK, {report.pairs} pairs, {report.checks} checks passed"
                  f"{' (quick: maps not scanned)' if args.quick else ''} in {seconds:.1f} s")
        else:
            failed = True
            print(f"{path}: {len(report.problems)} problem{'s' * (len(report.problems) > 1)} "
                  f"in {report.checks} checks:")
            print("\n".join(f"  - {problem}" for problem in report.problems))
    return 1 if failed else 0


def card_main(argv=None) -> int:
    """chid-card: write the dataset card of CHID files (one per split)."""
    prog = "chid-card"
    p = OneLineParser(prog=prog, description="Write a Hugging Face style dataset card (Markdown "
                      "with YAML front matter) computed from CHID files.")
    p.add_argument("files", nargs="+", type=Path, metavar="FILE",
                   help="one file per split, e.g. chid-train.h5 chid-test.h5")
    p.add_argument("--out", required=True, type=Path, help="output card, e.g. data_cards/NAME.md")
    p.add_argument("--label-noise", type=Path, metavar="JSON",
                   help="the summary of bench/label_noise.py --json, for the labelling section")
    args = p.parse_args(argv)
    problem = _check_suffix(args.out, ".md")
    if problem:
        return usage_error(prog, problem)
    problem = check_out("--out", args.out)
    if problem:
        return fail(prog, problem)

    import shlex

    from chid.card import write_card
    from chid.label_noise import read_summary
    from chid.schema import SchemaError

    command = shlex.join([prog, *(sys.argv[1:] if argv is None else argv)])
    noise = None
    if args.label_noise is not None:
        try:
            noise = read_summary(args.label_noise)
        except (OSError, ValueError) as e:
            return fail(prog, f"--label-noise {args.label_noise}: {getattr(e, 'strerror', None) or e}")
    try:
        write_card([str(f) for f in args.files], args.out, command, noise)
    except (SchemaError, ValueError) as e:
        return fail(prog, str(e))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(generate_main())
